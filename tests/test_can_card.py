"""Emulated card firmware driven directly through handle()/tick() with a fake clock."""

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_can_protocol import layout_values

from drivers.can import protocol as p
from drivers.can.backend import IdealJoint
from drivers.can.card import STATUS_PERIOD, MotorCard, cards_for
from drivers.can.config import JointConfig
from drivers.can.protocol import POSITION_PERIOD
from drivers.can.rack import CardRack

TPD = 11.375
DT = 0.001


class Card:
    """A card plus a fake clock that ticks in 1 ms steps, collecting what it sends."""

    def __init__(self, joints, address=1):
        self.joints = joints
        self.backends = {j.channel: IdealJoint(j.home) for j in joints}
        self.card = MotorCard(address, joints, self.backends)
        self.address = address
        self.n = 0  # ticks so far; time = n * DT
        self.sent: list[can.Message] = []

    @property
    def now(self) -> float:
        return self.n * DT

    def send(self, cmd, joint=0, **values) -> list[can.Message]:
        return self.card.handle(p.encode_request(self.address, cmd, joint, **values), self.now)

    def query(self, cmd, joint=0) -> dict[str, int]:
        (rep,) = self.send(cmd, joint)
        return p.decode_reply(rep).values

    def run(self, seconds: float) -> list[can.Message]:
        out = []
        for _ in range(round(seconds / DT)):
            out += self.card.tick(self.now)
            self.n += 1
        self.sent += out
        return out

    def pos(self, ch=0) -> float:
        return self.backends[ch].position


def two_joints(**kw):
    a = dict(min=-30.0, max=60.0, ref_speed=50.0) | kw
    return [JointConfig("j0", 1, 0, ticks_per_deg=TPD, **a), JointConfig("j1", 1, 1, ticks_per_deg=-TPD, **a)]


@pytest.fixture
def c():
    card = Card(two_joints())
    card.run(0.01)
    return card


def positions(msgs):
    return [p.decode_position(m) for m in msgs if p.parse_id(m.arbitration_id)[::2] == (1, p.Periodic.POSITION)]


def statuses(msgs):
    return [p.decode_status(m)[1] for m in msgs if p.parse_id(m.arbitration_id)[::2] == (1, p.Periodic.STATUS)]


def test_boots_idle_and_announces_status():
    card = Card(two_joints())
    out = card.run(DT)
    (status,) = statuses(out)
    assert status.mode0 == status.mode1 == p.ControlMode.IDLE
    assert status.faults0 == status.faults1 == status.rx_errors == 0
    assert card.query(p.Cmd.GET_CONTROL_MODE, 1) == {"mode": p.ControlMode.IDLE}


def test_position_move_ignored_while_idle(c):
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(40 * TPD), speed=0)
    c.run(0.5)
    assert c.pos(0) == 0.0
    assert c.card.ignored["position_move_not_in_position_mode"] == 1
    assert c.query(p.Cmd.MOTION_DONE) == {"done": 1}


