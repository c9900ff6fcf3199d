"""The HIL contract over python-can's `virtual` bus and this project's `local` one (cards in a CardRack thread),
plus host-driver details."""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from can_contract import CONTRACT_JOINTS, WAIT, MotionControlContract, fresh_encoders

from drivers.can import protocol as p
from drivers.can.card import cards_for
from drivers.can.card_server import FollowerJoint, backend_factory, serve
from drivers.can.config import JointConfig
from drivers.can.motion_control import (
    SPEED_WINDOW,
    CommandRateWarning,
    JointFault,
    MotionControl,
    MotionControlError,
    MotionTimeout,
)
from drivers.can.rack import CardRack
from drivers.clock import WallClock
from drivers.config import to_dict

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class VirtualRig:
    bus: can.BusABC
    joints: list[JointConfig]
    rack: CardRack
    channel: str
    part: str = "test_part"

    def inject_fault(self, joint: JointConfig, bits: int) -> None:
        card = next(c for c in self.rack.cards if c.address == joint.board)
        self.rack.call_soon(lambda: card.inject_fault(joint.channel, bits))


@contextlib.contextmanager
def open_virtual_rig(robot_time: bool = False, interface: str = "virtual") -> Iterator[VirtualRig]:
    """Cards in a wall-time CardRack thread on an in-process bus (`local`: with its burst fast paths); with
    `robot_time` the bus keeps the rack's stamps (its tick times, as `drivers.can.bus.make_bus` does) instead
    of restamping frames with the wall time they left."""
    channel = f"hil-{uuid.uuid4().hex}"
    cards_bus = can.Bus(interface=interface, channel=channel, preserve_timestamps=robot_time)
    host_bus = can.Bus(interface=interface, channel=channel)
    rack = CardRack(cards_bus, cards_for(CONTRACT_JOINTS))
    try:
        rack.start()
        yield VirtualRig(host_bus, CONTRACT_JOINTS, rack, channel)
    finally:
        rack.stop()
        host_bus.shutdown()
        cards_bus.shutdown()
    assert rack.error is None


@pytest.fixture
def virtual_rig():
    with open_virtual_rig() as rig:
        yield rig


@pytest.fixture
def local_rig():
    with open_virtual_rig(interface="local") as rig:
        yield rig


class TestVirtual(MotionControlContract):
    @pytest.fixture
    def rig(self, virtual_rig):
        return virtual_rig


class TestLocal(MotionControlContract):
    @pytest.fixture
    def rig(self, local_rig):
        return local_rig


class FakeClock(WallClock):
    """Robot time that moves only when the test says so (waits still end on their events)."""

    def __init__(self):
        super().__init__()
        self.t = 1000.0

    def now(self) -> float:
        return self.t


def test_position_moves_faster_than_80ms_warn_in_clock_time(virtual_rig):
    clock = FakeClock()
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, clock=clock) as mc:
        mc.position_move([0.0, 0.0, 0.0])
        clock.t += 0.1
        mc.position_move([1.0, 1.0, 1.0])  # 100 ms later: fine
        clock.t += 0.05
        with pytest.warns(CommandRateWarning, match="arm: POSITION_MOVE to j0, j1, j2 50 ms"):
            mc.position_move([2.0, 2.0, 2.0])


def test_host_reports_and_validates_targets(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus) as mc:
        assert list(mc.position_move([-100.0, 100.0, 50.0])) == [-30.0, 45.0, 50.0]
        assert mc.outside_limits == {"j0": 1, "j1": 1}
        with pytest.raises(ValueError, match="arm: 3 finite targets"):
            mc.position_move([0.0, 0.0])
        with pytest.raises(ValueError, match="arm: 3 finite targets"):
            mc.position_move([0.0, float("nan"), 0.0])
        with pytest.raises(ValueError, match="32-bit tick range"):
            mc.position_move([0.0, 0.0, 1e8])  # 1e10 ticks: no POSITION_MOVE field holds it
        assert mc.outside_limits == {"j0": 1, "j1": 1}


