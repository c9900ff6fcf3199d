"""A HAL you can trust with a real arm: MotionControl and the cards through lost, corrupted and doubled frames.

The host's bus is python-can's `faulty` interface (drivers/can/fault_bus.py) wrapping a `virtual`
bus, or a small proxy that loses chosen frames; the cards run in a CardRack thread on the same
virtual channel. The truth a check compares with is the card's own joint (`card.position`), not
what the host believes. Fault rates are seeded; how many frames a run sends depends on thread
timing, so the checks bound counts rather than fix them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sqlite3
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest
from can_contract import CONTRACT_JOINTS, WAIT, fresh_encoders

from confsm.run.store import comparable_rows
from drivers.can import protocol as p
from drivers.can.card import cards_for
from drivers.can.fault_bus import FaultBus
from drivers.can.motion_control import (
    AddressConflict,
    JointFault,
    MotionControl,
    MotionControlError,
    MotionNotConfirmed,
)
from drivers.can.rack import CardRack

# Fast joints keep 100 moves within seconds; j1's encoder is reversed, j2 has another scale.
FAST = [dataclasses.replace(j, ref_speed=150.0, max_speed=300.0, tolerance=0.5) for j in CONTRACT_JOINTS]


def new_channel() -> str:
    return f"faults-{uuid.uuid4().hex}"


class Rack:
    """Cards on a virtual channel in a CardRack thread; `truth(i)` is joint i's real angle."""

    def __init__(self, channel: str, joints=FAST, backend=None):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.cards = cards_for(joints, backend)
        self.rack = CardRack(self.bus, self.cards).start()
        self.joints = joints

    def card(self, j) -> object:
        return next(c for c in self.cards if c.address == j.board)

    def truth(self, i: int) -> float:
        j = self.joints[i]
        return self.card(j).position(j.channel)

    def close(self) -> None:
        self.rack.stop()
        self.bus.shutdown()
        assert self.rack.error is None


class Lossy(can.BusABC):
    """A host bus that loses the frames `drop_sent(msg)` / `drop_received(msg)` pick (deterministic);
    shutting it down shuts down the bus it wraps."""

    def __init__(self, bus: can.BusABC, drop_sent: Callable = None, drop_received: Callable = None):
        super().__init__(channel=bus.channel_info)
        self.channel_info = f"lossy {bus.channel_info}"
        self.bus, self.drop_sent, self.drop_received = bus, drop_sent, drop_received
        self.lost: Counter[str] = Counter()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.drop_sent and self.drop_sent(msg):
            self.lost["sent"] += 1
            return
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.bus.recv(timeout)
        if msg is not None and self.drop_received and self.drop_received(msg):
            self.lost["received"] += 1
            return None, False
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


def is_cmd(cmd: p.Cmd, channel: int | None = None, board: int | None = None, first: int | None = None) -> Callable:
    """A predicate for host frames carrying `cmd` (optionally to one board channel), true `first` times at most."""
    left = [first]

    def pick(msg: can.Message) -> bool:
        if msg.arbitration_id >> 8 != p.MsgClass.POLLING_MC or not msg.data:
            return False
        if msg.data[0] & p.CMD_MASK != cmd or (board is not None and p.destination(msg) != board):
            return False
        if channel is not None and msg.data[0] >> 7 != channel:
            return False
        if left[0] is None:
            return True
        if left[0] > 0:
            left[0] -= 1
            return True
        return False

    return pick


def is_reply(cmd: p.Cmd, first: int) -> Callable:
    left = [first]

    def pick(msg: can.Message) -> bool:
        cls, src, dst = p.parse_id(msg.arbitration_id)
        if cls == p.MsgClass.POLLING_MC and dst == p.HOST and msg.data and msg.data[0] & p.CMD_MASK == cmd and left[0]:
            left[0] -= 1
            return True
        return False

    return pick


@pytest.fixture
def channel():
    return new_channel()


@pytest.fixture
def rack(channel):
    r = Rack(channel)
    yield r
    r.close()


def host(bus, joints=FAST, **kw) -> MotionControl:
    return MotionControl("arm", joints, bus, reply_timeout=kw.pop("reply_timeout", 5.0), stale_after=2.0, **kw)


def quick_host(bus) -> MotionControl:
    """Shorter waits before asking again (the virtual bus answers within ms): many moves in seconds."""
    return host(bus, retry_after=0.01, settle=0.1)


# ---------------------------------------------------------------- point 1: confirmed motion


