"""The state readers (confsm/envs/state.py) on fake robot ports: FixatedState (the reaching gaze counts only while
fixation holds the hand at the image centres), the marker in several views, the HAL's joint reads; and
HalEnvironment.step with its error paths on a fake robot client (tests/fake_robot.py)."""

from pathlib import Path

import numpy as np
import pytest

from confsm.config import StateConfig, TaskConfig, load_experiment
from confsm.envs.hal import HalEnvironment, HalRobot
from confsm.envs.state import FixatedState, Fixation, JointState, MarkerState
from confsm.envs.vision import MarkerConfig
from confsm.evaluation.metrics import state_distance
from drivers.can.motion_control import MotionControlError, MotionNotConfirmed
from drivers.robot import load_robot
from drivers.robot_client import RobotClientError
from tests.fake_robot import MOTION_TIME, FakeMarker, FakeRobotClient

ROOT = Path(__file__).resolve().parents[1]

GOAL = [159.5, 119.5, 159.5, 119.5]
FIXATION = TaskConfig("head", ["v", "t", "g"], StateConfig(cameras=["left", "right"]), [0] * 4, [320, 240] * 2)
DIST = state_distance(FIXATION)  # pixels, mean over both views


class FakeClock:
    lockstep = False  # `drivers.clock.RobotTime`: a free-running robot

    def __init__(self):
        self.t, self.sleeps = 0.0, []

    def sleep_until(self, t, timeout=None):
        self.sleeps.append(t)
        self.t = max(self.t, t)
        return self.t


class Marker:
    """The hand's pixels in both views, by robot time: converging on the centres at `fixed_at`."""

    def __init__(self, fixed_at):
        self.fixed_at = fixed_at

    def read_after(self, t):
        off = 0.0 if t >= self.fixed_at else 40.0
        return np.array(GOAL) + off


class Joints:
    timeout = 5.0

    def read_after(self, t):
        return np.array([t, 1.0, 2.0])


def test_gaze_is_read_once_the_hand_is_fixated():
    clock = FakeClock()
    st = FixatedState(Joints(), Marker(fixed_at=10.3), Fixation(GOAL, DIST, within=10.0, wait=1.0, poll=0.2), clock)
    np.testing.assert_allclose(st.read_after(10.0), [10.4, 1.0, 2.0])
    np.testing.assert_allclose(clock.sleeps, [10.2, 10.4])  # polled at the fixation interval, robot time


def test_gaze_is_not_seen_when_fixation_does_not_hold_within_the_wait():
    clock = FakeClock()
    st = FixatedState(Joints(), Marker(fixed_at=99.0), Fixation(GOAL, DIST, within=10.0, wait=0.5, poll=0.2), clock)
    assert st.read_after(10.0) is None
    np.testing.assert_allclose(clock.sleeps, [10.2, 10.4, 10.5])


def test_a_lost_hand_is_not_fixated():
    clock = FakeClock()

    class Lost:
        def read_after(self, t):
            return None

    st = FixatedState(Joints(), Lost(), Fixation(GOAL, DIST, within=10.0, wait=0.0, poll=0.2), clock)
    assert st.read_after(3.0) is None and clock.sleeps == []


class Views:
    """A robot port's images: the marker (a green square at x 50-59, y 100-109) in the views named `seen`."""

    def __init__(self, seen):
        self.seen, self.rendered = set(seen), []

    def images_after(self, cameras, t):
        for cam in cameras:
            self.rendered.append(cam)
            image = np.zeros((240, 320, 3), np.uint8)
            if cam in self.seen:
                image[100:110, 50:60] = (0, 255, 0)
            yield image


def test_the_marker_state_is_its_pixels_in_every_view():
    views = Views({"left", "right"})
    np.testing.assert_allclose(MarkerState(views, ["left", "right"], MarkerConfig()).read_after(0.0), [54.5, 104.5] * 2)


def test_a_view_without_the_marker_ends_the_read():
    views = Views({"right"})
    assert MarkerState(views, ["left", "right"], MarkerConfig()).read_after(0.0) is None
    assert views.rendered == ["left"]  # the direct robot renders no view it need not


# ---------------------------------------------------------------- HalEnvironment.step on a fake robot client

JAMES_ROBOT = ROOT / "configs/robots/james.yaml"
JAMES_EXP = ROOT / "configs/experiments/james_active.yaml"
REACH = ["r_shoulder_yaw", "r_shoulder_pitch"]  # yaw in [-37, 45], pitch in [-60, 0]; homes 0 and -30


def reach_env(interval: float = 1.0):
    """James's reach task on a fake robot client: the marker moves with the two joints."""
    client = FakeRobotClient(load_robot(JAMES_ROBOT)).connect().configure().activate()
    motion = client.motion("right_arm")
    marker = FakeMarker(motion, REACH)
    task = TaskConfig("right_arm", REACH, StateConfig(cameras=["eye"]), [0.0, 0.0], [320.0, 240.0])
    return HalEnvironment(task, interval, motion, marker, client.clock, client.timeouts), client, marker


def test_a_step_moves_by_u_then_reads_the_state_after_the_motion():
    env, client, marker = reach_env()
    t0 = client.clock.now()
    s = env.observe()
    tr = env.step(np.array([5.0, -10.0]))
    np.testing.assert_allclose(s, [160.0, 165.0])  # home (0, -30)
    np.testing.assert_allclose(tr.u_executed, [5.0, -10.0])
    np.testing.assert_allclose(tr.s, s)
    np.testing.assert_allclose(tr.s_next, [170.0, 180.0])
    assert not tr.clipped and tr.unconfirmed is None and tr.time == t0
    # The interval waited out in robot time (the move took MOTION_TIME of it), the motion confirmed at its
    # end, and the state read from a frame after that.
    assert MOTION_TIME < 1.0 and marker.reads[-1] == t0 + 1.0 == client.clock.now()
    # The next step starts from this step's s_next without looking again.
    reads = len(marker.reads)
    tr2 = env.step(np.array([0.0, 0.0]))
    np.testing.assert_allclose(tr2.s, tr.s_next)
    assert len(marker.reads) == reads + 1