@pytest.mark.slow
def test_one_clamp_on_the_card_the_host_sends_targets_as_asked(virtual_rig):
    """The card owns the limits: the POSITION_MOVE on the bus carries the target beyond the limit, the
    host counts it, and the joint stops at the limit (the board's SET_MAX_POSITION)."""
    sniffer = can.Bus(interface="virtual", channel=virtual_rig.channel)
    try:
        with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, reply_timeout=2.0) as mc:
            mc.set_control_mode("position", joints=["j2"])
            j2 = virtual_rig.joints[2]
            assert mc.position_move([j2.max + 5.0], joints=["j2"]) == pytest.approx([j2.max])
            assert mc.outside_limits == {"j2": 1}
            done_at = mc.wait_motion_done(timeout=WAIT, joints=["j2"])
            assert fresh_encoders(mc, after=done_at)[2] == pytest.approx(j2.max, abs=1 / j2.ticks_per_deg)
        moves = []
        while (m := sniffer.recv(0)) is not None:
            if p.destination(m) == j2.board and p.decode_request(m).cmd == p.Cmd.POSITION_MOVE:
                moves.append(p.decode_request(m))
        # One move, or more if a resend was needed to confirm it: each as asked.
        assert moves and {(r.joint, r.values["target"]) for r in moves} == {(j2.channel, round((j2.max + 5.0) * 100))}
    finally:
        sniffer.shutdown()


def test_a_bus_shut_down_under_the_host_stops_its_notifier_with_one_error(caplog):
    bus = can.Bus(interface="virtual", channel=f"hil-{uuid.uuid4().hex}")
    mc = MotionControl("arm", CONTRACT_JOINTS, bus).open()
    notifier = mc._reader.notifier
    bus.shutdown()
    deadline = time.monotonic() + WAIT
    while not notifier.stopped:
        assert time.monotonic() < deadline, "the notifier kept receiving from a shut-down bus"
        time.sleep(0.01)
    mc.close()
    assert len([r for r in caplog.records if "CAN receiver stopped" in r.getMessage()]) == 1


def test_subset_of_joints_by_name(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, reply_timeout=2.0) as mc:
        mc.set_control_mode("position", joints=["j2"])
        assert mc.control_modes() == [p.ControlMode.IDLE, p.ControlMode.IDLE, p.ControlMode.POSITION]
        mc.position_move([12.5], joints=["j2"])
        done_at = mc.wait_motion_done(timeout=WAIT, joints=["j2"])
        assert fresh_encoders(mc, after=done_at)[2] == pytest.approx(12.5, abs=0.02)


def test_unsupported_mode_is_refused_with_a_named_error(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, reply_timeout=2.0) as mc:
        with pytest.raises(MotionControlError, match="arm/j0: TORQUE refused"):
            mc.set_control_mode(p.ControlMode.TORQUE, joints=[0])
        status = mc.status()
        # The card counted it as malformed; the host asked again as often as it retries a lost switch.
        assert status[1].rx_errors == 1 + mc.retries
        assert mc.retried["SET_CONTROL_MODE"] == mc.retries
        assert status[2].rx_errors == 0


def test_wait_motion_done_times_out_naming_the_joint(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, reply_timeout=2.0) as mc:
        mc.set_control_mode("position")
        mc.set_ref_speeds([1.0, 1.0, 1.0])
        mc.position_move([20.0, 20.0, 20.0])
        with pytest.raises(MotionTimeout, match=r"arm/j\d: motion not done after 0.2 s"):
            mc.wait_motion_done(timeout=0.2)
        mc.stop()


def test_host_counts_malformed_frames_and_keeps_going(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus, reply_timeout=2.0) as mc:
        other = can.Bus(interface="virtual", channel=virtual_rig.channel)
        try:
            other.send(can.Message(arbitration_id=0x111, data=b"\x00", is_extended_id=False))  # short POSITION
            other.send(can.Message(arbitration_id=0x010, data=b"\x63", is_extended_id=False))  # unknown reply
        finally:
            other.shutdown()
        assert mc.control_modes() == [p.ControlMode.IDLE] * 3
        assert mc.rx_errors["bad_length"] >= 1 and mc.rx_errors["unknown_command"] == 1
        assert np.isfinite(fresh_encoders(mc, after=mc.clock.now())).all()


