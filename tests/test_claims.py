"""One commander per part (issue 25 point 2): two clients of one part over a real Zenoh network on loopback,
each with its own session connected to the robot side's (which mirrors their claims); the cards on a virtual
CAN bus. The claimant commands, the other is read-only and
refused in one line naming the holder, until the holder's session ends."""

from __future__ import annotations

import dataclasses
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable

import can
import numpy as np
import pytest
from can_contract import CONTRACT_JOINTS, WAIT, fresh_encoders

from drivers.can.card import cards_for
from drivers.can.motion_control import MotionControl, NotCommander
from drivers.can.rack import CardRack
from drivers.claims import PartClaim, claim_key, holder_name
from drivers.liveliness import declare_alive
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from tests.helpers import ROOT, confsm

JOINTS = [dataclasses.replace(j, ref_speed=150.0, max_speed=300.0, tolerance=0.5) for j in CONTRACT_JOINTS]
ROBOT, PART = "claimbot", "arm"


def until(ok: Callable[[], bool], what: str) -> None:
    """Wait (bounded, wall clock: the tokens travel in wall time) until `ok()`."""
    deadline = time.monotonic() + WAIT
    while not ok():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


@pytest.fixture
def cards():
    channel = f"claims-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    rack = CardRack(bus, cards_for(JOINTS, None)).start()
    yield rack, channel
    rack.stop()
    bus.shutdown()
    assert rack.error is None


@pytest.fixture
def sessions():
    """Two client sessions, connected only to the robot side's (as `confsm learn` connects to `confsm sim`)."""
    endpoint = free_tcp_endpoint()
    robot_side = open_session(ZenohConfig(listen=[endpoint]))
    alive = declare_alive(robot_side, ROBOT, "robot")
    first = open_session(ZenohConfig(connect=[endpoint]))
    second = open_session(ZenohConfig(connect=[endpoint]))
    yield first, second
    second.close()
    first.close()
    alive.undeclare()
    robot_side.close()


def client(session, channel: str, holder: str) -> tuple[MotionControl, PartClaim, can.BusABC]:
    """A host of the part on its own CAN bus, guarded by its claim (as `RobotClient.configure` does)."""
    bus = can.Bus(interface="virtual", channel=channel)
    claim = PartClaim(session, ROBOT, PART, holder)
    claim.acquire()
    mc = MotionControl(PART, JOINTS, bus, reply_timeout=5.0, stale_after=2.0)
    mc.guard = claim.check
    return mc.open(), claim, bus


def position(rack: CardRack, i: int) -> float:
    j = JOINTS[i]
    return next(c for c in rack.cards if c.address == j.board).position(j.channel)


def test_a_second_client_is_read_only_naming_the_holder_until_the_holder_leaves(cards, sessions):
    """Old code: both clients commanded the part and undid each other's moves, never warned."""
    rack, channel = cards
    first_session, second_session = sessions
    first, first_claim, first_bus = client(first_session, channel, "learner-1a2b3c4d")
    assert first_claim.held
    # The second client starts once the first's claim has reached its side of the network.
    probe = PartClaim(second_session, ROBOT, PART, holder_name("probe"))
    until(lambda: probe.holders() == ["learner-1a2b3c4d"], "the first client's claim never reached the second")
    probe.close()
    second, second_claim, second_bus = client(second_session, channel, "learner-99999999")
    try:
        assert not second_claim.held
        first.set_control_mode("position")
        first.position_move([10.0, -10.0, 5.0])
        first.wait_motion_done(timeout=WAIT)

        # Read-only: encoders and status work; every command is refused in one line, and nothing moves.
        assert fresh_encoders(second, after=second.clock.now()) == pytest.approx([10.0, -10.0, 5.0], abs=0.5)
        assert set(second.status()) == set(second.boards)
        line = f"{PART} is commanded by learner-1a2b3c4d (claim {claim_key(ROBOT, PART)}); this client is read-only"
        for command in (
            lambda: second.position_move([0.0, 0.0, 0.0]),
            lambda: second.set_control_mode("idle"),
            lambda: second.stop(),
            lambda: second.velocity_move([1.0, 1.0, 1.0]),
        ):
            with pytest.raises(NotCommander) as refused:
                command()
            assert str(refused.value) == line
        assert second.read_encoders() == pytest.approx([10.0, -10.0, 5.0], abs=0.5)  # queries are no commands
        assert [position(rack, i) for i in range(3)] == pytest.approx([10.0, -10.0, 5.0], abs=0.5)

        # The claim ends with its holder's session: the second client's next command claims the part.
        first.close()
        first_bus.shutdown()
        first_session.close()

        def commands() -> bool:
            try:
                second.set_control_mode("position")
            except NotCommander:
                return False
            return True

        until(commands, "the claim outlived its holder's session")
        assert second_claim.held
        second.position_move([0.0, 0.0, 0.0])
        second.wait_motion_done(timeout=WAIT)
        assert [position(rack, i) for i in range(3)] == pytest.approx([0.0, 0.0, 0.0], abs=0.5)
    finally:
        second.close()
        second_claim.close()
        second_bus.shutdown()
        first_claim.close()