def test_lost_position_move_is_sent_again_and_the_move_confirmed(rack, channel):
    """Old code: MOTION_DONE came back 1 (the board never started) and the move was 'done' 40 deg off."""
    bus = can.Bus(interface="virtual", channel=channel)
    lossy = Lossy(bus, drop_sent=is_cmd(p.Cmd.POSITION_MOVE, channel=0, board=1, first=1))
    try:
        with host(lossy) as mc:
            mc.set_control_mode("position")
            sent = mc.position_move([40.0, -20.0, 30.0])
            mc.wait_motion_done(timeout=WAIT)
            assert lossy.lost["sent"] == 1
            assert mc.retried["POSITION_MOVE"] == 1
            assert [rack.truth(i) for i in range(3)] == pytest.approx(sent, abs=0.5)
            mc.set_control_mode("force_idle")
    finally:
        lossy.shutdown()


@pytest.mark.slow
def test_a_move_that_never_arrives_raises_motion_not_confirmed(rack, channel):
    bus = can.Bus(interface="virtual", channel=channel)
    lossy = Lossy(bus, drop_sent=is_cmd(p.Cmd.POSITION_MOVE, channel=0, board=1))
    try:
        with host(lossy) as mc:
            mc.set_control_mode("position")
            mc.position_move([40.0, -20.0, 30.0])
            with pytest.raises(MotionNotConfirmed) as e:
                mc.wait_motion_done(timeout=WAIT)
            assert (e.value.part, e.value.joint) == ("arm", "j0")
            assert "MOTION_DONE but encoder at 0.00 deg, target 40.00 deg" in e.value.reason
            assert "sent 3 times" in e.value.reason
            mc.wait_motion_done(timeout=WAIT)  # reported once: a later wait has nothing to confirm
    finally:
        lossy.shutdown()


def test_lost_mode_switch_is_sent_again(rack, channel):
    """Old code: the readback said idle and set_control_mode raised; a lost switch is now asked again."""
    bus = can.Bus(interface="virtual", channel=channel)
    lossy = Lossy(bus, drop_sent=is_cmd(p.Cmd.SET_CONTROL_MODE, channel=1, board=1, first=1))
    try:
        with host(lossy) as mc:
            mc.set_control_mode("position")
            assert mc.retried["SET_CONTROL_MODE"] == 1
            assert mc.control_modes() == [p.ControlMode.POSITION] * 3
            mc.set_control_mode("force_idle")
    finally:
        lossy.shutdown()


def test_lost_reply_is_asked_again_with_backoff_in_robot_time(rack, channel):
    """Old code: one lost reply = ReplyTimeout after reply_timeout."""
    bus = can.Bus(interface="virtual", channel=channel)
    lossy = Lossy(bus, drop_received=is_reply(p.Cmd.GET_ENCODER_POSITION, first=2))
    try:
        with host(lossy, joints=FAST[:1]) as mc:
            t0 = mc.clock.now()
            deg = mc.read_encoders()
            assert deg == pytest.approx([0.0], abs=0.1)
            assert lossy.lost["received"] == 2 and mc.retried["GET_ENCODER_POSITION"] == 2
            # Asked again after 0.05 robot s without a reply, then after 0.1 more (a lower bound: no race).
            assert mc.clock.now() - t0 >= 3 * mc.retry_after
    finally:
        lossy.shutdown()