def test_trajectory_lasts_distance_over_speed_and_is_smooth(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    target = 500  # ticks, at 50 x 10 ticks/s: 1 s
    c.send(p.Cmd.POSITION_MOVE, 0, target=target, speed=50)
    start = c.n
    trace = []
    while c.query(p.Cmd.MOTION_DONE)["done"] == 0:
        c.run(DT)
        trace.append(c.pos(0) * TPD)
    assert c.n - start == 1001  # ticks at 0, 1, ..., 1000 ms: done exactly when the trajectory ends
    assert trace[-1] == pytest.approx(target)
    assert trace[500] == pytest.approx(target / 2)  # minimum jerk: symmetric about the middle
    steps = [b - a for a, b in zip(trace, trace[1:], strict=False)]
    assert min(steps) >= -1e-9  # no overshoot, no reversal
    assert max(steps) == pytest.approx(1.875 * 500 * DT, rel=0.01)  # peak speed of minimum jerk


def test_speed_zero_means_ref_speed(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(25 * TPD), speed=0)  # 25 deg at 50 deg/s
    c.run(0.495)
    assert c.query(p.Cmd.MOTION_DONE)["done"] == 0
    c.run(0.01)
    assert c.query(p.Cmd.MOTION_DONE)["done"] == 1
    assert c.pos(0) == pytest.approx(25, abs=1 / TPD)


def test_interrupting_move_keeps_reference_velocity_continuous(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=500, speed=100)
    trace = []
    for _ in range(300):
        c.run(DT)
        trace.append(c.pos(0))
    c.send(p.Cmd.POSITION_MOVE, 0, target=-200, speed=100)
    for _ in range(300):
        c.run(DT)
        trace.append(c.pos(0))
    steps = [b - a for a, b in zip(trace, trace[1:], strict=False)]
    jumps = [abs(b - a) for a, b in zip(steps, steps[1:], strict=False)]
    assert max(jumps) < 0.01  # deg per tick per tick: no velocity step at the switch


@pytest.mark.parametrize("tpd", [TPD, -TPD])
def test_target_clamped_to_configured_limits(tpd):
    card = Card([JointConfig("j", 2, 0, ticks_per_deg=tpd, min=-30, max=60, ref_speed=200)], address=2)
    card.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    card.send(p.Cmd.POSITION_MOVE, 0, target=round(500 * tpd), speed=0)
    card.run(3.0)
    assert card.pos() == pytest.approx(60)
    card.send(p.Cmd.POSITION_MOVE, 0, target=round(-500 * tpd), speed=0)
    card.run(3.0)
    assert card.pos() == pytest.approx(-30)


def test_limits_narrow_but_never_widen_past_config(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.SET_MAX_POSITION, 0, ticks=round(20 * TPD))
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(50 * TPD), speed=0)
    c.run(2.0)
    assert c.pos(0) == pytest.approx(20, abs=1 / TPD)
    c.send(p.Cmd.SET_MAX_POSITION, 0, ticks=round(1000 * TPD))  # beyond config: config limit
    assert c.card.limits(0)[1] == pytest.approx(60 * TPD)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(1000 * TPD), speed=0)
    c.run(2.0)
    assert c.pos(0) == pytest.approx(60)


def test_narrowing_below_the_target_retargets_within(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(50 * TPD), speed=0)
    c.run(1.5)
    c.send(p.Cmd.SET_MAX_POSITION, 0, ticks=round(10 * TPD))
    c.run(2.0)
    assert c.pos(0) == pytest.approx(10, abs=1 / TPD)


def test_crossing_limits_are_rejected_as_malformed(c):
    c.send(p.Cmd.SET_MIN_POSITION, 0, ticks=round(10 * TPD))
    c.send(p.Cmd.SET_MAX_POSITION, 0, ticks=round(5 * TPD))
    assert c.card.errors["bad_value"] == 1
    assert c.card.limits(0) == (round(10 * TPD), 60 * TPD)


def test_position_broadcast_every_5ms_and_policy(c):
    out = c.run(0.1)
    pos = positions(out)
    assert len(pos) == round(0.1 / POSITION_PERIOD)
    c.send(p.Cmd.SET_BCAST_POLICY, 0, mask=p.policy_bit(p.Periodic.STATUS))
    assert positions(c.run(0.1)) == []
    c.send(p.Cmd.SET_BCAST_POLICY, 0, mask=0)
    assert c.run(STATUS_PERIOD + 0.1) == []


def test_broadcast_carries_both_encoders_in_ticks(c):
    c.backends[0].position, c.backends[1].position = 10.0, -20.0
    (board, t0, t1), *_ = positions(c.run(0.005))
    assert (board, t0, t1) == (1, round(10 * TPD), round(-20 * -TPD))


def test_status_on_change_and_every_5s(c):
    assert statuses(c.run(1.0)) == []
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION)
    (st1,) = statuses(c.run(1.0))
    assert st1.mode1 == p.ControlMode.POSITION and st1.mode0 == p.ControlMode.IDLE
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION)  # no change, no STATUS
    assert statuses(c.run(1.0)) == []
    assert len(statuses(c.run(STATUS_PERIOD))) == 1


