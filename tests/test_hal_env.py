"""FixatedState: the reaching gaze counts only while fixation holds the hand at the image centres."""

import numpy as np

from confsm.config import StateConfig, TaskConfig
from confsm.hal_env import FixatedState
from confsm.metrics import state_distance

GOAL = [159.5, 119.5, 159.5, 119.5]
FIXATION = TaskConfig("head", ["v", "t", "g"], StateConfig(cameras=["left", "right"]), [0] * 4, [320, 240] * 2)
DIST = state_distance(FIXATION)  # pixels, mean over both views


class FakeClock:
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
    st = FixatedState(Joints(), Marker(fixed_at=10.3), GOAL, DIST, within=10.0, wait=1.0, poll=0.2, clock=clock)
    np.testing.assert_allclose(st.read_after(10.0), [10.4, 1.0, 2.0])
    np.testing.assert_allclose(clock.sleeps, [10.2, 10.4])  # polled at the fixation interval, robot time


def test_gaze_is_not_seen_when_fixation_does_not_hold_within_the_wait():
    clock = FakeClock()
    st = FixatedState(Joints(), Marker(fixed_at=99.0), GOAL, DIST, within=10.0, wait=0.5, poll=0.2, clock=clock)
    assert st.read_after(10.0) is None
    np.testing.assert_allclose(clock.sleeps, [10.2, 10.4, 10.5])


def test_a_lost_hand_is_not_fixated():
    clock = FakeClock()

    class Lost:
        def read_after(self, t):
            return None

    st = FixatedState(Joints(), Lost(), GOAL, DIST, within=10.0, wait=0.0, poll=0.2, clock=clock)
    assert st.read_after(3.0) is None and clock.sleeps == []
