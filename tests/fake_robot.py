"""A fake robot client: the `drivers.robot_client.RobotClient` surface with no bus, no Zenoh and no camera.

`FakeMotion` is a part whose joints go where they are told, read back by its encoders, unless a test sets
`fail_with` (raised by the next `wait_motion_done`, e.g. `MotionNotConfirmed`) or `move_error` (raised by
the next `position_move`, e.g. a fault). `FakeMarker` is a marker state computed from the joints (a linear
camera), or None while `lost`. `FakeClock` advances only when slept in. Everything is deterministic.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from drivers.can.config import JointConfig
from drivers.robot_client import ClientTimeouts, RobotClientError

MOTION_TIME = 0.25  # robot s a fake move takes


class FakeClock:
    """Robot time that moves only when someone sleeps or waits in it (implements `RobotTime`)."""

    lockstep = False

    def __init__(self, t: float = 1000.0):
        self.t = t
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        self.sleeps.append(t)
        self.t = max(self.t, t)
        return self.t

    def wait_for(self, ready: Callable[[], bool], timeout: float, until: float | None = None, cameras=()) -> bool:
        if until is not None:
            self.t = max(self.t, until)
        return ready() or until is not None

    def notify(self) -> None: ...

    def count(self, sent: int = 0, received: int = 0, images: int = 0) -> None: ...

    def track(self, can: bool = False, cameras: bool = False) -> None: ...

    def close(self) -> None: ...


class FakeMotion:
    """A part's joints behind a perfect servo (the MotionControl calls HalEnvironment makes)."""

    def __init__(self, part: str, joints: list[JointConfig], clock: FakeClock):
        self.part, self.joints, self.clock = part, list(joints), clock
        self.q = {j.name: float(j.home) for j in joints}
        self.mode = "idle"
        self.moves: list[tuple[list[str], np.ndarray]] = []
        self.fail_with: Exception | None = None
        self.move_error: Exception | None = None
        self.encoder_error: Exception | None = None
        self._target: dict[str, float] = {}
        self._move_end = -np.inf  # robot time the latest move ends
        self.closed = False

    def _names(self, joints: Iterable[str] | None) -> list[str]:
        return [j.name for j in self.joints] if joints is None else list(joints)

    def set_control_mode(self, mode: str, joints=None) -> None:
        self.mode = mode

    def encoders(self, joints=None) -> tuple[np.ndarray, np.ndarray]:
        if self.encoder_error is not None:
            raise self.encoder_error
        names = self._names(joints)
        return np.array([self.q[n] for n in names]), np.full(len(names), self.clock.t)

    def position_move(self, targets, joints=None) -> np.ndarray:
        if self.mode != "position":
            raise AssertionError(f"{self.part}: position_move in {self.mode} mode (the client did not activate it)")
        if self.move_error is not None:
            e, self.move_error = self.move_error, None
            raise e
        names = self._names(joints)
        targets = np.asarray(targets, dtype=float)
        self.moves.append((names, targets.copy()))
        limits = {j.name: (j.min, j.max) for j in self.joints}
        ends = np.array([np.clip(t, *limits[n]) for n, t in zip(names, targets, strict=True)])  # as the cards stop them
        self._target = dict(zip(names, ends, strict=True))
        self._move_end = self.clock.t + MOTION_TIME
        return ends

    def wait_motion_done(self, timeout: float = 10.0, poll: float = 0.005, joints=None) -> float:
        """Done once the move's MOTION_TIME has passed (at once, if it has)."""
        self.clock.t = max(self.clock.t, self._move_end)
        if self.fail_with is not None:
            e, self.fail_with = self.fail_with, None
            raise e
        self.q.update(self._target)
        return self.clock.t

    def close(self) -> None:
        self.closed = True


class FakeMarker:
    """The marker's pixels as a linear function of two joints (`gain` px/deg from `origin`); None while lost."""

    def __init__(self, motion: FakeMotion, joints: list[str], origin=(160.0, 120.0), gain=(2.0, -1.5)):
        self.motion, self.joints = motion, list(joints)
        self.origin, self.gain = np.asarray(origin, float), np.asarray(gain, float)
        self.lost = False
        self.reads: list[float] = []

    def read_after(self, t: float) -> np.ndarray | None:
        self.reads.append(t)
        if self.lost:
            return None
        return self.origin + self.gain * self.motion.encoders(self.joints)[0]


class FakeRobotClient:
    """The robot client's life cycle and accessors over fake parts (`camera()` gives a `FakeMarker`'s source)."""

    def __init__(self, robot, clock: FakeClock | None = None, timeouts: ClientTimeouts | None = None):
        self.robot = robot
        self.clock = clock or FakeClock()
        self.timeouts = timeouts or ClientTimeouts(motion=1.0, frame=1.0, clock=1.0, connect=1.0)
        self.parts = {name: FakeMotion(name, part.joints, self.clock) for name, part in robot.can.parts.items()}
        self.stage = "unconnected"
        self.active: set[str] = set()
        self.cameras: dict[str, object] = {}

    def connect(self) -> FakeRobotClient:
        self.stage = "connected"
        return self

    def configure(self, parts=None) -> FakeRobotClient:
        if self.stage == "unconnected":
            raise RobotClientError("configure before connect")
        self.stage = "configured" if self.stage == "connected" else self.stage
        return self

    def activate(self, parts=None) -> FakeRobotClient:
        if self.stage not in ("configured", "active"):
            raise RobotClientError("activate before configure")
        for name in self.parts if parts is None else parts:
            self.parts[name].set_control_mode("position")
            self.active.add(name)
        self.stage = "active"
        return self

    def motion(self, part: str) -> FakeMotion:
        if part not in self.active:
            raise RobotClientError(f"part {part!r} is not active")
        return self.parts[part]

    def camera(self, name: str) -> object:
        if name not in self.robot.cameras:
            raise KeyError(name)
        return self.cameras.setdefault(name, object())

    def close(self) -> None:
        for mc in self.parts.values():
            mc.close()
        self.stage = "closed"
