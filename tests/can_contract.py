"""HIL contract: MotionControl driving emulated cards over a real python-can bus.

A transport's test subclasses `MotionControlContract` and provides a `rig` fixture whose
object has:
- `bus`: the host-side python-can bus (the cards are served on the same bus elsewhere:
  a thread, another process, another host);
- `joints`: list[JointConfig] the cards serve (usually `CONTRACT_JOINTS`);
- optional `part` (str), `tolerance` (deg; default 0.25, raise it for a lagging backend);
- optional `inject_fault(joint: JointConfig, bits: int)`; without it the fault check skips.
  A rig with the cards in another process can implement it through the card server's
  stdin (`fault BOARD CHANNEL BITS`, see drivers/can/card_server.py).
Each check leaves the cards idle, fault-free and broadcasting as at boot, so a rig may be
shared by a whole class; only `test_boots_idle...` relies on the cards being fresh (it
checks the idle state a previous check leaves too).
"""

import time

import numpy as np
import pytest

from drivers.can import protocol as p
from drivers.can.config import JointConfig
from drivers.can.motion_control import JointFault, JointStatus, MotionControl, ReplyTimeout, StaleEncoders

# Two boards: both channels of board 1 (one encoder reversed), one channel of board 2.
CONTRACT_JOINTS = [
    JointConfig("j0", board=1, channel=0, ticks_per_deg=11.375, min=-30.0, max=60.0, ref_speed=60.0),
    JointConfig("j1", board=1, channel=1, ticks_per_deg=-11.375, min=-45.0, max=45.0, ref_speed=60.0),
    JointConfig("j2", board=2, channel=1, ticks_per_deg=100.0, min=-10.0, max=80.0, ref_speed=60.0),
]
WAIT = 20.0  # generous bound on any wait: the CI machine has 2 busy cores
MOVE_TIME = 1.5  # s, the slow moves that checks interrupt or observe in flight


def fresh_encoders(mc: MotionControl, after: float) -> np.ndarray:
    """Positions from broadcasts all received after clock time `after`."""
    deadline = time.monotonic() + WAIT
    while True:
        pos, stamps = mc.encoders()
        if np.all(stamps > after):
            return pos
        assert time.monotonic() < deadline, "no fresh POSITION broadcasts"
        time.sleep(0.005)


def far_targets(mc: MotionControl, start: np.ndarray) -> np.ndarray:
    """A target per joint at least 30 % of its range away from `start`, inside the limits."""
    lo = np.array([j.min for j in mc.joints])
    hi = np.array([j.max for j in mc.joints])
    mid = (lo + hi) / 2
    return np.where(start < mid, lo + 0.8 * (hi - lo), lo + 0.2 * (hi - lo))