def test_stop_halts_mid_trajectory(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(50 * TPD), speed=0)
    c.run(0.5)
    c.send(p.Cmd.STOP_TRAJECTORY, 0)
    c.run(DT)
    held = c.pos(0)
    assert 0 < held < 50
    assert c.query(p.Cmd.MOTION_DONE)["done"] == 1
    c.run(1.0)
    assert c.pos(0) == held


def test_velocity_mode_moves_and_stops_at_limit(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.VELOCITY)
    c.send(p.Cmd.VELOCITY_MOVE, 0, vel=23, acc=0)  # 230 ticks/s, about 20 deg/s
    c.run(1.0)  # the first tick only takes over: 999 ms of motion
    assert c.pos(0) * TPD == pytest.approx(230 * 0.999)
    assert c.query(p.Cmd.MOTION_DONE)["done"] == 0
    c.run(5.0)
    assert c.pos(0) == pytest.approx(60)
    c.send(p.Cmd.STOP_TRAJECTORY, 0)
    assert c.query(p.Cmd.MOTION_DONE)["done"] == 1


def test_velocity_ramps_at_acc(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.VELOCITY)
    c.send(p.Cmd.VELOCITY_MOVE, 0, vel=100, acc=100)  # 1000 ticks/s reached after 1 s
    c.run(1.0)
    assert c.pos(0) * TPD == pytest.approx(500, abs=5)  # area of the ramp


def test_encoder_query_reports_position_and_speed(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.VELOCITY)
    c.send(p.Cmd.VELOCITY_MOVE, 0, vel=50, acc=0)  # 500 ticks/s
    c.run(0.2)
    got = c.query(p.Cmd.GET_ENCODER_POSITION, 0)
    assert got["ticks"] == round(c.pos(0) * TPD)
    assert got["speed"] == pytest.approx(50, abs=1)


def test_discovery_firmware_and_error_status(c):
    (rep,) = c.card.handle(p.encode_discovery(), c.now)
    assert p.decode_discovery_reply(rep) == p.BoardInfo(1, p.BoardType.MC4, 1, 0, 0)
    fw = c.query(p.Cmd.GET_FIRMWARE_VERSION)
    assert (fw["board_type"], fw["proto_major"], fw["proto_minor"]) == (p.BoardType.MC4, *p.PROTOCOL_VERSION)
    c.card.inject_fault(1, p.Fault.HALL)
    err = c.query(p.Cmd.GET_ERROR_STATUS, 1)
    assert err["faults"] == p.Fault.HALL and err["mode"] == p.ControlMode.HW_FAULT


def test_fault_stops_axis_reports_and_force_idle_clears(c):
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 1, target=round(-40 * TPD), speed=0)
    c.run(0.2)
    c.card.inject_fault(1, p.Fault.OVERCURRENT)
    (st1,) = statuses(c.run(DT))
    assert st1.faults1 == p.Fault.OVERCURRENT and st1.mode1 == p.ControlMode.HW_FAULT
    assert st1.faults0 == 0
    held = c.pos(1)
    c.run(0.5)
    assert c.pos(1) == held  # not driven any more
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION)  # refused while faulted
    assert c.query(p.Cmd.GET_CONTROL_MODE, 1)["mode"] == p.ControlMode.HW_FAULT
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.FORCE_IDLE)
    (st2,) = statuses(c.run(DT))
    assert st2.faults1 == 0 and st2.mode1 == p.ControlMode.IDLE


def raw(ident, data):
    return can.Message(arbitration_id=ident, data=bytes(data), is_extended_id=False)