def test_a_step_past_a_joint_limit_is_clipped_to_it():
    env, client, _ = reach_env()
    tr = env.step(np.array([100.0, 50.0]))  # yaw 0 + 100 > 45, pitch -30 + 50 > 0
    assert tr.clipped
    np.testing.assert_allclose(tr.u_commanded, [100.0, 50.0])
    np.testing.assert_allclose(tr.u_executed, [45.0, 30.0])
    np.testing.assert_allclose(client.parts["right_arm"].moves[-1][1], [100.0, 20.0])  # sent as asked: the card clamps
    assert not env.step(np.array([0.0, 0.0])).clipped  # at the limit, not past it


def test_a_lost_marker_gives_a_step_without_s_next_and_the_next_step_looks_again():
    env, _, marker = reach_env()
    env.observe()
    marker.lost = True
    tr = env.step(np.array([1.0, 1.0]))
    assert tr.s is not None and tr.s_next is None
    np.testing.assert_allclose(tr.u_executed, [1.0, 1.0])  # the joints moved all the same
    marker.lost = False
    reads = len(marker.reads)
    tr2 = env.step(np.array([1.0, 1.0]))
    assert len(marker.reads) == reads + 2  # observed before moving, then after
    assert tr2.s is not None and tr2.s_next is not None


def test_a_motion_the_encoders_do_not_confirm_is_stored_invalid():
    env, client, marker = reach_env()
    env.observe()
    client.parts["right_arm"].fail_with = MotionNotConfirmed("right_arm", "r_shoulder_yaw", "stuck at 0.0 deg")
    t0 = client.clock.now()
    tr = env.step(np.array([3.0, 3.0]))
    assert tr.s_next is None and tr.unconfirmed == "stuck at 0.0 deg" and env.unconfirmed == 1
    np.testing.assert_allclose(tr.u_executed, [0.0, 0.0])  # measured: the joints did not move
    assert client.clock.now() == t0 + 1.0  # the interval is kept all the same
    tr2 = env.step(np.array([3.0, 3.0]))  # the robot goes on; the next step observes afresh
    assert tr2.s is not None and tr2.unconfirmed is None and env.last_error is None


def test_a_motion_error_that_is_not_a_missed_target_stops_the_run():
    env, client, _ = reach_env()
    client.parts["right_arm"].move_error = MotionControlError("right_arm", "r_shoulder_yaw", "fault: overcurrent")
    with pytest.raises(MotionControlError, match="overcurrent"):
        env.step(np.array([1.0, 0.0]))


def test_the_hal_reads_joints_from_broadcasts_stamped_after_t():
    client = FakeRobotClient(load_robot(JAMES_ROBOT)).connect().configure().activate()
    t = client.clock.now()  # the fake's broadcasts are stamped now: the read waits for the next one
    np.testing.assert_allclose(JointState(HalRobot(client), "right_arm", REACH).read_after(t), [0.0, -30.0])
    assert client.clock.sleeps == [t + 0.005]


def test_hal_robot_builds_environments_on_the_activated_parts_of_a_client():
    exp = load_experiment(JAMES_EXP)
    assert HalRobot.parts(exp) == ["right_arm"]
    client = FakeRobotClient(load_robot(JAMES_ROBOT))
    hal = HalRobot(client)
    client.connect()
    with pytest.raises(RobotClientError):
        hal.part("right_arm")  # configured and activated by the caller, never on first use
    client.configure(HalRobot.parts(exp)).activate(HalRobot.parts(exp))
    env = hal.environment(exp, "reach")
    assert env.motion is client.parts["right_arm"] and env.clock is client.clock
    np.testing.assert_allclose(env.low, [-37.0, -60.0])
    np.testing.assert_allclose(env.high, [45.0, 0.0])
    hal.close()
    assert client.stage == "closed" and client.parts["right_arm"].closed


def test_a_step_past_a_coupled_limit_is_shortened_and_clipped():
    """iCub's eye pans (version +- vergence / 2) stop at +-50 deg, which neither joint's own box knows: the
    step is shortened along itself to the limit and said clipped; a step inside it is left as it is."""
    from confsm.envs.hal import within_coupled
    from drivers.can.config import CoupledLimit

    eyes = [CoupledLimit({"v": 1.0, "g": 0.5}, -50.0, 50.0), CoupledLimit({"v": 1.0, "g": -0.5}, -50.0, 50.0)]
    joints = ["t", "v", "g"]
    q = np.array([0.0, 40.0, 10.0])  # left eye at 45 deg
    u, clipped = within_coupled(q, np.array([2.0, 4.0, 4.0]), joints, eyes)  # left eye would go to 51 deg
    assert clipped and np.allclose(u, np.array([2.0, 4.0, 4.0]) * 5 / 6)
    assert abs((q + u) @ np.array([0.0, 1.0, 0.5]) - 50.0) < 1e-9
    u, clipped = within_coupled(q, np.array([1.0, -3.0, 2.0]), joints, eyes)
    assert not clipped and np.allclose(u, [1.0, -3.0, 2.0])
    u, clipped = within_coupled(q, np.array([0.0, 9.0, 0.0]), ["t", "v", "x"], eyes)  # vergence not commanded
    assert not clipped
