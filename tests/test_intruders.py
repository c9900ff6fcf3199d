"""The intruder table (issue 25 point 2): what a process that reaches a robot's CAN bus over Zenoh can do.

A card rack (boards 1 and 2) behind one bus, a host holding the part open in position mode on another, and
an intruder on a third that knows the channel (and, where the case says so, some credentials). The intruder
(1) listens for half a second, (2) sends board 2 a POSITION_MOVE of 20 deg, (3) turns board 2's broadcasts
off and forges them at the board's own rate for longer than the host's `stale_after`. Truth is the card
backend: "moved" is what the card's joint did; "forged reads accepted" counts the host's encoder reads that
returned the forged angle.
Each case prints one line that `tools/reliability.py --intruders` turns into the rows of docs/reliability.md:

    intruder <case>: frames received N, joint moved X deg, forged reads accepted K, <what the host saw>
"""

from __future__ import annotations

import time

import pytest

pytest.importorskip("cryptography")
from can_contract import WAIT  # noqa: E402
from test_board_pinning import FORGED_DEG, forge  # noqa: E402
from test_hal_faults import FAST, host  # noqa: E402
from test_security_parts import section, site  # noqa: E402, F401  (site: the module's certificates)
from transport_rigs import free_zenoh_channel  # noqa: E402

from drivers.can import protocol as p  # noqa: E402
from drivers.can.card import cards_for  # noqa: E402
from drivers.can.motion_control import RATE_WINDOW, MotionControlError  # noqa: E402
from drivers.can.rack import CardRack  # noqa: E402
from drivers.can.zenoh_bus import ZenohBus  # noqa: E402
from drivers.zenoh_session import free_tcp_endpoint  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]
J2 = FAST[2]  # board 2, channel 1: the joint the intruder goes for
MOVE_DEG = 20.0


def probe(intruder: ZenohBus, mc, rack: CardRack) -> tuple[int, float, int, str]:
    """(frames the intruder received in 0.5 s, deg board 2's joint moved, forged reads the host took, what the
    host said last)."""
    card = next(c for c in rack.cards if c.address == J2.board)
    frames, end = 0, time.monotonic() + 0.5
    while time.monotonic() < end:
        frames += intruder.recv(0.05) is not None
    before = card.position(J2.channel)
    speed = p.speed_field(J2.ref_speed * J2.ticks_per_deg)
    target = round((before + MOVE_DEG) * J2.ticks_per_deg)
    intruder.send(p.encode_request(J2.board, p.Cmd.POSITION_MOVE, J2.channel, target=target, speed=speed))
    time.sleep(2 * MOVE_DEG / J2.ref_speed + 0.5)  # the move's trajectory, twice over
    moved = abs(card.position(J2.channel) - before)
    intruder.send(p.encode_request(J2.board, p.Cmd.SET_BCAST_POLICY, J2.channel, mask=0))
    time.sleep(2 * RATE_WINDOW)  # longer than the host waits before a silent board may come back elsewhere
    accepted, said = 0, "read the card's own angle"
    end = time.monotonic() + mc.stale_after + 0.5  # a board silent throughout is stale by the end
    while time.monotonic() < end:
        forge(intruder, FORGED_DEG)
        try:
            accepted += abs(mc.encoders(["j2"])[0][0] - FORGED_DEG) < 0.5
        except MotionControlError as e:
            said = f"{type(e).__name__}"
        time.sleep(p.POSITION_PERIOD)
    return frames, moved, accepted, said


def report(case: str, frames: int, moved: float, accepted: int, said: str) -> None:
    print(f"\nintruder {case}: frames received {frames}, joint moved {moved:.1f} deg, ", end="")
    print(f"forged reads accepted {accepted}, {said}")


def world(cards_bus: ZenohBus, host_bus: ZenohBus):
    rack = CardRack(cards_bus, cards_for(FAST)).start()
    mc = host(host_bus).open()
    mc.set_control_mode("position")
    mc.position_move([0.0, 0.0, 0.0])
    mc.wait_motion_done(timeout=WAIT)
    return rack, mc