def test_malformed_frames_are_counted_and_ignored():
    card = Card([JointConfig("only", 4, 0, ticks_per_deg=TPD)], address=4)
    bad = {
        "unknown_command": raw(0x004, [99]),
        "deprecated_command": raw(0x004, [5]),
        "bad_length": raw(0x004, [p.Cmd.POSITION_MOVE, 0, 0]),
        "bad_joint": raw(0x004, [0x80 | p.Cmd.GET_CONTROL_MODE]),  # channel 1 does not exist
        "unsupported_mode": raw(0x004, [p.Cmd.SET_CONTROL_MODE, p.ControlMode.TORQUE]),
        "bad_class": raw(0x204, [7]),
    }
    for kind, msg in bad.items():
        assert card.card.handle(msg, 0.0) == []
        assert card.card.errors[kind] == 1
    assert card.card.rx_errors == len(bad)
    (status,) = statuses(card.run(DT))
    assert status.rx_errors == len(bad) and status.mode1 == p.ControlMode.NOT_CONFIGURED
    # frames for other boards and periodic frames are not this board's errors
    card.card.handle(raw(0x005, [99]), 0.0)
    card.card.handle(raw(0x151, [0] * 8), 0.0)
    assert card.card.rx_errors == len(bad)


def test_rx_error_counter_saturates():
    card = Card(two_joints())
    for _ in range(300):
        card.card.handle(raw(0x001, [99]), 0.0)
    assert card.card.rx_errors == 255
    assert card.card.errors["unknown_command"] == 300


# ---------------------------------------------------------------- property test


def valid_request(address, channels):
    cmd = st.sampled_from(list(p.COMMANDS))
    return st.tuples(cmd, st.sampled_from(channels)).flatmap(
        lambda cj: layout_values(p.COMMANDS[cj[0]].request).map(lambda v: p.encode_request(address, cj[0], cj[1], **v))
    )


def any_frame():
    return st.builds(
        lambda ident, data, ext, rtr: can.Message(
            arbitration_id=ident if ext else ident & 0x7FF,
            data=b"" if rtr else data,
            dlc=len(data),
            is_extended_id=ext,
            is_remote_frame=rtr,
        ),
        st.integers(0, 2**29 - 1),
        st.binary(min_size=0, max_size=8),
        st.booleans(),
        st.booleans(),
    )


def malformed(address, channels):
    missing = [ch for ch in (0, 1) if ch not in channels]
    frames = [
        st.builds(lambda c: raw(address, [c]), st.integers(0, 127).filter(lambda c: c not in set(p.Cmd))),
        st.builds(
            lambda c, j: raw(address, [(j << 7) | c]), st.sampled_from(sorted(p.DEPRECATED_CODES)), st.integers(0, 1)
        ),
        st.builds(
            lambda c, n: raw(address, bytes([c]) + bytes(n)),
            st.sampled_from(list(p.COMMANDS)),
            st.integers(0, 7),
        ).filter(lambda m: len(m.data) not in (p.COMMANDS[p.Cmd(m.data[0])].request.length, p.COMMAND_LENGTH)),
    ]
    if missing:
        frames.append(st.builds(lambda c: raw(address, [0x80 * missing[0] | c]), st.sampled_from(list(p.COMMANDS))))
    return st.one_of(frames)


def moves(address, channels):
    def frames(ch, mode, target):
        return [
            p.encode_request(address, p.Cmd.SET_CONTROL_MODE, ch, mode=mode),
            p.encode_request(address, p.Cmd.POSITION_MOVE, ch, target=target, speed=0),
        ]

    return st.builds(
        frames,
        st.sampled_from(channels),
        st.sampled_from([p.ControlMode.POSITION, p.ControlMode.VELOCITY]),
        st.integers(-(2**31), 2**31 - 1),
    )


CONFIGS = {
    "two_channels": [
        JointConfig("a", 3, 0, ticks_per_deg=TPD, min=-20, max=40, ref_speed=500, home=5),
        JointConfig("b", 3, 1, ticks_per_deg=-100.0, min=-5, max=90, ref_speed=400, home=0),
    ],
    "one_channel": [JointConfig("c", 3, 1, ticks_per_deg=-7.0, min=10, max=30, ref_speed=300, home=20)],
}