class MotionControlContract:
    @pytest.fixture
    def tol(self, rig) -> float:
        return getattr(rig, "tolerance", 0.25)

    @pytest.fixture
    def mc(self, rig):
        m = MotionControl(getattr(rig, "part", "test_part"), rig.joints, rig.bus, reply_timeout=2.0, stale_after=1.0)
        with m:
            yield m
            m.stale_after = 1.0
            m.set_broadcast_policy([p.Periodic.POSITION, p.Periodic.STATUS])
            m.set_control_mode(p.ControlMode.FORCE_IDLE)

    def test_discovery_finds_the_boards(self, mc):
        found = mc.discover(timeout=WAIT)
        assert set(mc.boards) <= set(found)
        for b in mc.boards:
            assert found[b].address == b and found[b].board_type == p.BoardType.MC4

    def test_boots_idle_and_ignores_a_move_while_idle(self, mc, tol):
        assert mc.control_modes() == [p.ControlMode.IDLE] * len(mc.joints)
        start = fresh_encoders(mc, after=mc.clock.now())
        mc.position_move(far_targets(mc, start))
        mc.read_encoders()  # a round trip: every board has handled the move by now
        assert fresh_encoders(mc, after=mc.clock.now()) == pytest.approx(start, abs=tol)
        assert mc.motion_done()
        assert mc.control_modes() == [p.ControlMode.IDLE] * len(mc.joints)

    def test_position_control_reaches_targets_and_encoders_follow(self, mc, tol):
        mc.set_control_mode("position")
        start = fresh_encoders(mc, after=mc.clock.now())
        targets = far_targets(mc, start)
        sent = mc.position_move(targets)
        assert sent == pytest.approx(targets)
        trace = []
        deadline = time.monotonic() + WAIT
        while not mc.motion_done():
            trace.append(mc.encoders()[0])
            assert time.monotonic() < deadline
            time.sleep(0.01)
        done_at = mc.wait_motion_done(timeout=WAIT)
        final = fresh_encoders(mc, after=done_at)
        assert final == pytest.approx(targets, abs=tol)
        # The broadcasts followed the motion: monotone from start to target, with values in between.
        trace = np.array([start, *trace, final])
        direction = np.sign(targets - start)
        steps = np.diff(trace, axis=0) * direction
        assert np.all(steps >= -tol), "encoders went backwards"
        between = (trace - start) * direction
        inside = (between > tol) & (between < np.abs(targets - start) - tol)
        assert inside.any(axis=0).all(), "no intermediate encoder values seen"

    def test_target_beyond_a_limit_stops_at_the_limit(self, mc, tol):
        mc.set_control_mode("position")
        hi = np.array([j.max for j in mc.joints])
        ends = mc.position_move(hi + 20.0)
        assert ends == pytest.approx(hi)  # where the host expects the cards to stop them
        assert mc.outside_limits == {j.name: 1 for j in mc.joints}  # reported, sent as asked
        mc.wait_motion_done(timeout=WAIT)
        assert fresh_encoders(mc, after=mc.clock.now()) == pytest.approx(hi, abs=tol)
        # The same past the other limit, in a raw frame from no MotionControl.
        j = mc.joints[0]
        speed = round(abs(200 * j.ticks_per_deg) / 10)
        mc.bus.send(
            p.encode_request(
                j.board, p.Cmd.POSITION_MOVE, j.channel, target=round((j.min - 50) * j.ticks_per_deg), speed=speed
            )
        )
        mc.read_encoders()
        mc.wait_motion_done(timeout=WAIT)
        assert fresh_encoders(mc, after=mc.clock.now())[0] == pytest.approx(j.min, abs=tol)

    def test_relative_move(self, mc, tol):
        mc.set_control_mode("position")
        start = fresh_encoders(mc, after=mc.clock.now())
        mid = np.array([(j.min + j.max) / 2 for j in mc.joints])
        deltas = np.where(start < mid, 15.0, -15.0)
        sent = mc.relative_move(deltas)
        assert sent == pytest.approx(start + deltas)
        done_at = mc.wait_motion_done(timeout=WAIT)
        assert fresh_encoders(mc, after=done_at) == pytest.approx(start + deltas, abs=tol)

    def test_motion_done_false_while_moving_then_true(self, mc):
        mc.set_control_mode("position")
        start = fresh_encoders(mc, after=mc.clock.now())
        targets = far_targets(mc, start)
        mc.set_ref_speeds(np.abs(targets - start) / MOVE_TIME)
        mc.position_move(targets)
        assert not mc.motion_done()
        mc.wait_motion_done(timeout=WAIT)
        assert mc.motion_done()

    def test_stop_halts_mid_trajectory(self, mc, tol):
        mc.set_control_mode("position")
        start = fresh_encoders(mc, after=mc.clock.now())
        targets = far_targets(mc, start)
        mc.set_ref_speeds(np.abs(targets - start) / MOVE_TIME)
        mc.position_move(targets)
        deadline = time.monotonic() + WAIT
        while np.min(np.abs(mc.encoders()[0] - start)) < 2.0:
            assert time.monotonic() < deadline, "joints did not start moving"
            time.sleep(0.01)
        mc.stop()
        done_at = mc.wait_motion_done(timeout=WAIT)
        held = fresh_encoders(mc, after=done_at)
        time.sleep(0.2)
        assert fresh_encoders(mc, after=mc.clock.now()) == pytest.approx(held, abs=tol)
        travelled = (held - start) / (targets - start)
        assert np.all(travelled > 0) and np.all(travelled < 0.9), travelled

    def test_encoder_query_agrees_with_broadcasts(self, mc, tol):
        mc.set_control_mode("position")
        mc.position_move(far_targets(mc, fresh_encoders(mc, after=mc.clock.now())))
        mc.wait_motion_done(timeout=WAIT)
        queried = mc.read_encoders()
        assert fresh_encoders(mc, after=mc.clock.now()) == pytest.approx(queried, abs=tol)

    def test_injected_fault_raises_joint_fault_naming_part_and_joint(self, mc, rig):
        inject = getattr(rig, "inject_fault", None)
        if inject is None:
            pytest.skip("this rig cannot inject faults")
        mc.set_control_mode("position")
        start = fresh_encoders(mc, after=mc.clock.now())
        j = mc.joints[1]
        inject(j, p.Fault.OVERCURRENT)
        deadline = time.monotonic() + WAIT
        while not mc.faults()[j.name]:  # the STATUS broadcast reporting it is on its way
            assert time.monotonic() < deadline, "no STATUS reported the fault"
            time.sleep(0.005)
        with pytest.raises(JointFault) as e:
            mc.position_move(far_targets(mc, start))
        assert (e.value.part, e.value.joint, e.value.faults) == (mc.part, j.name, p.Fault.OVERCURRENT)
        assert mc.part in str(e.value) and j.name in str(e.value) and "OVERCURRENT" in str(e.value)
        with pytest.raises(JointFault):
            mc.wait_motion_done(timeout=WAIT)
        assert mc.status()[j.board].joints[j.name] == JointStatus(p.Fault.OVERCURRENT, p.ControlMode.HW_FAULT)
        mc.set_control_mode("force_idle")  # clears the fault
        assert not mc.faults()[j.name]
        mc.set_control_mode("position")
        mc.position_move(far_targets(mc, start))
        mc.wait_motion_done(timeout=WAIT)

    def test_stale_encoder_stream_raises(self, mc):
        fresh_encoders(mc, after=mc.clock.now())
        mc.stale_after = 0.3
        mc.reply_timeout = 0.5  # what a stale call waits for a fresh broadcast before it raises: the test's length
        mc.set_broadcast_policy([p.Periodic.STATUS])
        deadline = time.monotonic() + WAIT
        while True:
            try:
                mc.encoders()
            except StaleEncoders as e:
                assert e.part == mc.part and e.joint in [j.name for j in mc.joints]
                assert "POSITION" in e.reason
                break
            assert time.monotonic() < deadline, "encoders never went stale"
            time.sleep(0.02)
        mc.set_broadcast_policy([p.Periodic.POSITION, p.Periodic.STATUS])
        deadline = time.monotonic() + WAIT
        while True:  # the stream comes back
            try:
                mc.encoders()
                break
            except StaleEncoders:
                assert time.monotonic() < deadline, "encoders stayed stale after re-enabling POSITION"
                time.sleep(0.02)

    def test_reply_timeout_names_part_and_joint(self, rig):
        ghost = JointConfig("ghost", board=13, channel=0)  # no card answers at address 13
        with MotionControl("ghost_part", [ghost], rig.bus, reply_timeout=0.2) as m, pytest.raises(ReplyTimeout) as e:
            m.control_modes()
        assert (e.value.part, e.value.joint) == ("ghost_part", "ghost")
        assert "GET_CONTROL_MODE" in str(e.value) and "board 13" in str(e.value)