# ---------------------------------------------------------------- the standalone card server


def write_robot(tmp_path, channel):
    joints = [to_dict(j) for j in CONTRACT_JOINTS]
    robot = {
        "name": "testbot",
        "can": {"bus": {"interface": "virtual", "channel": channel}, "parts": {"arm": {"joints": joints}}},
    }
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(robot))
    return path


def test_card_server_serves_follower_cards_and_takes_fault_commands():
    channel = f"srv-{uuid.uuid4().hex}"
    cards = cards_for(CONTRACT_JOINTS, backend_factory("follower", tau=0.02))
    stop, ready = threading.Event(), threading.Event()
    r, w = os.pipe()
    commands, writer = os.fdopen(r), os.fdopen(w, "w")
    kwargs = {"interface": "virtual", "channel": channel}
    server = threading.Thread(target=serve, args=(kwargs, cards, stop, commands, ready.set), daemon=True)
    host_bus = can.Bus(**kwargs)
    try:
        server.start()
        assert ready.wait(WAIT)
        with MotionControl("arm", CONTRACT_JOINTS, host_bus, reply_timeout=2.0) as mc:
            mc.set_control_mode("position")
            mc.position_move([20.0, -20.0, 40.0])
            done_at = mc.wait_motion_done(timeout=WAIT)
            # the follower lags the trajectory's end by a few tau, then settles
            time.sleep(0.2)
            assert fresh_encoders(mc, after=done_at) == pytest.approx([20.0, -20.0, 40.0], abs=0.1)
            writer.write("bogus\nfault 2 1 0x20\n")
            writer.flush()
            deadline = time.monotonic() + WAIT
            while not mc.faults()["j2"]:
                assert time.monotonic() < deadline
                time.sleep(0.005)
            with pytest.raises(JointFault, match="arm/j2: hardware fault ABSOLUTE_ENCODER"):
                mc.position_move([0.0, 0.0, 0.0])
    finally:
        stop.set()
        server.join(WAIT)
        writer.close()
        host_bus.shutdown()
    assert not server.is_alive()


def test_follower_joint_lags_and_stays_between_start_and_set_point():
    j = FollowerJoint(0.0, tau=0.01)
    trace = []
    for _ in range(10):  # 10 ticks = one time constant
        j.set_desired_position(10.0)
        trace.append(j.read_position())
    assert trace[-1] == pytest.approx(10.0 * (1 - np.exp(-1)))
    assert all(0 < a < b < 10 for a, b in zip(trace, trace[1:], strict=False))


def test_card_server_process_prints_ready_and_exits_on_sigterm(tmp_path):
    robot = write_robot(tmp_path, "unused")
    cmd = [
        sys.executable,
        "-m",
        "drivers.can.card_server",
        str(robot),
        "--set",
        f"can.bus.channel=srv-{uuid.uuid4().hex}",
    ]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT) == 143  # 128 + SIGTERM: stopped, as every daemon says
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=WAIT)


def test_card_server_whose_rack_dies_exits_1_with_one_line(tmp_path):
    """A failure injected into the cards' loop (a module of the test's) ends the card server in one line."""
    (tmp_path / "inject.py").write_text(
        "from drivers.can.rack import CardRack\n"
        "def failing(self, now):\n"
        "    raise OSError('injected: the CAN adapter went away')\n"
        "CardRack.tick = failing\n"
    )
    code = "import sys, inject; from drivers.can.card_server import main; sys.exit(main(sys.argv[1:]))"
    robot = write_robot(tmp_path, "unused")
    cmd = [sys.executable, "-c", code, str(robot), "--set", f"can.bus.channel=srv-{uuid.uuid4().hex}"]
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    out = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert [ln for ln in out.stderr.splitlines() if "rack stopped" in ln] == [
        "card_server: testbot: the card rack stopped: OSError('injected: the CAN adapter went away')"
    ], out.stderr