@pytest.mark.parametrize("config", list(CONFIGS))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_arbitrary_frames_cannot_crash_or_move_a_joint_past_its_limits(config, data):
    joints = CONFIGS[config]
    channels = [j.channel for j in joints]
    card = Card(joints, address=3)
    step = st.one_of(
        st.tuples(st.just("any"), any_frame()),
        st.tuples(st.just("valid"), valid_request(3, channels)),
        st.tuples(st.just("malformed"), malformed(3, channels)),
        st.tuples(st.just("moves"), moves(3, channels)),
        st.tuples(st.just("tick"), st.integers(1, 400)),
    )
    for kind, item in data.draw(st.lists(step, max_size=40)):
        before = sum(card.card.errors.values())
        if kind == "tick":
            card.run(item * DT)
        else:
            for msg in item if kind == "moves" else [item]:
                card.card.handle(msg, card.now)
        errors = sum(card.card.errors.values())
        if kind == "malformed":
            assert errors == before + 1
        elif kind in ("moves", "tick"):
            assert errors == before
        else:
            assert before <= errors <= before + 1
        if kind == "any" and p.destination(item) not in (3, p.BROADCAST):
            assert errors == before
        assert card.card.rx_errors == min(255, errors)
        for j in joints:
            assert j.min <= card.pos(j.channel) <= j.max


# ---------------------------------------------------------------- the rack


class FakeBus:
    def __init__(self, frames=(), fail_send=False):
        self.inbox = list(frames)
        self.sent: list[can.Message] = []
        self.fail_send = fail_send

    def recv(self, timeout=None):
        return self.inbox.pop(0) if self.inbox else None

    def send(self, msg, timeout=None):
        if self.fail_send:
            raise can.CanOperationError("bus full")
        self.sent.append(msg)


def rack_joints():
    return [JointConfig("a", 1, 0), JointConfig("b", 1, 1), JointConfig("c", 2, 0)]


def test_cards_for_groups_joints_by_board():
    cards = cards_for(rack_joints())
    assert [(c.address, sorted(c.axes)) for c in cards] == [(1, [0, 1]), (2, [0])]


def test_rack_routes_by_destination_and_stamps_robot_time():
    bus = FakeBus([p.encode_discovery(), p.encode_request(2, p.Cmd.GET_CONTROL_MODE), raw(0x00E, [7])])
    rack = CardRack(bus, cards_for(rack_joints()))
    rack.tick(12.5)
    replies = [m for m in bus.sent if p.parse_id(m.arbitration_id)[2] == p.HOST]
    srcs = sorted((p.parse_id(m.arbitration_id)[0], p.parse_id(m.arbitration_id)[1]) for m in replies)
    assert srcs == [(0, 2), (7, 1), (7, 2)]
    assert all(m.timestamp == 12.5 for m in bus.sent)
    assert bus.inbox == []


def test_rack_counts_send_failures_on_the_card():
    rack = CardRack(FakeBus(fail_send=True), cards_for(rack_joints()))
    rack.tick(0.0)
    assert all(c.tx_errors > 0 and c.can_status & p.CanStatus.TX_OVERFLOW for c in rack.cards)


class BatchingBus(FakeBus):
    """A bus with `send_many` (as the Zenoh bus has): the rack must hand it each tick's frames in one call."""

    def __init__(self, frames=(), fail_send=False):
        super().__init__(frames, fail_send)
        self.batches: list[list[can.Message]] = []

    def send(self, msg, timeout=None):
        raise AssertionError("the rack sent a frame by itself on a bus that batches")

    def send_many(self, msgs):
        if self.fail_send:
            raise can.CanOperationError("bus full")
        self.batches.append(list(msgs))
        self.sent.extend(self.batches[-1])


def test_rack_sends_each_ticks_frames_in_one_send_many_call():
    bus = BatchingBus([p.encode_discovery(), p.encode_request(2, p.Cmd.GET_CONTROL_MODE)])
    rack = CardRack(bus, cards_for(rack_joints()))
    rack.tick(0.0)  # both cards answer discovery, one the query, then each card's POSITION and boot STATUS
    assert len(bus.batches) == 1 and len(bus.batches[0]) == 7
    assert rack.frames_sent == 7 and all(m.timestamp == 0.0 for m in bus.sent)
    rack.tick(0.001)  # no broadcast due, nothing received: no call at all
    assert len(bus.batches) == 1


