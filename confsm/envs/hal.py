"""The learner's environment on the hardware interfaces: CAN motor control, Zenoh cameras, robot clock.

A step is what a robot program does on James or iCub: read the encoders, send POSITION_MOVE
targets (the cards stop a joint at its limit), wait for MOTION_DONE, wait out the step interval in the
robot's clock, then take the first frame captured after the motion ended and find the marker.
Nothing here knows whether a simulator or a real robot answers.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from confsm.config import ExperimentConfig, TaskConfig
from confsm.core.env import Environment, Transition
from confsm.core.state_space import Distance, state_distance
from confsm.envs.vision import MarkerConfig, detect_marker
from drivers.camera import CameraSubscriber, frames_after
from drivers.can.motion_control import MotionControl, MotionControlError, MotionNotConfirmed
from drivers.clock import RobotTime
from drivers.config import from_dict
from drivers.robot_client import ClientTimeouts, RobotClient

log = logging.getLogger(__name__)

# Joint targets this close to a limit count as reached, not clipped (encoder quantisation).
CLIP_TOLERANCE_DEG = 1e-6
# Robot s between MOTION_DONE polls (and encoder checks while a joint settles): a step waits out its whole
# interval anyway, so a finer poll only adds lockstep stops.
MOTION_POLL = 0.02


def past_limits(target: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    """Whether any joint target lies beyond its limits (where the card stops it), by more than the tolerance."""
    return bool(np.any((target < low - CLIP_TOLERANCE_DEG) | (target > high + CLIP_TOLERANCE_DEG)))


# The wall-clock bounds on waiting for the robot live with the robot client (drivers/robot_client.py).
HalTimeouts = ClientTimeouts


class MarkerState:
    """State = marker pixel position (x, y) in each camera, concatenated; None if any view misses it."""

    def __init__(self, cameras: list[CameraSubscriber], marker: MarkerConfig, timeout: float):
        self.cameras, self.marker, self.timeout = cameras, marker, timeout

    def read_after(self, t: float) -> np.ndarray | None:
        out = []
        for frame in frames_after(self.cameras, t, self.timeout):
            det = detect_marker(frame.image, self.marker)
            if det is None:
                return None
            out += [det.x, det.y]
        return np.array(out)


class JointState:
    """State = encoder angles of some joints (iCub reaching: the eyes' version, tilt, vergence)."""

    def __init__(self, motion: MotionControl, joints: list[str], clock: RobotTime, timeout: float):
        self.motion, self.joints, self.clock, self.timeout = motion, joints, clock, timeout

    def read_after(self, t: float) -> np.ndarray:
        # The broadcasts come every 5 ms robot time: wait for one stamped after t.
        pos, stamps = self.motion.encoders(self.joints)
        wait = 0.005
        while stamps.min() <= t:
            self.clock.sleep_until(t + wait, timeout=self.timeout)
            pos, stamps = self.motion.encoders(self.joints)
            wait *= 2
        return pos


@dataclass(frozen=True)
class Fixation:
    """When a fixated joint state is read: once `dist(marker, goal) <= within`, the marker looked at every
    `poll` robot seconds for up to `wait` (the HAL's and the direct robot's `FixatedState`)."""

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

    def __init__(self, joints: JointState, marker: MarkerState, fixation: Fixation, clock: RobotTime):
        self.joints, self.marker, self.fixation, self.clock = joints, marker, fixation, clock

    def read_after(self, t: float) -> np.ndarray | None:
        fx = self.fixation
        deadline = t + fx.wait
        while not fx.holds(self.marker.read_after(t)):
            if t >= deadline:
                return None
            t = min(t + fx.poll, deadline)
            self.clock.sleep_until(t, timeout=self.joints.timeout)
        return self.joints.read_after(t)


class HalEnvironment(Environment):
    """One task's motor group and state on the robot (implements `confsm.core.env.Environment`; no capabilities:
    its transitions carry no posture)."""

    def __init__(
        self,
        task: TaskConfig,
        interval: float,
        motion: MotionControl,
        state: MarkerState | JointState | FixatedState,
        clock: RobotTime,
        timeouts: HalTimeouts,
    ):
        self.task, self.interval, self.motion, self.state, self.clock = task, interval, motion, state, clock
        self.timeouts = timeouts
        self.joints = list(task.joints)
        self.state_dim, self.motor_dim = task.state_dim, task.motor_dim
        cfg = {j.name: j for j in motion.joints}
        self.low = np.array([cfg[n].min for n in self.joints])
        self.high = np.array([cfg[n].max for n in self.joints])
        self._last: np.ndarray | None = None
        self.unconfirmed = 0  # steps whose motion the encoders did not confirm (stored invalid)
        self.last_error: MotionNotConfirmed | None = None

    def observe(self) -> np.ndarray | None:
        self._last = self.state.read_after(self.clock.now())
        return self._last

    def joint_positions(self) -> np.ndarray:
        return self.motion.encoders(self.joints)[0]

    def _move(self, target: np.ndarray) -> tuple[float, float | None]:
        """Send targets, wait out the interval, then until the encoders confirm them; (sent, done) robot
        times, done None when the motion was not confirmed (the error is in `last_error`).

        The motion is confirmed when the interval ends (at once, where the joints got there by then), not
        polled toward it: each poll is a stop of a lockstep world, and the step waits the interval out anyway."""
        t0 = self.clock.now()
        self.last_error = None
        try:
            self.motion.position_move(target, self.joints)
            self.clock.sleep_until(t0 + self.interval, timeout=self.timeouts.clock)
            t_done = self.motion.wait_motion_done(self.timeouts.motion, poll=MOTION_POLL, joints=self.joints)
        except MotionNotConfirmed as e:
            self.unconfirmed += 1
            self.last_error, t_done = e, None
            log.warning("step at robot time %.3f not confirmed (stored invalid): %s", t0, e)
        return t0, t_done

    def step(self, u: np.ndarray) -> Transition:
        """One step; `u_executed` is what the encoders measured (after minus before). A step whose motion
        is not confirmed has `s_next` None (stored invalid, never learned from) and `unconfirmed` set
        to the reason."""
        u = np.asarray(u, dtype=float)
        s = self._last if self._last is not None else self.observe()
        q = self.joint_positions()
        target = q + u  # as asked: the card owns the limits and stops the joint there
        clipped = past_limits(target, self.low, self.high)
        t0, t_done = self._move(target)
        try:
            u_executed = self.joint_positions() - q
        except MotionControlError:
            if t_done is not None:
                raise
            u_executed = target - q  # the step is invalid anyway; what was asked for, not a measure
        if t_done is None:
            self._last = None
            why = self.last_error.reason
            return Transition(s, None, u, u_executed, clipped, t0, unconfirmed=why)
        s_next = self.state.read_after(t_done)
        self._last = s_next
        return Transition(s=s, s_next=s_next, u_commanded=u, u_executed=u_executed, clipped=clipped, time=t0)

    def move_to(self, q: np.ndarray) -> None:
        self._move(np.asarray(q, dtype=float))
        self._last = None

    def close(self) -> None:
        """Resources are shared between tasks and owned by `HalRobot`."""


class HalRobot:
    """The learner's use of one robot: its tasks' environments on a `drivers.robot_client.RobotClient`.

    The client's life cycle is the caller's (`confsm.compose.open_robot`: connect, configure and activate
    the parts `HalRobot.parts(exp)` names, then build the environments); `close()` closes the client.
    """

    def __init__(self, client: RobotClient):
        self.client = client
        self.robot, self.clock, self.timeouts = client.robot, client.clock, client.timeouts

    @staticmethod
    def parts(exp: ExperimentConfig) -> list[str]:
        """The parts an experiment's tasks move or read joint states from, in task order."""
        names: list[str] = []
        for task in exp.tasks.values():
            if task.state.kind != "marker" and task.state.part not in names:
                names.append(task.state.part)
            if task.part not in names:
                names.append(task.part)
        return names

    def part(self, name: str) -> MotionControl:
        """The MotionControl of an active part (the client configured and activated it)."""
        return self.client.motion(name)

    def camera(self, name: str) -> CameraSubscriber:
        """The subscriber of camera `name`, shared by the task threads that read it."""
        return self.client.camera(name)

    def _marker(self, exp: ExperimentConfig, task_name: str) -> MarkerState:
        st = exp.tasks[task_name].state
        marker = from_dict(MarkerConfig, st.marker_params, path=f"tasks.{task_name}.state.marker_params")
        return MarkerState([self.camera(c) for c in st.cameras], marker, self.timeouts.frame)

    def environment(self, exp: ExperimentConfig, task_name: str) -> HalEnvironment:
        task = exp.tasks[task_name]
        st = task.state
        if st.kind == "marker":
            state = self._marker(exp, task_name)
        else:
            state = JointState(self.part(st.part), list(st.joints), self.clock, self.timeouts.frame)
            if st.fixated_within is not None:
                marker = self._marker(exp, exp.settlers()[task_name])
                state = FixatedState(state, marker, Fixation.of(exp, task_name), self.clock)
        return HalEnvironment(task, exp.interval(task_name), self.part(task.part), state, self.clock, self.timeouts)

    def close(self) -> None:
        self.client.close()