def test_card_server_rejects_an_unknown_part(tmp_path):
    cmd = [sys.executable, "-m", "drivers.can.card_server", str(write_robot(tmp_path, "x")), "--part", "nope"]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 2
    assert "nope" in out.stderr and "arm" in out.stderr


@pytest.mark.parametrize("interface", ["virtual", "local"])
def test_several_parts_share_one_host_bus(interface):
    """One bus node per process: every part's driver sees every frame (one shared receiver)."""
    arm, head = CONTRACT_JOINTS[:2], CONTRACT_JOINTS[2:]
    with open_virtual_rig(interface=interface) as rig:
        with (
            MotionControl("arm", arm, rig.bus, reply_timeout=2.0) as mc_arm,
            MotionControl("head", head, rig.bus, reply_timeout=2.0) as mc_head,
        ):
            for _ in range(20):  # replies and broadcasts reach both, every time
                assert mc_arm.control_modes() == [p.ControlMode.IDLE] * 2
                assert mc_head.control_modes() == [p.ControlMode.IDLE]
            mc_head.set_control_mode("position")
            mc_head.position_move([30.0])
            done_at = mc_head.wait_motion_done(timeout=WAIT)
            assert fresh_encoders(mc_head, after=done_at) == pytest.approx([30.0], abs=0.02)
            assert np.isfinite(fresh_encoders(mc_arm, after=done_at)).all()
        # both closed: the shared receiver is gone, a new driver starts a new one
        with MotionControl("arm", arm, rig.bus, reply_timeout=2.0) as mc:
            assert mc.control_modes() == [p.ControlMode.IDLE] * 2


def test_velocity_mode_and_encoder_speeds_in_robot_time():
    """Speeds are robot-time facts: the positions the cards broadcast over their stamps (the rack's tick
    times) run at the commanded speed, and so does `encoder_speeds`, even across a rack that stalls and
    then replays its missed ticks in a burst (restamped with the wall time they leave, those frames once
    measured twice the speed)."""
    with open_virtual_rig(robot_time=True) as rig:
        rig.rack.MAX_CATCH_UP = 10**9  # every missed tick replayed at its own time: robot time never jumps
        joints = ["j1", "j2"]
        tpd = np.array([j.ticks_per_deg for j in rig.joints[1:]])
        command = np.array([-20.0, 30.0])
        expected = np.round(command * tpd / 10) * 10 / tpd  # the card runs in units of 10 ticks/s
        tick = 1 / np.abs(tpd)  # deg: the broadcasts' resolution
        with MotionControl("arm", rig.joints, rig.bus, reply_timeout=2.0) as mc:
            mc.set_control_mode("velocity", joints=joints)
            fresh_encoders(mc, after=mc.clock.now())
            mc.velocity_move(list(command), joints=joints)
            begin = mc.clock.now()
            fresh_encoders(mc, after=begin + 2 * SPEED_WINDOW)  # the first window after the move is whole
            pos0, stamp0 = (a[1:] for a in mc.encoders())
            for _ in range(4):
                rig.rack.call_soon(lambda: time.sleep(0.03))  # the rack falls 30 ticks behind, then catches up
                fresh_encoders(mc, after=mc.clock.now() + 2 * SPEED_WINDOW)
                speeds = mc.encoder_speeds(joints)
                assert np.all(abs(speeds - expected) <= 2 * tick / SPEED_WINDOW), speeds
            pos1, stamp1 = (a[1:] for a in mc.encoders())
            assert np.all(stamp1 - stamp0 > 0.2)
            assert np.all(abs(pos1 - pos0 - expected * (stamp1 - stamp0)) <= 2 * tick), (pos1 - pos0, stamp1 - stamp0)
            assert not mc.motion_done(["j2"])
            mc.stop()
            mc.wait_motion_done(timeout=WAIT)
            held = fresh_encoders(mc, after=mc.clock.now())
            time.sleep(0.1)
            assert fresh_encoders(mc, after=mc.clock.now()) == pytest.approx(held, abs=0.02)