def test_rack_holds_an_advances_frames_and_sends_them_in_one_burst_with_their_stamps():
    bus = BatchingBus([p.encode_request(2, p.Cmd.GET_CONTROL_MODE)])
    rack = CardRack(bus, cards_for(rack_joints()))
    rack.hold()
    for ms in range(11):
        rack.tick(ms / 1000)
    assert bus.sent == [] and rack.frames_sent == 0  # nothing on the bus while held
    rack.flush()
    assert len(bus.batches) == 1 and rack.frames_sent == len(bus.sent)
    card1_position = (p.MsgClass.PERIODIC_MC, 1, p.Periodic.POSITION)
    positions = [m.timestamp for m in bus.sent if p.parse_id(m.arbitration_id) == card1_position]
    assert positions == [0.0, 0.005, 0.01]  # each stamped when its card emitted it, in order
    rack.tick(0.015)  # no longer held: this tick's broadcasts go at once
    assert len(bus.batches) == 2


def test_rack_counts_a_failed_send_many_on_every_card_that_sent():
    rack = CardRack(BatchingBus(fail_send=True), cards_for(rack_joints()))
    rack.tick(0.0)
    assert rack.frames_sent == 0
    assert all(c.tx_errors == 1 and c.can_status & p.CanStatus.TX_OVERFLOW for c in rack.cards)


def test_rack_rejects_two_cards_at_one_address():
    with pytest.raises(ValueError):
        CardRack(FakeBus(), cards_for(rack_joints()) + cards_for(rack_joints()[:1]))


def test_rack_call_soon_runs_in_the_tick():
    rack = CardRack(FakeBus(), cards_for(rack_joints()))
    rack.call_soon(lambda: rack.cards[0].inject_fault(0, p.Fault.EXTERNAL))
    assert rack.cards[0].axes[0].faults == 0
    rack.tick(0.0)
    assert rack.cards[0].axes[0].faults == p.Fault.EXTERNAL


class FakeTime:
    """time.monotonic and a stop event whose wait() advances it; stalls injected by tick count."""

    def __init__(self, stalls, n_ticks):
        self.t = 100.0
        self.stalls = stalls
        self.n_ticks = n_ticks
        self.ticks: list[float] = []

    def monotonic(self):
        return self.t

    def is_set(self):
        return len(self.ticks) >= self.n_ticks

    def wait(self, dt):
        self.t += dt


def test_run_realtime_catches_up_without_drift(monkeypatch):
    ft = FakeTime({10: 0.0105, 30: 0.5005}, n_ticks=120)
    rack = CardRack(FakeBus(), cards_for(rack_joints()))

    def tick(now):
        ft.ticks.append(now)
        ft.t += ft.stalls.get(len(ft.ticks), 0.0001)  # work takes time; two stalls

    monkeypatch.setattr("drivers.can.rack.time.monotonic", ft.monotonic)
    rack.tick = tick
    rack.run_realtime(ft)
    steps = [round((b - a) * 1e6) for a, b in zip(ft.ticks, ft.ticks[1:], strict=False)]
    # every tick on the 1 ms grid: the 10.5 ms stall is replayed tick by tick ...
    assert all(s % 1000 == 0 for s in steps)
    assert steps[:29].count(1000) == 29
    # ... the 500 ms one beyond MAX_CATCH_UP skips ahead once, by whole ticks
    assert sorted(set(steps)) == [1000, (500 - CardRack.MAX_CATCH_UP) * 1000]
    assert rack.skipped_ticks == 500 - CardRack.MAX_CATCH_UP - 1
    assert ft.ticks[-1] - ft.ticks[0] == pytest.approx((len(ft.ticks) - 1 + rack.skipped_ticks) * 1e-3)


# ---------------------------------------------------------------- firmware guards (issue #13 point 2)


