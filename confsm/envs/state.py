"""A task's state, read through a small robot port: the marker in the images, joint angles, the gaze while fixated.

Both robots implement `RobotPort`: the HAL (`confsm.envs.hal.HalRobot`: encoder broadcasts, cameras over Zenoh,
the robot clock) and the direct robot (`confsm.envs.direct.DirectPort`: the world in process). The readers
below are the only ones; an environment reads its task's state with `read_after(t)`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from confsm.config import ExperimentConfig
from confsm.core.state_space import Distance, state_distance
from confsm.envs.vision import MarkerConfig, detect_marker


class RobotPort(Protocol):
    """What the state readers read a robot through (robot time in seconds)."""

    def images_after(self, cameras: Sequence[str], t: float) -> Iterable[np.ndarray]:
        """Each camera's RGB image, in `cameras` order, taken after `t` (a reader may stop at any one)."""
        ...

    def joints_after(self, part: str, joints: Sequence[str], t: float) -> np.ndarray:
        """The encoder angles (deg) of `joints` of `part`, measured after `t`."""
        ...

    def sleep_until(self, t: float) -> None:
        """Block until robot time `t`."""
        ...


class StateReader(Protocol):
    """A task's state as the environment reads it: after robot time `t`; None when it is not seen."""

    def read_after(self, t: float) -> np.ndarray | None: ...


class MarkerState:
    """State = marker pixel position (x, y) in each camera, concatenated; None if any view misses it."""

    def __init__(self, port: RobotPort, cameras: list[str], marker: MarkerConfig):
        self.port, self.cameras, self.marker = port, cameras, marker

    def read_after(self, t: float) -> np.ndarray | None:
        out = []
        for image in self.port.images_after(self.cameras, t):
            det = detect_marker(image, self.marker)
            if det is None:
                return None
            out += [det.x, det.y]
        return np.array(out)


class JointState:
    """State = encoder angles of some joints of a part (iCub reaching: the eyes' version, tilt, vergence)."""

    def __init__(self, port: RobotPort, part: str, joints: list[str]):
        self.port, self.part, self.joints = port, part, joints

    def read_after(self, t: float) -> np.ndarray:
        return self.port.joints_after(self.part, self.joints, t)


@dataclass(frozen=True)
class Fixation:
    """When a fixated joint state is read: once `dist(marker, goal) <= within`, the marker looked at every
    `poll` robot seconds for up to `wait`."""

    goal: Sequence[float]
    dist: Distance
    within: float
    wait: float
    poll: float

    @classmethod
    def of(cls, exp: ExperimentConfig, task: str) -> Fixation:
        """`task`'s fixation: its settler's marker at the settler's goal, looked at every settler step."""
        f, st = exp.settlers()[task], exp.tasks[task].state
        dist = state_distance(exp.tasks[f])  # pixels, mean over the cameras
        return cls(exp.tasks[f].exploration.goal_state, dist, st.fixated_within, st.fixated_wait, exp.interval(f))

    def holds(self, m: np.ndarray | None) -> bool:
        return m is not None and float(self.dist(m, np.asarray(self.goal, float))) <= self.within


class FixatedState:
    """A joint state read only while another task's marker state is at its goal (iCub reaching: the
    gaze is where the hand is only while fixation holds the hand at the image centres).

    After `t` the marker is looked at as `fixation` says; the joints are read once it holds, else the
    state is None.
    """

    def __init__(self, joints: StateReader, marker: StateReader, fixation: Fixation, port: RobotPort):
        self.joints, self.marker, self.fixation, self.port = joints, marker, fixation, port

    def read_after(self, t: float) -> np.ndarray | None:
        fx = self.fixation
        deadline = t + fx.wait
        while not fx.holds(self.marker.read_after(t)):
            if t >= deadline:
                return None
            t = min(t + fx.poll, deadline)
            self.port.sleep_until(t)
        return self.joints.read_after(t)
