"""A run live in Foxglove (`confsm run/learn --foxglove PORT`): the robot's channels as the learner sees them and
each task's confidence map as an image, over the Foxglove WebSocket protocol on 127.0.0.1.

Beside the robot's channels of `drivers.foxglove_live.FoxgloveLive` (images, calibration, joints, clock), on
the run's own Zenoh session, it publishes:
- `/<robot>/cam/<name>/marker` (`foxglove.ImageAnnotations`): the marker as the run's marker tasks detect it
  (`confsm.envs.vision.detect_marker` with their `marker_params`), a circle of the blob's area;
- `/learner/<task>/confidence` (`foxglove.RawImage`): the control confidence map as the stored steps left it
  (the store is polled every `period` s, the map published at each poll), one grey level per grid cell
  (white = 1), 16 pixels a cell, the first state dimension across, as the figures draw it.
"""

from __future__ import annotations

import math
import sqlite3
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from confsm.robot_tools.record import run_markers
from confsm.robot_tools.view import confidence_grids, samples_after
from drivers.camera import Frame
from drivers.foxglove_live import FoxgloveLive
from drivers.outlets import FoxgloveConfig
from drivers.teardown import Closing

if TYPE_CHECKING:
    from confsm.config import ExperimentConfig
    from drivers.robot import RobotConfig

CELL_PIXELS = 16


def confidence_image(values: np.ndarray, grid: tuple[int, ...]) -> np.ndarray:
    """A confidence map (one value in [0, 1] per cell) as a grey RGB image: rows the second state dimension (a
    1-D grid is one row), CELL_PIXELS pixels a cell."""
    m = np.clip(np.nan_to_num(values.reshape(grid), nan=0.0), 0.0, 1.0)
    m = m.T if m.ndim == 2 else m.reshape(1, -1)
    grey = np.round(m * 255).astype(np.uint8)
    big = np.kron(grey, np.ones((CELL_PIXELS, CELL_PIXELS), np.uint8))
    return np.repeat(big[:, :, None], 3, axis=2)


class RunLive(Closing):
    """The live server of a run (module docstring); `close()` stops it after a last look at the store."""

    def __init__(
        self,
        exp: ExperimentConfig,
        robot: RobotConfig | None,
        session: Any,
        store_path: str | Path,
        port: int,
        host: str = "127.0.0.1",
        period: float = 0.5,
    ):
        self.path, self.period = Path(store_path), period
        self.grids = confidence_grids(exp)
        self.maps = {task: np.zeros(int(np.prod(g))) for task, g in self.grids.items()}
        self.times: dict[str, float] = {}  # task -> robot time of its latest step
        self._markers = run_markers(exp)
        cfg = FoxgloveConfig(enabled=True, host=host, port=port)
        annotate = self._annotate if robot is not None and self._markers else None
        self.live = FoxgloveLive(robot, session if robot is not None else None, cfg, annotate=annotate)
        self.port = self.live.port
        self.last = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="confsm-foxglove-run", daemon=True)
        self._thread.start()

    def _annotate(self, camera: str, frame: Frame) -> tuple[float, float, float] | None:
        from confsm.envs.vision import detect_marker

        marker = self._markers.get(camera)
        d = detect_marker(np.asarray(frame.image), marker) if marker is not None else None
        if d is None:
            return None
        return d.x + 0.5, d.y + 0.5, 2.0 * math.sqrt(max(float(d.area), 1.0) / math.pi)

    def poll(self) -> int:
        """Take in the steps stored since the last poll and publish each task's map as it stands (also with no
        new step: a client that subscribes later sees it within a period); returns how many steps were new."""
        rows = samples_after(self.path, "task, time, cell, c_control", self.last)
        for rowid, task, t, cell, c in rows:
            self.last = rowid
            m = self.maps.get(task)
            if m is not None and cell is not None and c is not None and 0 <= cell < len(m):
                m[cell] = c
                self.times[task] = t
        for task, t in self.times.items():
            self.live.image(f"/learner/{task}/confidence", confidence_image(self.maps[task], self.grids[task]), t, task)
        return len(rows)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.poll()
            except sqlite3.Error:  # the store is being written: the next poll reads it
                continue

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        try:
            self.poll()
        finally:
            self.live.close()