def test_on_an_unsecured_bus_an_intruder_listens_and_moves_the_arm_but_no_forged_read_is_taken():
    """Before pinning: 100 of 100 forged broadcasts became the host's readings (issue 25's probe)."""
    channel = free_zenoh_channel("intruder")
    cards_bus, host_bus = ZenohBus(channel, preserve_timestamps=True), ZenohBus(channel)
    intruder = ZenohBus(channel, preserve_timestamps=True)
    rack = mc = None
    try:
        rack, mc = world(cards_bus, host_bus)
        frames, moved, accepted, said = probe(intruder, mc, rack)
        report("unsecured, knows the channel", frames, moved, accepted, said)
        assert frames > 0 and moved == pytest.approx(MOVE_DEG, abs=J2.tolerance)  # what `unsecured_line` warns of
        assert accepted == 0 and said == "SenderChanged" and mc.board_moved[J2.board] == 1
    finally:
        if mc is not None:
            mc.close()
        if rack is not None:
            rack.stop()
        for b in (intruder, host_bus, cards_bus):
            b.shutdown()


@pytest.fixture
def secured(site):  # noqa: F811
    """(bus endpoint, cards bus, the learner's host bus) of a robot whose bus has TLS, credentials and the ACL."""
    channel = free_zenoh_channel("intruder")
    ep = free_tcp_endpoint()
    robot = str(section(site, "robot", "robot", listen=True))
    cards_bus = ZenohBus(channel, listen=ep, preserve_timestamps=True, security=robot)
    host_bus = ZenohBus(channel, connect=ep, security=str(section(site, "learner", "learner", listen=False)))
    try:
        yield channel, ep, cards_bus, host_bus
    finally:
        host_bus.shutdown()
        cards_bus.shutdown()


def test_on_a_secured_bus_a_process_without_credentials_hears_and_moves_nothing(site, secured):  # noqa: F811
    channel, ep, cards_bus, host_bus = secured
    rack, mc = world(cards_bus, host_bus)
    intruder = None
    try:
        try:
            intruder = ZenohBus(channel, connect=ep, preserve_timestamps=True, join_timeout=2.0)
        except Exception as e:  # the TLS handshake or the join fails, in Zenoh's words
            report("secured, no credentials", 0, 0.0, 0, f"cannot join ({type(e).__name__})")
            return
        frames, moved, accepted, said = probe(intruder, mc, rack)  # its session opens, with no one to talk to
        report("secured, no credentials", frames, moved, accepted, said)
        assert frames == 0 and moved == 0.0 and accepted == 0 and said == "read the card's own angle"
    finally:
        if intruder is not None:
            intruder.shutdown()
        mc.close()
        rack.stop()


def insider(site, secured, user: str) -> tuple[int, float, int, str]:  # noqa: F811
    """`probe` by a process holding `user`'s credentials on the secured bus."""
    channel, ep, cards_bus, host_bus = secured
    rack, mc = world(cards_bus, host_bus)
    sec = str(section(site, "learner", user, listen=False))
    intruder = ZenohBus(channel, connect=ep, preserve_timestamps=True, security=sec)
    try:
        return probe(intruder, mc, rack)
    finally:
        intruder.shutdown()
        mc.close()
        rack.stop()


def test_on_a_secured_bus_a_learner_granted_another_part_neither_moves_nor_forges_this_one(site, secured):  # noqa: F811
    """learner2 may command board 1 only (`can:1`): board 2 never hears it, and it cannot speak as a board."""
    frames, moved, accepted, said = insider(site, secured, "learner2")
    report("secured, credentials granted board 1 only", frames, moved, accepted, said)
    assert frames > 0 and moved == 0.0 and accepted == 0 and said == "read the card's own angle"


def test_on_a_secured_bus_the_learners_own_credentials_command_its_part_and_still_forge_no_read(site, secured):  # noqa: F811
    """A second process holding the learner's credentials has the learner's rights: credentials are the boundary
    (keep them to the learner's host), and pinning still refuses its forged broadcasts."""
    frames, moved, accepted, said = insider(site, secured, "learner")
    report("secured, the learner's own credentials", frames, moved, accepted, said)
    assert frames > 0 and moved == pytest.approx(MOVE_DEG, abs=J2.tolerance)
    # its forged frames reach the robot's bus, which forwards them to no other peer: the host sees board 2 fall
    # silent (StaleEncoders); where they reach it (a mesh, a router), pinning refuses them (SenderChanged)
    assert accepted == 0 and said in ("StaleEncoders", "SenderChanged")
