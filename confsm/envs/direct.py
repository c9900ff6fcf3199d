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

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from confsm.core.env import Environment, Environments, Transition
from confsm.envs.hal import past_limits, within_coupled
from confsm.envs.state import FixatedState, Fixation, JointState, MarkerState, StateReader
from confsm.envs.vision import MarkerConfig
from drivers.config import from_dict
from drivers.robot import RobotConfig, load_object, load_robot
from drivers.turns import Turns, Wait

DIRECT_ROBOT = "sim_bridge.direct:DirectRobot"  # the world, loaded by name


class DirectThreads(Turns):
    """`confsm.core.env.TaskThreads` and the robot clock of a direct robot: the tasks' threads take turns
    (`drivers.turns.Turns`, as on a lockstep robot's `drivers.clock.Clock`); when none is ready, the world
    advances to the earliest deadline and the thread waiting for it runs."""

    def __init__(self, robot: Any):
        super().__init__()
        self.robot = robot

    def now(self) -> float:
        return self.robot.now

    def _due(self, w: Wait) -> bool:
        return w.until <= self.robot.world.time + 1e-9

    def _stalled(self) -> int | None:
        if not self._waits:
            return None
        until, _, ident = min((w.until, w.key, i) for i, w in self._waits.items())
        self.robot.advance_to(until)
        return ident

    def sleep_until(self, t_robot: float) -> None:
        """Block until robot time `t_robot` (the world advances once every task thread waits)."""
        with self._cond:
            if not self._participates():  # nothing to share the world with
                self.robot.advance_to(t_robot - self.robot.epoch)
                return
            self._wait_turn(Wait(t_robot - self.robot.epoch))  # in world time, as the world compares


class DirectPort:
    """The state readers' robot port (`confsm.envs.state.RobotPort`) on the direct robot.

    It reads the world as it is: a task thread reads after a time it has waited for, and the world never
    runs ahead of a waiting thread, so the world is at that time.
    """

    def __init__(self, robot: Any, threads: DirectThreads):
        self.robot, self.threads = robot, threads

    def images_after(self, cameras: Sequence[str], t: float) -> Iterator[np.ndarray]:
        # Rendered as the reader asks: once a view misses the marker, the views after it are not rendered.
        return (self.robot.render(cam) for cam in cameras)

    def joints_after(self, part: str, joints: Sequence[str], t: float) -> np.ndarray:
        return self.robot.encoders(joints)  # the direct robot names its joints robot-wide, not per part

    def sleep_until(self, t: float) -> None:
        self.threads.sleep_until(t)


class DirectEnvironment(Environment):
    """One task's motor group and state on the direct robot (implements `confsm.core.env.Environment`; no
    capabilities, as the HAL's)."""

    def __init__(self, task: Any, interval: float, robot: Any, state: StateReader, threads: DirectThreads):
        self.task, self.interval, self.robot, self.state, self.threads = task, interval, robot, state, threads
        self.joints = list(task.joints)
        self.state_dim, self.motor_dim = task.state_dim, task.motor_dim
        self.coupled = robot.cfg.can.parts[task.part].coupled_limits
        cfg = robot.joint_cfg
        self.low = np.array([cfg[n].min for n in self.joints])
        self.high = np.array([cfg[n].max for n in self.joints])
        robot.enable(self.joints)
        self._last: np.ndarray | None = None

    def observe(self) -> np.ndarray | None:
        self._last = self.state.read_after(self.threads.now())
        return self._last

    def joint_positions(self) -> np.ndarray:
        return self.robot.encoders(self.joints)

    def _move(self, target: np.ndarray) -> float:
        """Move, wait for the motion and the rest of the interval; the robot time the command was sent."""
        t0 = self.threads.now()
        done = self.robot.position_move(target, self.joints) + self.robot.epoch
        self.threads.sleep_until(max(done, t0 + self.interval))
        return t0

    def step(self, u: np.ndarray):
        u = np.asarray(u, dtype=float)
        s = self._last if self._last is not None else self.observe()
        q = self.joint_positions()
        step, coupled = within_coupled(q, u, self.joints, self.coupled)
        target = q + step  # as asked: the robot's card axes stop a joint at its limit, as on the HAL
        clipped = coupled or past_limits(target, self.low, self.high)
        t0 = self._move(target)
        s_next = self.state.read_after(self.threads.now())
        self._last = s_next
        # What the joints did, as the HAL measures it (whole encoder ticks), not what was asked.
        done = self.joint_positions() - q
        return Transition(s=s, s_next=s_next, u_commanded=u, u_executed=done, clipped=clipped, time=t0)

    def move_to(self, q: np.ndarray) -> None:
        self._move(np.asarray(q, dtype=float))
        self._last = None

    def close(self) -> None:
        """The robot is shared between tasks and owned by `DirectEnvironments`."""


class DirectEnvironments(Environments):
    """The environment factory `environment: direct` names: {task: DirectEnvironment} on one world.

    `exp.robot` (relative to the experiment file) is the robot config, with `exp.robot_overrides`;
    `threads` is the run's `TaskThreads`; `close()` releases the world.
    """

    def __init__(self, exp: Any, exp_path: str | Path, robot: RobotConfig | None = None):
        if robot is None:
            robot = load_robot(Path(exp_path).parent / exp.robot, list(exp.robot_overrides))
        self.robot = load_object(DIRECT_ROBOT)(robot)
        self.threads = DirectThreads(self.robot)
        self.port = DirectPort(self.robot, self.threads)
        try:
            super().__init__({name: self._environment(exp, name) for name in exp.tasks}, self.threads)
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
        return MarkerState(self.port, list(st.cameras), marker)

    def _environment(self, exp: Any, name: str) -> DirectEnvironment:
        task = exp.tasks[name]
        self._enable_part(task.part)  # the HAL sets position mode on every board of a part it opens
        st = task.state
        state: StateReader
        if st.kind == "marker":
            state = self._marker(exp, name)
        else:
            self._enable_part(st.part)
            state = JointState(self.port, st.part, list(st.joints))
            if st.fixated_within is not None:
                marker = self._marker(exp, exp.settlers()[name])
                state = FixatedState(state, marker, Fixation.of(exp, name), self.port)
        return DirectEnvironment(task, exp.interval(name), self.robot, state, self.threads)

    def close(self) -> None:
        self.robot.close()
