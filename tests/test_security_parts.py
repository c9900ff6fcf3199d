"""Security grants per part (issue 25 point 2): CAN frames keyed by id, so an ACL can grant a part's boards.

A card rack serves boards 1 (part `a`: j0, j1) and 2 (part `b`: j2) behind a listening Zenoh bus with the
robot's TLS, credentials and ACL. `learner2` may command board 1 only (`publish: ["can:1"]`) and read the
whole bus: it moves part a; part b's card hears nothing from it. A learner granted the whole bus (`can`)
commands both, as before. Certificates are made here (`test_security.make_ca`, `make_host`).
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import can
import pytest
import yaml
import zenoh

pytest.importorskip("cryptography")
from can_contract import WAIT  # noqa: E402
from test_hal_faults import FAST  # noqa: E402
from test_security import make_ca, make_host  # noqa: E402
from transport_rigs import free_zenoh_channel  # noqa: E402

from drivers.can import protocol as p  # noqa: E402
from drivers.can.card import cards_for  # noqa: E402
from drivers.can.motion_control import MIN_COMMAND_INTERVAL, MotionControl, ReplyTimeout  # noqa: E402
from drivers.can.rack import CardRack  # noqa: E402
from drivers.can.zenoh_bus import MAX_BATCH, ZenohBus, decode_sample, frame_key, frames_key  # noqa: E402
from drivers.config import ConfigError  # noqa: E402
from drivers.security import load_security  # noqa: E402
from drivers.zenoh_session import free_tcp_endpoint  # noqa: E402

pytestmark = pytest.mark.timeout(120)
USERS = {"robot": "robot-pw", "learner": "learner-pw", "learner2": "learner2-pw"}
GRANTS = [
    {"users": ["robot"], "hosts": ["robot"], "publish": ["can"], "subscribe": ["can"]},
    {"users": ["learner"], "publish": ["can"], "subscribe": ["can"]},
    {"users": ["learner2"], "publish": ["can:1"], "subscribe": ["can"]},
]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("parts")
    (root / "certs").mkdir()
    (root / "secrets").mkdir()
    ca = make_ca(root / "certs", "ca")
    for host in ("robot", "learner"):
        make_host(root / "certs", host, ca)
    (root / "secrets" / "users.txt").write_text("".join(f"{u}:{pw}\n" for u, pw in USERS.items()))
    return root


def section(site: Path, host: str, user: str, *, listen: bool, grants=GRANTS) -> Path:
    sec = {
        "tls": {"ca": "certs/ca.pem", "certificate": f"certs/{host}.pem", "key": f"certs/{host}.key"},
        "auth": {"user": user, "password": USERS[user]},
    }
    if listen:
        sec["auth"]["credentials"] = "secrets/users.txt"
        sec["acl"] = {"grants": grants}
    path = site / f"{user}-{'listen' if listen else 'connect'}.yaml"
    path.write_text(yaml.safe_dump({"security": sec}))
    return path


def wait_until(cond, what: str) -> None:
    deadline = time.monotonic() + WAIT
    while not cond():
        assert time.monotonic() < deadline, f"no {what} within {WAIT} s"
        time.sleep(0.01)


def part(name: str, joints, bus) -> MotionControl:
    return MotionControl(name, joints, bus, reply_timeout=1.0, stale_after=2.0)


# ---------------------------------------------------------------- the keys


def test_frames_travel_on_their_keys_in_order_and_counted_across_keys():
    assert frame_key(0x131, False) == "from" and frame_key(0x7F0, False) == "from"  # boards' frames: one key
    assert frame_key(0x201, False) == "to/1" and frame_key(0x00E, False) == "to/e"  # the host's, per board
    assert frame_key(0x131, True) == "x"
    ch = free_zenoh_channel("keys")
    a, b = ZenohBus(ch), ZenohBus(ch)
    seen: list[tuple[str, int]] = []
    watch = b._session.declare_subscriber(  # on Zenoh's thread: no Python thread to outlive the test
        f"{frames_key(ch)}/**",
        zenoh.handlers.Callback(
            lambda s: seen.append((str(s.key_expr), len(decode_sample(s.payload.to_bytes(), ch)[2]))), indirect=False
        ),
        allowed_origin=zenoh.Locality.REMOTE,
    )
    try:
        wait_until(lambda: a._pub.matching_status.matching, "peer")
        ids = [0x111] * (MAX_BATCH + 3) + [0x112, 0x121, 0x201, 0x203, 0x203, 0x1A1]
        a.send_many(
            can.Message(arbitration_id=i, data=struct.pack("<I", n), is_extended_id=False) for n, i in enumerate(ids)
        )
        a.send(can.Message(arbitration_id=0x1ABCDE, data=b"ext"))
        got = [b.recv(WAIT) for _ in range(len(ids) + 1)]
        assert [m.arbitration_id for m in got] == [*ids, 0x1ABCDE]
        assert [struct.unpack("<I", m.data)[0] for m in got[:-1]] == list(range(len(ids)))
        assert b.frames_lost == 0 and b.malformed == 0
        # one sample per run of one key (up to MAX_BATCH frames): a rack's burst of several boards is one run
        k = frames_key(ch)
        wait_until(lambda: len(seen) == 6, "the samples")
        assert seen == [
            (f"{k}/from", MAX_BATCH),
            (f"{k}/from", 5),
            (f"{k}/to/1", 1),
            (f"{k}/to/3", 2),
            (f"{k}/from", 1),
            (f"{k}/x", 1),
        ]
    finally:
        watch.undeclare()
        a.shutdown()
        b.shutdown()


def test_a_boards_group_expands_to_the_frames_to_and_from_those_boards(site):
    sec = load_security(section(site, "robot", "robot", listen=True), can_channel="icub")
    assert sec.keys(["can:3,4"]) == [
        "can/icub/frames/to/3",
        "can/icub/frames/to/4",
        "can/icub/sync/**",
    ]
    rules = {r["id"]: r["key_exprs"] for r in sec.acl()["rules"]}
    assert rules["grant2-publish-in"] == ["can/icub/frames/to/1", "can/icub/sync/**"]
    assert rules["grant2-publish-out"] == ["can/icub/**"]  # the bus's subscriber to the whole channel goes out
    assert rules["grant0-publish-in"] == rules["grant0-publish-out"] == ["can/icub/**"]  # the whole bus: as before


@pytest.mark.parametrize(
    ("publish", "subscribe", "expected"),
    [
        (["can:0"], ["can"], "can:<board>[,<board>...] with board addresses 1-14 (not 'can:0')"),
        (["can:3,x"], ["can"], "with board addresses 1-14 (not 'can:3,x')"),
        (["can:"], ["can"], "(not 'can:')"),
        (["can:3"], ["can:3"], "'can:3' in publish only"),
    ],
)
def test_a_bad_boards_group_fails_in_one_line_naming_file_and_field(site, publish, subscribe, expected):
    path = section(
        site, "robot", "robot", listen=True, grants=[{"users": ["x"], "publish": publish, "subscribe": subscribe}]
    )
    with pytest.raises(ConfigError) as e:
        load_security(path)
    line = str(e.value)
    assert "\n" not in line and line.startswith(f"{path}: field 'security.acl.grants[0]'") and expected in line, line


# ---------------------------------------------------------------- over the secure bus


@pytest.fixture
def cards(site):
    """(channel, bus endpoint, rack) of boards 1 and 2 behind a listening bus with the ACL."""
    ch = free_zenoh_channel("parts")
    ep = free_tcp_endpoint()
    bus = ZenohBus(ch, listen=ep, preserve_timestamps=True, security=str(section(site, "robot", "robot", listen=True)))
    rack = CardRack(bus, cards_for(FAST)).start()
    try:
        yield ch, ep, rack
    finally:
        rack.stop()
        bus.shutdown()
        assert rack.error is None


def host_bus(site, cards, user: str) -> ZenohBus:
    ch, ep, _ = cards
    return ZenohBus(ch, connect=ep, security=str(section(site, "learner", user, listen=False)))


def card(rack: CardRack, board: int):
    return next(c for c in rack.cards if c.address == board)


def test_a_learner_granted_one_parts_boards_commands_it_and_not_the_other(site, cards):
    """Old code: every frame went on one key, so `can:1` could not be granted (nor expressed)."""
    ch, _, rack = cards
    bus = host_bus(site, cards, "learner2")
    as_board = []  # what reaches the robot's bus on the boards' key from another session
    watch = rack.bus._session.declare_subscriber(
        f"{frames_key(ch)}/from",
        zenoh.handlers.Callback(as_board.append, indirect=False),
        allowed_origin=zenoh.Locality.REMOTE,
    )
    try:
        with part("a", FAST[:2], bus) as a, part("b", FAST[2:], bus) as b:
            a.set_control_mode("position")
            a.position_move([4.0, -3.0])
            a.wait_motion_done(timeout=WAIT)
            assert card(rack, 1).position(0) == pytest.approx(4.0, abs=FAST[0].tolerance)
            assert b.encoders()[0] == pytest.approx([0.0], abs=0.1)  # it reads the whole bus
            with pytest.raises(ReplyTimeout, match=r"^b/j2: no GET_CONTROL_MODE reply from board 2"):
                b.set_control_mode("position")  # its switch and its queries never reach board 2
            bus.send(p.encode_request(2, p.Cmd.POSITION_MOVE, 1, target=2000, speed=p.speed_field(1000)))
            a.position_move([0.0, 0.0])  # after the forbidden move: board 1's card heard it, so board 2's would have
            a.wait_motion_done(timeout=WAIT)
            axis = card(rack, 2).axes[1]
            assert axis.mode == p.ControlMode.IDLE and axis.target == 0.0 and card(rack, 2).position(1) == 0.0
            assert b.encoders()[0] == pytest.approx([0.0], abs=0.1)
            # Granted board 1's commands, it still cannot speak as board 1 (forge its broadcasts).
            bus.send(p.encode_position(1, 5000, 5000))
            time.sleep(MIN_COMMAND_INTERVAL)  # the host's clock is the wall clock here
            a.position_move([1.0, 1.0])  # after the forged broadcast: a command it may send, which arrives
            a.wait_motion_done(timeout=WAIT)
            assert as_board == [] and a.encoders()[0] == pytest.approx([1.0, 1.0], abs=FAST[0].tolerance)
    finally:
        watch.undeclare()
        bus.shutdown()


def test_a_learner_granted_the_whole_bus_commands_every_part_as_before(site, cards):
    rack = cards[2]
    bus = host_bus(site, cards, "learner")
    try:
        with part("b", FAST[2:], bus) as b:
            b.set_control_mode("position")
            b.position_move([6.0])
            b.wait_motion_done(timeout=WAIT)
            assert card(rack, 2).position(1) == pytest.approx(6.0, abs=FAST[2].tolerance)
    finally:
        bus.shutdown()
