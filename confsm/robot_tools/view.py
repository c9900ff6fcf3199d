"""A live view with Rerun: a robot's cameras with the detected marker and its joint angles (`confsm view`),
and a run's confidence maps and step modes as they are stored (`confsm run/learn --view`).

Entities (timeline `robot_time`, robot time as a timestamp):
- `<robot>/cam/<name>`: the image; `<robot>/cam/<name>/marker`: the marker centroid (Points2D);
- `<robot>/joints/<joint>`: joint angles (deg) from the cards' POSITION broadcasts;
- `learner/<task>/confidence`: the control confidence map (a tensor over the grid), after each step;
- `learner/<task>/mode` (1 = S-space, 0 = U-space), `learner/<task>/c_control`, and a text line per step.

With a viewer (a display) the stream goes to a spawned Rerun viewer; headless, or with `save`, to an
`.rrd` file (`rerun FILE.rrd` opens it).
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import can
import numpy as np

from confsm.robot_tools.record import RobotTap, joint_angles
from drivers.camera import Frame

if TYPE_CHECKING:
    import rerun as rr
    import zenoh

    from confsm.config import ExperimentConfig
    from confsm.envs.vision import MarkerConfig
    from drivers.robot import RobotConfig

log = logging.getLogger("confsm.robot_tools.view")

TIMELINE = "robot_time"
RRD_MAGIC = b"RRF2"  # an .rrd file's first bytes (Rerun's encoded stream header)


def open_stream(app: str, save: str | Path | None) -> rr.RecordingStream:
    """A Rerun recording stream to `save` (an .rrd), or to a spawned viewer when there is a display."""
    import rerun as rr

    rec = rr.RecordingStream(app)
    if save is None and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        save = Path(f"{app}.rrd")
        log.warning("no display: writing %s (open it with `rerun %s`)", save, save)
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        rec.spawn()
    return rec


def close_stream(rec: rr.RecordingStream) -> None:
    """Flush and end the stream: an .rrd file gets its footer (the index Rerun's readers use)."""
    rec.flush()
    rec.disconnect()


class RobotView(RobotTap):
    """Logs a robot's cameras (with the marker `detect_marker` finds) and joints to a Rerun stream."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        robot_cfg: RobotConfig,
        session: zenoh.Session | None = None,
        bus: can.BusABC | None = None,
        marker: MarkerConfig | None = None,
    ):
        from confsm.envs.vision import MarkerConfig

        self.rec = rec
        self.marker = marker or MarkerConfig()
        self.counts = {"images": 0, "markers": 0, "joints": 0}
        self._lock = threading.Lock()  # one thread logs at a time: the time cursor is per stream
        self._layout(robot_cfg.name, list(robot_cfg.cameras) if session else [])
        super().__init__(robot_cfg, session, bus, "confsm-view-can")

    def _layout(self, robot: str, cameras: list[str]) -> None:
        """The cameras side by side (image and marker in one view), all joints in one plot."""
        import rerun.blueprint as rrb

        views = [rrb.Spatial2DView(origin=f"{robot}/cam/{n}", name=n) for n in cameras]
        views.append(rrb.TimeSeriesView(origin=f"{robot}/joints", name="joint angles (deg)"))
        self.rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(*views), collapse_panels=True))

    def _frame_cb(self, name: str) -> Callable[[Frame], None]:
        import rerun as rr

        from confsm.envs.vision import detect_marker

        def on_frame(frame: Frame) -> None:
            img = np.asarray(frame.image)
            d = detect_marker(img, self.marker)
            with self._lock:
                self.rec.set_time(TIMELINE, timestamp=frame.stamp)
                self.rec.log(f"{self.robot}/cam/{name}", rr.Image(img))
                self.counts["images"] += 1
                if d is not None:
                    self.rec.log(f"{self.robot}/cam/{name}/marker", rr.Points2D([[d.x, d.y]], radii=4.0))
                    self.counts["markers"] += 1
                else:
                    self.rec.log(f"{self.robot}/cam/{name}/marker", rr.Clear(recursive=False))

        return on_frame

    def _on_can(self, msg: can.Message) -> None:
        import rerun as rr

        angles = joint_angles(msg, self.joints)
        if angles is None:
            return
        with self._lock:
            self.rec.set_time(TIMELINE, timestamp=msg.timestamp)
            for joint, degrees in angles[1]:
                self.rec.log(f"{self.robot}/joints/{joint}", rr.Scalars(degrees))
                self.counts["joints"] += 1


def samples_after(path: Path, columns: str, last: int) -> list[tuple]:
    """(rowid, *columns) of the rows of a run's sample store after rowid `last`, in order: a run tailed while it
    writes (none before the store or its table exists)."""
    if not path.exists():
        return []
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return db.execute(f"SELECT rowid, {columns} FROM samples WHERE rowid > ? ORDER BY rowid", (last,)).fetchall()
    except sqlite3.OperationalError:  # no table yet
        return []
    finally:
        db.close()


class RunView:
    """Follows a run folder's sample store (read only) and logs each new step: the confidence map of its
    task (rebuilt from the stored per-cell confidences), its mode and confidence. `poll()` logs what is
    new; `start()` polls from a thread every `period` s until `close()`."""

    def __init__(
        self, rec: rr.RecordingStream, store_path: str | Path, grids: dict[str, tuple[int, ...]], period: float = 0.5
    ):
        self.rec, self.path, self.period = rec, Path(store_path), period
        self.maps = {task: np.zeros(int(np.prod(g))) for task, g in grids.items()}
        self.grids = dict(grids)
        self.last = 0
        self.steps = 0
        import rerun.blueprint as rrb

        rows = [
            rrb.Horizontal(
                rrb.TensorView(origin=f"learner/{t}/confidence", name=f"{t}: control confidence map"),
                rrb.TimeSeriesView(
                    origin=f"learner/{t}", contents=["$origin/mode", "$origin/c_control"], name=f"{t}: mode (1 = S), C"
                ),
                rrb.TextLogView(origin=f"learner/{t}/log", name=f"{t}: steps"),
            )
            for t in grids
        ]
        rec.send_blueprint(rrb.Blueprint(rrb.Vertical(*rows), collapse_panels=True))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> int:
        import rerun as rr

        rows = samples_after(self.path, "task, epoch, step, time, mode, cell, c_control, s", self.last)
        for rowid, task, epoch, step, t, mode, cell, c, s in rows:
            self.last = rowid
            self.rec.set_time(TIMELINE, timestamp=t)
            self.rec.log(f"learner/{task}/mode", rr.Scalars(1.0 if mode == "S" else 0.0))
            self.rec.log(f"learner/{task}/log", rr.TextLog(f"epoch {epoch} step {step}: {mode}-space, C={c}"))
            if c is not None:
                self.rec.log(f"learner/{task}/c_control", rr.Scalars(float(c)))
            m = self.maps.get(task)
            if m is not None and cell is not None and c is not None and 0 <= cell < len(m):
                m[cell] = c
                self.rec.log(f"learner/{task}/confidence", rr.Tensor(m.reshape(self.grids[task]).copy()))
            if s is not None:
                self.rec.log(f"learner/{task}/state", rr.Points2D([json.loads(s)[:2]], radii=2.0))
            self.steps += 1
        return len(rows)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.poll()
            except sqlite3.Error as e:
                log.debug("view: %s", e)

    def start(self) -> RunView:
        self._thread = threading.Thread(target=self._run, name="confsm-view-run", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.poll()


def confidence_grids(exp: ExperimentConfig) -> dict[str, tuple[int, ...]]:
    """Each task's confidence grid shape (the map is kept whatever `confidence.kind` is)."""
    return {name: tuple(int(c) for c in task.confidence.grid) for name, task in exp.tasks.items()}
