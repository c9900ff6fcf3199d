"""The HIL contract over python-can's `virtual` bus (cards in a CardRack thread), plus host-driver details."""

import uuid
from dataclasses import dataclass

import can
import numpy as np
import pytest
from can_contract import CONTRACT_JOINTS, WAIT, MotionControlContract, fresh_encoders

from drivers.can import protocol as p
from drivers.can.card import CardRack, cards_for
from drivers.can.config import JointConfig
from drivers.can.motion_control import CommandRateWarning, MotionControl, MotionControlError, MotionTimeout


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


@pytest.fixture
def virtual_rig():
    channel = f"hil-{uuid.uuid4().hex}"
    cards_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    rack = CardRack(cards_bus, cards_for(CONTRACT_JOINTS))
    try:
        rack.start()
        yield VirtualRig(host_bus, CONTRACT_JOINTS, rack, channel)
    finally:
        rack.stop()
        host_bus.shutdown()
        cards_bus.shutdown()
    assert rack.error is None


class TestVirtual(MotionControlContract):
    @pytest.fixture
    def rig(self, virtual_rig):
        return virtual_rig


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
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


def test_host_clamps_and_validates_targets(virtual_rig):
    with MotionControl("arm", virtual_rig.joints, virtual_rig.bus) as mc:
        assert list(mc.position_move([-100.0, 100.0, 50.0])) == [-30.0, 45.0, 50.0]
        with pytest.raises(ValueError):
            mc.position_move([0.0, 0.0])
        with pytest.raises(ValueError):
            mc.position_move([0.0, float("nan"), 0.0])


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
        assert status[1].rx_errors == 1  # the card counted it as malformed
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
        assert np.isfinite(fresh_encoders(mc, after=mc.clock())).all()