def test_of_two_claims_made_at_one_moment_the_first_name_keeps_the_part(cards, sessions):
    """A claim that another client declared without seeing this one's (both found the part free): the name that
    sorts first keeps it, the other client turns read-only naming it."""
    rack, channel = cards
    first_session, second_session = sessions
    mc, claim, bus = client(first_session, channel, "learner-bbbbbbbb")
    try:
        mc.set_control_mode("position")
        # What a client that claimed at the same moment leaves on the network: its two tokens.
        rival = [second_session.liveliness().declare_token(f"{claim_key(ROBOT, PART)}/learner-aaaaaaaa")]
        rival.append(second_session.liveliness().declare_token(claim_key(ROBOT, PART)))
        until(lambda: not claim.held, "the claim was kept beside a rival that sorts first")
        with pytest.raises(NotCommander, match=r"^arm is commanded by learner-aaaaaaaa \(claim claimbot/claim/arm\)"):
            mc.position_move([5.0, 5.0, 5.0])
        assert not np.any(np.abs([position(rack, i) for i in range(3)]) > 0.5)
        for token in rival:
            token.undeclare()
        until(claim.acquire, "the part stayed claimed after the rival left")
    finally:
        mc.close()
        claim.close()
        bus.shutdown()


@pytest.mark.slow
def test_a_second_learner_on_a_claimed_part_exits_2_in_one_line_and_the_claim_dies_with_its_holder(tmp_path):
    """`confsm learn` against a simulator whose right_arm another learner commands: one line naming the holder,
    exit 2, nothing stored; once that learner is killed its claim is gone."""
    endpoint = free_tcp_endpoint()
    robot = [
        "can.bus.interface=zenoh",
        f"can.bus.channel=claim-{uuid.uuid4().hex[:8]}",
        f"can.bus.port={int(free_tcp_endpoint().rsplit(':', 1)[1])}",
        f"zenoh.listen=[{endpoint}]",
        f"sim.cache_dir={tmp_path}",
        "sim.realtime_factor=1.0",
        "sim.sync=free",
    ]
    exp = str(ROOT / "configs" / "experiments" / "james_active.yaml")
    learn = ["learn", exp, "--set=epochs=1", "--set=steps_per_epoch=100000", *[f"--set=robot.{o}" for o in robot]]
    sim = confsm("sim", str(ROOT / "configs" / "robots" / "james.yaml"), *[f"--set={o}" for o in robot], timeout=240)
    first = None
    try:
        sim.wait_for("confsm sim: james up")
        first = confsm(*learn, "--out", str(tmp_path / "first"), timeout=240)
        first.wait_for("confsm: robot james connected")
        done = subprocess.run(
            [sys.executable, "-m", "confsm.cli", *learn, "--out", str(tmp_path / "second")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 2, done.stdout + done.stderr
        assert "Traceback" not in done.stderr, done.stderr
        last = done.stderr.strip().splitlines()[-1]
        assert re.fullmatch(
            r"confsm: right_arm is commanded by learner-[0-9a-f]{8} \(claim james/claim/right_arm\); "
            r"this client is read-only",
            last,
        ), done.stderr
        assert not (tmp_path / "second" / "samples.sqlite").exists()

        session = open_session(ZenohConfig(connect=[endpoint]))
        try:
            watch = PartClaim(session, "james", "right_arm", holder_name("probe"))
            holder = last.split(" is commanded by ")[1].split(" ")[0]
            until(lambda: watch.holders() == [holder], "the first learner's claim is not on the network")
            first.proc.send_signal(signal.SIGKILL)
            first.finish(60)
            until(lambda: watch.holders() == [], "the claim outlived its holder's process")
            watch.close()
        finally:
            session.close()
    finally:
        if first is not None and first.proc.poll() is None:
            first.proc.kill()
            first.finish(60)
        sim.proc.send_signal(signal.SIGINT)
        sim.finish(60)
