"""The learner's environment on the hardware interfaces: CAN motor control, Zenoh cameras, robot clock.

A step is what a robot program does on James or iCub: read the encoders, send POSITION_MOVE
targets (the cards stop a joint at its limit), wait for MOTION_DONE, wait out the step interval in the
robot's clock, then take the first frame captured after the motion ended and find the marker.
Nothing here knows whether a simulator or a real robot answers.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from confsm.config import ExperimentConfig, TaskConfig
from confsm.core.env import Environment, Transition
from confsm.envs.state import FixatedState, Fixation, JointState, MarkerState, StateReader
from confsm.envs.vision import MarkerConfig
from drivers.camera import CameraSubscriber, frames_after
from drivers.can.config import CoupledLimit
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


def within_coupled(
    q: np.ndarray, u: np.ndarray, joints: Sequence[str], limits: Sequence[CoupledLimit]
) -> tuple[np.ndarray, bool]:
    """The step `u` from `q` (degrees, in `joints` order) shortened along itself so that its target keeps every
    coupled limit of the commanded joints (which no card's own box knows), and whether it had to be: such a
    step is clipped, as one past a joint's limit, instead of ending short of a target no joint can reach."""
    index = {n: i for i, n in enumerate(joints)}
    scale = 1.0
    for lim in limits:
        if not set(lim.weights) <= set(index):
            continue  # a joint of it is not commanded here: nothing this step can break
        w = np.zeros(len(joints))
        for name, weight in lim.weights.items():
            w[index[name]] = weight
        now, du = float(w @ q), float(w @ u)
        for bound, side in ((lim.max, 1.0), (lim.min, -1.0)):
            if side * (now + du - bound) > CLIP_TOLERANCE_DEG and side * du > 0:
                scale = min(scale, max(0.0, side * (bound - now) / (side * du)))
    return (u * scale, True) if scale < 1.0 else (u, False)


# The wall-clock bounds on waiting for the robot live with the robot client (drivers/robot_client.py).
HalTimeouts = ClientTimeouts


class HalEnvironment(Environment):
    """One task's motor group and state on the robot (implements `confsm.core.env.Environment`; no capabilities:
    its transitions carry no posture)."""

    def __init__(
        self,
        task: TaskConfig,
        interval: float,
        motion: MotionControl,
        state: StateReader,
        clock: RobotTime,
        timeouts: HalTimeouts,
        coupled: Sequence[CoupledLimit] = (),
    ):
        self.task, self.interval, self.motion, self.state, self.clock = task, interval, motion, state, clock
        self.timeouts, self.coupled = timeouts, list(coupled)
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
        step, coupled = within_coupled(q, u, self.joints, self.coupled)
        target = q + step  # as asked: the card owns each joint's limits and stops the joint there
        clipped = coupled or past_limits(target, self.low, self.high)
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
    """The learner's use of one robot: its tasks' environments on a `drivers.robot_client.RobotClient`, and the
    robot port (`confsm.envs.state.RobotPort`) their state readers read it through.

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

    # The robot port. Its waits are bounded (wall clock) as a frame's: a state read waits for its frames.

    def images_after(self, cameras: Sequence[str], t: float) -> list[np.ndarray]:
        """Each camera's newest frame captured after `t`, waited for together (one lockstep step)."""
        return [f.image for f in frames_after([self.camera(c) for c in cameras], t, self.timeouts.frame)]

    def joints_after(self, part: str, joints: Sequence[str], t: float) -> np.ndarray:
        motion = self.part(part)
        # The broadcasts come every 5 ms robot time: wait for one stamped after t.
        pos, stamps = motion.encoders(joints)
        wait = 0.005
        while stamps.min() <= t:
            self.sleep_until(t + wait)
            pos, stamps = motion.encoders(joints)
            wait *= 2
        return pos

    def sleep_until(self, t: float) -> None:
        self.clock.sleep_until(t, timeout=self.timeouts.frame)

    def _marker(self, exp: ExperimentConfig, task_name: str) -> MarkerState:
        st = exp.tasks[task_name].state
        marker = from_dict(MarkerConfig, st.marker_params, path=f"tasks.{task_name}.state.marker_params")
        for c in st.cameras:
            self.camera(c)  # subscribed (and its name checked) as the task is built, not at its first read
        return MarkerState(self, list(st.cameras), marker)

    def environment(self, exp: ExperimentConfig, task_name: str) -> HalEnvironment:
        task = exp.tasks[task_name]
        st = task.state
        state: StateReader
        if st.kind == "marker":
            state = self._marker(exp, task_name)
        else:
            state = JointState(self, st.part, list(st.joints))
            if st.fixated_within is not None:
                marker = self._marker(exp, exp.settlers()[task_name])
                state = FixatedState(state, marker, Fixation.of(exp, task_name), self)
        coupled = self.robot.can.parts[task.part].coupled_limits
        motion = self.part(task.part)
        return HalEnvironment(task, exp.interval(task_name), motion, state, self.clock, self.timeouts, coupled)

    def close(self) -> None:
        self.client.close()
