"""`environment: direct`: each task on the simulator's world in process, with no cards, no bus and no camera
transport (the HAL's baseline, and quick experiments).

The world is `sim_bridge.direct:DirectRobot`, loaded by name (`DIRECT_ROBOT`) as the CLI loads a robot
driver, so confsm never imports the simulator. A step reads the joints, clips `q + u` to the configured
limits, moves, waits for the motion to end and the rest of the task's interval in robot time, then
renders the cameras and finds the marker: the same clipping, `Transition` fields and observe-after-motion
as `HalEnvironment.step`. Several tasks' threads take turns as on a lockstep robot (`DirectThreads`), the
world advancing only while all of them wait.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from confsm.core.env import Environment, Transition
from confsm.envs.hal import Fixation, past_limits
from confsm.envs.vision import Detection, MarkerConfig, detect_marker
from drivers.config import from_dict
from drivers.robot import RobotConfig, load_object, load_robot

DIRECT_ROBOT = "sim_bridge.direct:DirectRobot"  # the world, loaded by name


class DirectThreads:
    """`confsm.core.env.TaskThreads` and the robot clock of a direct robot: the tasks' threads run one at a
    time; when the running one waits, the ready one with the smallest key runs, and when none is
    ready the world advances to the earliest deadline (as a lockstep robot's `drivers.clock.Clock`)."""

    def __init__(self, robot: Any):
        self.robot = robot
        self._cond = threading.Condition(threading.Lock())
        me = threading.get_ident()
        self._keys: dict[int, str] = {me: ""}
        self._holder: int | None = me
        self._waits: dict[int, tuple[float | None, str]] = {}  # ident -> (world deadline or None: ready, key)
        self._joining = 0

    def now(self) -> float:
        return self.robot.now

    def _schedule(self) -> None:
        """Hand the turn on; lock held."""
        if self._holder is not None or self._joining or not self._waits:
            return
        t = self.robot.world.time
        ready = [(k, i) for i, (u, k) in self._waits.items() if u is None or u <= t + 1e-9]
        if ready:
            ident = min(ready)[1]
        else:
            until, _, ident = min((u, k, i) for i, (u, k) in self._waits.items())
            self.robot.advance_to(until)
        del self._waits[ident]
        self._holder = ident
        self._cond.notify_all()

    def _wait_turn(self, me: int) -> None:
        self._schedule()
        while self._holder != me:
            self._cond.wait()

    def sleep_until(self, t_robot: float) -> None:
        """Block until robot time `t_robot` (the world advances once every task thread waits)."""
        me = threading.get_ident()
        with self._cond:
            if me not in self._keys:  # not a participant: nothing to share the world with
                self.robot.advance_to(t_robot - self.robot.epoch)
                return
            self._waits[me] = (t_robot - self.robot.epoch, self._keys[me])
            self._holder = None
            self._wait_turn(me)

    @contextlib.contextmanager
    def fork(self, n: int) -> Iterator[None]:
        me = threading.get_ident()
        with self._cond:
            key = self._keys.pop(me, None)
            if self._holder == me:
                self._holder = None
            self._joining += n
        try:
            yield
        finally:
            with self._cond:
                if key is not None:
                    self._keys[me] = key
                    self._waits[me] = (None, key)
                    self._wait_turn(me)

    @contextlib.contextmanager
    def participant(self, key: str) -> Iterator[None]:
        me = threading.get_ident()
        with self._cond:
            self._joining -= 1
            self._keys[me] = key
            self._waits[me] = (None, key)
            self._wait_turn(me)
        try:
            yield
        finally:
            with self._cond:
                del self._keys[me]
                self._waits.pop(me, None)
                if self._holder == me:
                    self._holder = None
                self._schedule()


class MarkerState:
    """The marker's pixel position in each camera, concatenated; None if any view misses it."""

    def __init__(
        self,
        robot: Any,
        cameras: list[str],
        marker: MarkerConfig,
        detect: Callable[[np.ndarray, MarkerConfig], Detection | None],
    ):
        self.robot, self.cameras, self.marker, self.detect = robot, cameras, marker, detect

    def read(self) -> np.ndarray | None:
        out = []
        for cam in self.cameras:
            det = self.detect(self.robot.render(cam), self.marker)
            if det is None:
                return None
            out += [det.x, det.y]
        return np.array(out)


class JointState:
    """Encoder angles of some joints (iCub reaching: the eyes)."""

    def __init__(self, robot: Any, joints: list[str]):
        self.robot, self.joints = robot, joints

    def read(self) -> np.ndarray:
        return self.robot.encoders(self.joints)


class FixatedState:
    """A joint state read only once another task's marker state is at its goal, as `fixation` says (as
    confsm.envs.hal.FixatedState)."""

    def __init__(self, joints: JointState, marker: MarkerState, fixation: Fixation, threads: DirectThreads):
        self.joints, self.marker, self.fixation, self.threads = joints, marker, fixation, threads

    def read(self) -> np.ndarray | None:
        fx = self.fixation
        t = self.threads.now()
        deadline = t + fx.wait
        while not fx.holds(self.marker.read()):
            if t >= deadline:
                return None
            t = min(t + fx.poll, deadline)
            self.threads.sleep_until(t)
        return self.joints.read()


class DirectEnvironment(Environment):
    """One task's motor group and state on the direct robot (implements `confsm.core.env.Environment`; no
    capabilities, as the HAL's)."""

    def __init__(self, task: Any, interval: float, robot: Any, state: Any, threads: DirectThreads):
        self.task, self.interval, self.robot, self.state, self.threads = task, interval, robot, state, threads
        self.joints = list(task.joints)
        self.state_dim, self.motor_dim = task.state_dim, task.motor_dim
        cfg = robot.joint_cfg
        self.low = np.array([cfg[n].min for n in self.joints])
        self.high = np.array([cfg[n].max for n in self.joints])
        robot.enable(self.joints)
        self._last: np.ndarray | None = None

    def observe(self) -> np.ndarray | None:
        self._last = self.state.read()
        return self._last

    def joint_positions(self) -> np.ndarray:
        return self.robot.encoders(self.joints)

    def _move(self, target: np.ndarray) -> float:
        """Move, wait for the motion and the rest of the interval; the robot time the command was sent."""
        t0 = self.threads.now()
        done = self.robot.position_move(self.joints, target) + self.robot.epoch
        self.threads.sleep_until(max(done, t0 + self.interval))
        return t0

    def step(self, u: np.ndarray):
        u = np.asarray(u, dtype=float)
        s = self._last if self._last is not None else self.observe()
        q = self.joint_positions()
        target = q + u  # as asked: the robot's card axes stop a joint at its limit, as on the HAL
        clipped = past_limits(target, self.low, self.high)
        t0 = self._move(target)
        s_next = self.state.read()
        self._last = s_next
        # What the joints did, as the HAL measures it (whole encoder ticks), not what was asked.
        done = self.joint_positions() - q
        return Transition(s=s, s_next=s_next, u_commanded=u, u_executed=done, clipped=clipped, time=t0)

    def move_to(self, q: np.ndarray) -> None:
        self._move(np.asarray(q, dtype=float))
        self._last = None

    def close(self) -> None:
        """The robot is shared between tasks and owned by `DirectEnvironments`."""


class DirectEnvironments(Mapping):
    """The environment factory `environment: direct` names: {task: DirectEnvironment} on one world.

    `exp.robot` (relative to the experiment file) is the robot config, with `exp.robot_overrides`;
    `threads` is the run's `TaskThreads`; `close()` releases the world.
    """

    def __init__(self, exp: Any, exp_path: str | Path, robot: RobotConfig | None = None):
        if robot is None:
            robot = load_robot(Path(exp_path).parent / exp.robot, list(exp.robot_overrides))
        self.robot = load_object(DIRECT_ROBOT)(robot)
        self.threads = DirectThreads(self.robot)
        try:
            self._envs = {name: self._environment(exp, name) for name in exp.tasks}
        except BaseException:
            self.robot.close()
            raise

    def _enable_part(self, name: str) -> None:
        parts = self.robot.cfg.can.parts
        if name not in parts:
            raise KeyError(f"robot {self.robot.cfg.name} has no part {name!r} (parts: {sorted(parts)})")
        self.robot.enable([j.name for j in parts[name].joints])

    def _marker(self, exp: Any, name: str) -> MarkerState:
        st = exp.tasks[name].state
        for cam in st.cameras:
            if cam not in self.robot.cfg.cameras:
                cams = sorted(self.robot.cfg.cameras)
                raise KeyError(f"robot {self.robot.cfg.name} has no camera {cam!r} (cameras: {cams})")
        marker = from_dict(MarkerConfig, st.marker_params, path=f"tasks.{name}.state.marker_params")
        return MarkerState(self.robot, list(st.cameras), marker, detect_marker)

    def _environment(self, exp: Any, name: str) -> DirectEnvironment:
        task = exp.tasks[name]
        self._enable_part(task.part)  # the HAL sets position mode on every board of a part it opens
        st = task.state
        if st.kind == "marker":
            state = self._marker(exp, name)
        else:
            self._enable_part(st.part)
            state = JointState(self.robot, list(st.joints))
            if st.fixated_within is not None:
                marker = self._marker(exp, exp.settlers()[name])
                state = FixatedState(state, marker, Fixation.of(exp, name), self.threads)
        return DirectEnvironment(task, exp.interval(name), self.robot, state, self.threads)

    def __getitem__(self, name: str) -> DirectEnvironment:
        return self._envs[name]

    def __iter__(self):
        return iter(self._envs)

    def __len__(self) -> int:
        return len(self._envs)

    def close(self) -> None:
        self.robot.close()
