"""A host pins each board to the bus it first heard it from (issue 25 point 2).

Over real Zenoh buses on one loopback channel: a card rack behind bus A serves the host on bus H; board 2
then goes silent (its broadcasts turned off), and an intruder on bus I sends POSITION broadcasts for it.
The host does not take them, and the API names the board, the two senders and what to do. Board 1, still
talking from A, is served throughout; reopening the part pins anew. On a bus that does not say who sent
a frame (`virtual`) nothing changes: a board that moves to another rack is simply followed.
"""

from __future__ import annotations

import copy
import pickle
import time

import can
import pytest
from can_contract import WAIT
from test_hal_faults import FAST, Rack, host, new_channel
from transport_rigs import free_zenoh_channel

from drivers.can import protocol as p
from drivers.can.card import cards_for
from drivers.can.motion_control import RATE_WINDOW, AddressConflict, SenderChanged
from drivers.can.rack import CardRack
from drivers.can.zenoh_bus import ZenohBus, ZenohMessage

pytestmark = pytest.mark.timeout(120)
FORGED_DEG = 33.0  # what the intruder claims joint j2 reads: far from where the real card holds it (0)


def wait_until(cond, what: str) -> None:
    deadline = time.monotonic() + WAIT
    while not cond():
        assert time.monotonic() < deadline, f"no {what} within {WAIT} s"
        time.sleep(0.01)


def forge(bus: ZenohBus, deg: float) -> None:
    """One POSITION broadcast of board 2 (j2 on channel 1), stamped now, as a card would send it."""
    msg = p.encode_position(2, 0, round(deg * FAST[2].ticks_per_deg))
    msg.timestamp = time.time()
    bus.send(msg)


def test_received_frames_carry_their_sender_through_copies_and_pickles():
    a_channel = free_zenoh_channel("pin")
    a, b = ZenohBus(a_channel), ZenohBus(a_channel, receive_own_messages=True)
    try:
        wait_until(lambda: a._pub.matching_status.matching and b._pub.matching_status.matching, "peer")
        a.send(can.Message(arbitration_id=0x131, data=b"x", is_extended_id=False))
        got = b.recv(WAIT)
        b.send(can.Message(arbitration_id=0x132, is_extended_id=False))
        own = b.recv(WAIT)
        assert isinstance(got, ZenohMessage) and got.sender == a._sender and own.sender == b._sender
        for c in (copy.copy(got), copy.deepcopy(got), pickle.loads(pickle.dumps(got))):
            assert type(c) is ZenohMessage and c.sender == got.sender and c.equals(got)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_board_silent_then_heard_from_another_bus_is_refused_until_the_part_is_reopened(caplog):
    """Old code: the intruder's broadcasts for the silent board 2 became its encoder readings."""
    channel = free_zenoh_channel("pin")
    cards_bus = ZenohBus(channel, preserve_timestamps=True)
    rack = CardRack(cards_bus, cards_for(FAST)).start()
    bus = ZenohBus(channel)
    intruder = ZenohBus(channel, preserve_timestamps=True)
    try:
        mc = host(bus).open()
        try:
            assert mc.encoders()[0] == pytest.approx([0.0, 0.0, 0.0], abs=0.1)
            bus.send(p.encode_request(2, p.Cmd.SET_BCAST_POLICY, 1, mask=0))  # board 2 (j2 on channel 1) goes silent
            time.sleep(2 * RATE_WINDOW)  # silent on its pinned sender for longer than a rate window
            assert mc.board_moved[2] == 0
            deadline = time.monotonic() + WAIT
            while not mc.board_moved[2]:
                assert time.monotonic() < deadline, "the host never noticed board 2 came back from elsewhere"
                forge(intruder, FORGED_DEG)
                time.sleep(p.POSITION_PERIOD)
            for _ in range(20):  # more of them: still not taken
                forge(intruder, FORGED_DEG)
            with pytest.raises(SenderChanged) as e:
                mc.encoders()
            line = str(e.value)
            assert "\n" not in line and line.startswith("arm/j2: board 2 went silent and came back from another")
            assert f"{cards_bus._sender:08x}, then {intruder._sender:08x}" in line and "open arm again" in line
            with pytest.raises(SenderChanged):
                mc.position_move([0.0, 0.0, 1.0])
            with pytest.raises(SenderChanged):
                mc.control_modes(["j2"])
            assert mc._pos[2] == pytest.approx(0.0, abs=0.1)  # the forged reading was never taken
            assert mc.encoders(["j0", "j1"])[0] == pytest.approx([0.0, 0.0], abs=0.1)  # board 1: its pinned sender
            mc.set_control_mode("position", ["j0"])
            mc.position_move([5.0], ["j0"])
            mc.wait_motion_done(timeout=WAIT, joints=["j0"])
            assert mc.board_moved == {2: 1}
            errors = [r.getMessage() for r in caplog.records if "comes back from sender" in r.getMessage()]
            assert len(errors) == 1 and "board 2" in errors[0] and f"{intruder._sender:08x}" in errors[0]
            # reopened with the intruder gone: the real card (its broadcasts back on from open()) is pinned again
            mc.close()
            intruder.shutdown()
            mc.open()
            assert mc.board_moved == {}
            wait_until(lambda: mc._pins.get(2, [None])[0] == cards_bus._sender, "board 2 pinned")
            assert mc.encoders()[0] == pytest.approx([5.0, 0.0, 0.0], abs=0.6)
        finally:
            mc.close()
    finally:
        bus.shutdown()
        intruder.shutdown()
        rack.stop()
        cards_bus.shutdown()
        assert rack.error is None


def test_a_second_sender_while_the_pinned_one_talks_is_still_an_address_conflict():
    """Two racks both serving board 2 over Zenoh: the doubled rate path, not a moved board."""
    channel = free_zenoh_channel("pin")
    buses = [ZenohBus(channel, preserve_timestamps=True) for _ in range(2)]
    racks = [CardRack(buses[0], cards_for(FAST)).start()]
    bus = ZenohBus(channel)
    try:
        with host(bus) as mc:
            mc.encoders()
            racks.append(CardRack(buses[1], cards_for([FAST[2]])).start())
            deadline = time.monotonic() + WAIT
            with pytest.raises(AddressConflict):  # noqa: PT012
                while time.monotonic() < deadline:
                    mc.encoders()
                    time.sleep(0.02)
            assert mc.address_conflicts[2] >= 1 and mc.board_moved[2] == 0
    finally:
        bus.shutdown()
        for r in racks:
            r.stop()
        for b in buses:
            b.shutdown()


def test_on_a_bus_without_senders_a_board_that_moves_racks_is_followed():
    """`virtual` frames name no sender: pinning is off, as before."""
    channel = new_channel()
    first = Rack(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    second = None
    try:
        with host(bus) as mc:
            assert mc.encoders()[0] == pytest.approx([0.0, 0.0, 0.0], abs=0.1)
            first.close()
            time.sleep(2 * RATE_WINDOW)
            moved = time.time()
            second = Rack(channel, joints=[FAST[2]])
            wait_until(lambda: mc._stamp[2] > moved, "board 2's broadcasts from the second rack")
            mc.encoders(["j2"])
            assert mc.board_moved == {} and mc._pins == {}
    finally:
        bus.shutdown()
        if second is not None:
            second.close()