def test_a_position_move_faster_than_max_speed_is_capped():
    """Old code: speed 32767 (327,670 ticks/s = 28,800 deg/s) was accepted as asked."""
    c = Card(two_joints(max_speed=100.0))
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(50 * TPD), speed=2**15 - 1)
    assert c.card.guards["speed_capped"] == 1
    c.run(0.25)  # a 50 deg move at 100 deg/s takes 0.5 s: half way (min-jerk: exactly half at the middle)
    assert c.pos() == pytest.approx(25.0, abs=0.5)
    assert not c.query(p.Cmd.MOTION_DONE)["done"]
    c.run(0.3)
    assert c.query(p.Cmd.MOTION_DONE)["done"] and c.pos() == pytest.approx(50.0, abs=0.1)


def test_a_velocity_move_faster_than_max_speed_is_capped():
    c = Card(two_joints(max_speed=100.0))
    c.send(p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.VELOCITY)
    c.send(p.Cmd.VELOCITY_MOVE, 1, vel=-(2**15), acc=0)
    c.run(0.1)
    assert c.card.guards["speed_capped"] == 1
    assert c.pos(1) == pytest.approx(10.0, abs=0.3)  # 100 deg/s for 0.1 s (reversed encoder: -ticks = +deg)


class Sloppy(IdealJoint):
    """A joint that ends `by` degrees past every set point above `beyond` (a slipping gearbox)."""

    def __init__(self, position, beyond, by):
        super().__init__(position)
        self.beyond, self.by = beyond, by

    def read_position(self) -> float:
        return self.position + (self.by if self.position > self.beyond else 0.0)


def test_a_joint_measured_past_its_limit_by_more_than_the_margin_faults_and_stops():
    """Old code: the limits guarded only the set point; the joint could sit 5 deg past them unnoticed."""
    joints = two_joints(overtravel=2.0)
    c = Card(joints)
    c.backends[0] = c.card.axes[0].backend = Sloppy(0.0, beyond=55.0, by=5.0)
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(60 * TPD), speed=round(100 * TPD / 10))
    c.run(1.0)
    assert c.card.guards["overtravel"] == 1
    st = c.card.status()
    assert st.faults(0) == p.Fault.OVERTRAVEL and st.mode0 == p.ControlMode.HW_FAULT
    held = c.pos()
    assert 55.0 < held < 60.0  # stopped where it faulted: the set point no longer moves
    c.run(0.1)
    assert c.pos() == held
    statuses = [p.decode_status(m)[1] for m in c.sent if m.arbitration_id == p.make_id(1, 1, p.Periodic.STATUS)]
    assert any(s.faults(0) & p.Fault.OVERTRAVEL for s in statuses)  # the host is told at once
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.FORCE_IDLE)
    assert c.card.status().faults(0) == 0


def test_a_joint_that_coasts_past_its_limit_after_a_switch_to_idle_faults():
    """Old code (issue 25): over-travel was checked only on driven axes; a fuzzed switch to IDLE mid-move let
    the simulated arm coast 5.9 deg past its limit with no fault."""
    c = Card(two_joints(overtravel=2.0))
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.IDLE)
    c.backends[0].position = 58.0  # within the limit: idle and quiet
    c.run(0.1)
    assert not c.card.guards["overtravel"] and c.card.status().mode0 == p.ControlMode.IDLE
    c.backends[0].position = 65.9  # coasting: 5.9 deg past the 60 deg limit, no set point behind it
    c.run(0.1)
    assert c.card.guards["overtravel"] == 1
    st = c.card.status()
    assert st.faults(0) == p.Fault.OVERTRAVEL and st.mode0 == p.ControlMode.HW_FAULT


def test_a_joint_within_the_margin_does_not_fault():
    c = Card(two_joints(overtravel=2.0))
    c.backends[0] = c.card.axes[0].backend = Sloppy(0.0, beyond=55.0, by=1.5)
    c.send(p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    c.send(p.Cmd.POSITION_MOVE, 0, target=round(60 * TPD), speed=0)
    c.run(2.0)
    assert not c.card.guards["overtravel"] and c.card.status().mode0 == p.ControlMode.POSITION