def _moves(mc: MotionControl, rack: Rack, n: int, seed: int) -> dict[str, int]:
    """`n` random moves; counts confirmed / not confirmed, and 'done' moves whose joint is off target."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([j.min for j in mc.joints]), np.array([j.max for j in mc.joints])
    out = Counter()
    for _ in range(n):
        target = mc.position_move(rng.uniform(lo, hi) * 0.3)  # 100 moves of ~10 deg: seconds, not minutes
        try:
            mc.wait_motion_done(timeout=WAIT)
        except MotionNotConfirmed as e:
            out["not_confirmed"] += 1
            out[f"not_confirmed_{type(e).__name__}"] += 1
            continue
        out["confirmed"] += 1
        err = max(abs(rack.truth(i) - target[i]) for i in range(len(target)))
        if err > max(j.tolerance for j in mc.joints):
            out["done_off_target"] += 1
    return out


def _faulty(channel: str, drop: float, seed: int) -> FaultBus:
    return FaultBus(wrapped={"interface": "virtual", "channel": channel}, drop=drop, seed=seed)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::drivers.can.motion_control.CommandRateWarning")
def test_100_moves_at_2_percent_loss_complete_and_none_is_done_off_target(rack, channel):
    """Old code: 96 of 100 moves raised ReplyTimeout (one lost reply was fatal)."""
    bus = _faulty(channel, 0.0, seed=2)
    try:
        with quick_host(bus) as mc:
            mc.set_control_mode("position")
            bus.drop = 0.02
            got = _moves(mc, rack, 100, seed=1)
            bus.drop = 0.0
            mc.set_control_mode("force_idle")
        lost = bus.stats.send.dropped + bus.stats.recv.dropped
        print(f"2% loss: {dict(got)}, retried {dict(mc.retried)}, frames dropped {lost}")
        assert got["done_off_target"] == 0
        assert got["confirmed"] + got["not_confirmed"] == 100
        assert got["confirmed"] >= 97  # a move fails only if its frame is lost three times, or a poll four
        assert sum(mc.retried.values()) > 0  # frames were lost, and asked again
    finally:
        bus.shutdown()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::drivers.can.motion_control.CommandRateWarning")
def test_moves_at_20_percent_loss_confirm_or_fail_with_one_error(rack, channel):
    """Old code: 20 of 50 moves were reported done 1.3-68.6 deg from their targets."""
    bus = _faulty(channel, 0.0, seed=20)
    try:
        with quick_host(bus) as mc:
            mc.set_control_mode("position")
            bus.drop = 0.20
            got = _moves(mc, rack, 50, seed=3)  # any other error (ReplyTimeout, StaleEncoders) fails the test
            bus.drop = 0.0
            mc.set_control_mode("force_idle")
        lost = bus.stats.send.dropped + bus.stats.recv.dropped
        print(f"20% loss: {dict(got)}, retried {dict(mc.retried)}, frames dropped {lost}")
        assert got["done_off_target"] == 0
        assert got["confirmed"] + got["not_confirmed"] == 50
        assert got["confirmed"] >= 25
    finally:
        bus.shutdown()


# ---------------------------------------------------------------- point 2: firmware guards, seen by the host


class Overshoot:
    """A joint that overshoots its set point by `by` degrees once it passes `beyond` (a bad gearbox)."""

    def __init__(self, position: float, beyond: float, by: float):
        self.position, self.beyond, self.by = position, beyond, by

    def read_position(self) -> float:
        return self.position + (self.by if self.position > self.beyond else 0.0)

    def set_desired_position(self, deg: float) -> None:
        self.position = deg


def test_overtravel_faults_the_joint_and_the_host_sees_a_joint_fault():
    """Old code: the set point stayed within the limits and nothing noticed the joint 5 deg past them."""
    channel = new_channel()
    r = Rack(channel, backend=lambda j: Overshoot(j.home, beyond=j.max - 1.0, by=5.0))
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with host(bus) as mc:
            mc.set_control_mode("position")
            mc.position_move([FAST[0].max, 0.0, 0.0])
            with pytest.raises(JointFault) as e:
                mc.wait_motion_done(timeout=WAIT)
            assert e.value.joint == "j0" and e.value.faults & p.Fault.OVERTRAVEL
            assert mc.status()[1].joints["j0"].mode == p.ControlMode.HW_FAULT
            assert r.cards[0].guards["overtravel"] == 1
            mc.set_control_mode("force_idle")
    finally:
        bus.shutdown()
        r.close()


def test_open_reenables_broadcasts_a_storm_turned_off(rack, channel):
    """Old code: after SET_BCAST_POLICY 0 (a fuzzing storm sends one soon enough) open() never recovered."""
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        for board in (1, 2):
            bus.send(p.encode_request(board, p.Cmd.SET_BCAST_POLICY, 0 if board == 1 else 1, mask=0))
        with host(bus) as mc:
            pos = fresh_encoders(mc, after=mc.clock.now())
            assert pos == pytest.approx([0.0, 0.0, 0.0], abs=0.1)
            assert all(c.policy == p.DEFAULT_BCAST_POLICY for c in rack.cards)
    finally:
        bus.shutdown()


def test_two_boards_at_one_address_are_detected():
    """Two racks on one bus both serve board 2: the host counts the doubled broadcast rate and refuses."""
    channel = new_channel()
    a, b = Rack(channel), Rack(channel, joints=[FAST[2]])
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with host(bus) as mc:
            deadline = time.monotonic() + WAIT
            with pytest.raises(AddressConflict) as e:  # noqa: PT012
                while time.monotonic() < deadline:
                    mc.encoders()
                    time.sleep(0.02)
            assert e.value.joint == "j2" and "board 2" in e.value.reason
            assert mc.address_conflicts[2] >= 1 and not mc.address_conflicts[1]
            with pytest.raises(AddressConflict):
                mc.position_move([0.0, 0.0, 1.0])
            mc.encoders(["j0", "j1"])  # board 1 has one sender: fine
    finally:
        bus.shutdown()
        b.close()
        a.close()


def test_error_is_a_motion_control_error():
    assert issubclass(MotionNotConfirmed, MotionControlError) and issubclass(AddressConflict, MotionControlError)


# ---------------------------------------------------------------- the embedded run through a lossy bus


# 10 learning steps, held-out evaluations at epochs 0 and 1 only, the simulator free-running.
EMBEDDED = ["epochs=1", "steps_per_epoch=10", "iterations=5", "tasks.reach.evaluation.every=100", "robot.sim.sync=free"]
SHORT_EVALUATION = "tasks.reach.evaluation.steps=1"  # 16 x (1 + 1) moves per evaluation, not 16 x 11
LOSSY_BUS = [
    "robot.can.bus.interface=faulty",
    "robot.can.bus.wrapped={interface: virtual, channel: james}",
    "robot.can.bus.apply_to=send",
]
NOT_CONFIRMED = re.compile(r"step at robot time (\d+\.\d{3}) not confirmed \(stored invalid\)")


def _embedded_run(out: Path, sets: list[str]) -> tuple[subprocess.CompletedProcess, list[dict]]:
    """`confsm run` of the James experiment with `sets`; the process and its stored rows."""
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "confsm.cli", "run", "configs/experiments/james_active.yaml", "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)
    if not (out / "samples.sqlite").exists():
        return proc, []
    db = sqlite3.connect(out / "samples.sqlite")
    db.row_factory = sqlite3.Row
    rows = [dict(r) for r in db.execute("SELECT time, s, s_next, u, valid FROM samples ORDER BY id")]
    db.close()
    return proc, rows


def _nothing_wrong_stored(rows: list[dict]) -> None:
    """Every stored displacement is a finite measure, and a row is valid exactly when both states were seen."""
    for r in rows:
        assert all(np.isfinite(json.loads(r["u"]))), r  # measured displacements, never NaN
        assert bool(r["valid"]) == (r["s"] is not None and r["s_next"] is not None), r


@pytest.mark.slow
def test_embedded_james_run_completes_at_2_percent_loss_and_stores_no_unconfirmed_step_as_valid(tmp_path):
    """`confsm run` with the robot's bus behind `faulty` (2 % of every frame either side sends lost; the
    simulator free-running: lockstep has its own test below)."""
    p, rows = _embedded_run(
        tmp_path / "run",
        [*EMBEDDED, *LOSSY_BUS, "robot.can.bus.drop=0.02", "robot.can.bus.seed=1"],
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert len(rows) == 10
    for r in rows:
        assert all(np.isfinite(json.loads(r["u"])))  # measured displacements, never NaN
        assert bool(r["valid"]) == (r["s_next"] is not None)
    # A step the HAL could not confirm has s_next None, so it is stored valid=0 (checked above for every row).
    print(
        f"embedded 2% loss: {sum(r['valid'] for r in rows)} of {len(rows)} steps valid, "
        f"{p.stderr.count('not confirmed (stored invalid)')} moves not confirmed"
    )


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_embedded_james_run_in_lockstep_at_2_percent_loss_completes_and_one_fault_seed_gives_one_run(tmp_path):
    """Old code (issue 25): the world waited for frames the bus had lost (a host counted a frame as sent before
    its bus dropped it) and the run stopped with StaleEncoders or ClockTimeout, 0 samples stored. Now both
    sides count what the wire carried and a lost reply costs one retry: the run completes in lockstep, and the
    same fault seed stores the same samples."""
    sets = [*EMBEDDED[:-1], "robot.sim.sync=lockstep", "tasks.reach.evaluation.kind=[]", *LOSSY_BUS]
    sets += ["robot.can.bus.drop=0.02", "robot.can.bus.seed=3"]
    stores = []
    for n in range(2):
        p, rows = _embedded_run(tmp_path / f"run{n}", sets)
        assert p.returncode == 0, p.stderr[-3000:]
        assert len(rows) == 10 and any(r["valid"] for r in rows)
        _nothing_wrong_stored(rows)
        stores.append(comparable_rows(tmp_path / f"run{n}" / "samples.sqlite"))
    assert stores[0] == stores[1]
    valid = sum(r["valid"] for r in rows)
    print(f"embedded 2% loss (lockstep): completed twice, {valid} of {len(rows)} steps valid, the same samples")


@pytest.mark.slow
def test_embedded_james_run_at_20_percent_loss_completes_with_unconfirmed_steps_invalid_or_stops_in_one_line(tmp_path):
    """20 % of the frames either side sends lost: the run either completes, every step whose motion was not
    confirmed stored invalid and said in its output, or stops with one `confsm:` line (exit 2 or 3, no
    traceback); either way nothing wrong is stored."""
    p, rows = _embedded_run(
        tmp_path / "run",
        [*EMBEDDED, SHORT_EVALUATION, *LOSSY_BUS, "robot.can.bus.drop=0.2", "robot.can.bus.seed=20"],
    )
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    _nothing_wrong_stored(rows)
    said = set(NOT_CONFIRMED.findall(p.stderr))  # robot times of the moves reported not confirmed
    learning = [r for r in rows if f"{r['time']:.3f}" in said]
    assert all(not r["valid"] for r in learning)  # every unconfirmed learning step stored invalid
    if p.returncode == 0:
        assert len(rows) == 10
        outcome = "completed"
    else:
        assert p.returncode in (2, 3), p.stderr[-3000:]
        last = p.stderr.strip().splitlines()[-1]
        assert last.startswith("confsm: "), p.stderr[-3000:]
        outcome = f"stopped (exit {p.returncode}: {last})"
    print(
        f"embedded 20% loss: {outcome}, {sum(r['valid'] for r in rows)} of {len(rows)} steps valid, "
        f"{len(learning)} learning steps and {len(said) - len(learning)} held-out moves not confirmed"
    )


@pytest.mark.slow
@pytest.mark.parametrize("sync", ["free", "lockstep"])
def test_embedded_james_run_with_10_percent_of_camera_frames_dropped_completes_and_stores_nothing_wrong(
    tmp_path, sync: str
):
    """The eye camera loses 10 % of its frames (`drop: 0.1`, seeded): a step waits for the next frame after
    its motion, so it is observed a frame later; one whose state was not seen is stored without it, invalid.
    In lockstep the clock counts only frames put on the wire, so its barrier never waits for a dropped one
    (old code: a `... arrived within 1 s` warning and a 1 s stall per dropped frame)."""
    sets = [*EMBEDDED[:-1], f"robot.sim.sync={sync}", SHORT_EVALUATION]
    p, rows = _embedded_run(tmp_path / "run", [*sets, "robot.cameras.eye.drop=0.1", "robot.cameras.eye.drop_seed=1"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert len(rows) == 10
    _nothing_wrong_stored(rows)
    m = re.search(r"james/cam/eye/image: (\d+) of (\d+) frames dropped", p.stderr)
    assert m, p.stderr[-3000:]
    dropped, frames = int(m[1]), int(m[2])
    assert dropped > 0
    assert "arrived within" not in p.stderr, p.stderr[-3000:]  # no clock tick waited for a frame never sent
    print(
        f"camera 10% drop ({sync}): {dropped} of {frames} frames dropped, "
        f"{sum(r['valid'] for r in rows)} of {len(rows)} steps valid"
    )


# ---------------------------------------------------------------- issue 25 point 2: one commander per part


@pytest.mark.slow
def test_an_address_conflict_clears_once_the_forged_broadcasts_stop():
    """A second sender of board 2's POSITION broadcasts, for a while: the API refuses board 2 during it and
    serves it again within a bounded robot time after it stops (the old code refused it until re-opened)."""
    channel = new_channel()
    real, forger = Rack(channel), Rack(channel, joints=[FAST[2]])
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with host(bus) as mc:
            deadline = mc.clock.now() + WAIT
            with pytest.raises(AddressConflict):  # noqa: PT012
                while mc.clock.now() < deadline:
                    mc.encoders()
                    mc.clock.sleep_until(mc.clock.now() + 0.02)
            with pytest.raises(AddressConflict):
                mc.position_move([0.0, 0.0, 1.0])
            forger.close()
            stopped = mc.clock.now()
            while True:
                try:
                    mc.encoders()
                    break
                except AddressConflict:
                    # One window with forged frames in it, one clean one: bounded, whatever the load.
                    assert mc.clock.now() < stopped + WAIT, "the address conflict never cleared"
                    mc.clock.sleep_until(mc.clock.now() + 0.02)
            seen = mc.address_conflicts[2]
            assert seen >= 1
            mc.set_control_mode("position")
            mc.position_move([0.0, 0.0, 1.0])
            mc.wait_motion_done(timeout=WAIT)
            assert real.truth(2) == pytest.approx(1.0, abs=FAST[2].tolerance)
            assert mc.address_conflicts[2] == seen  # no new conflict once the forger is gone
    finally:
        bus.shutdown()
        real.close()
