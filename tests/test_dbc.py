"""The shipped DBC is generated from protocol.py and round-trips with cantools.

A DBC message has one length, and a polling ID carries commands of several lengths: the
polling messages have their longest command's length, a command's own length is where its
last signal ends (tools/gen_dbc.py, `drivers.can.monitor.frame_length`, the messages'
`CommandLengths` attribute), and a board also takes a command zero-padded to the message's
length, which is what cantools encodes. `decode` below holds frames to their command's
length, as `python -m drivers.can.monitor` does; broadcasts and bootloader frames need
nothing but plain strict cantools. Values are physical: ticks, ticks/s (protocol.FIELD_UNITS).
"""

import argparse
import os
import re
import runpy
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path
from unittest import mock

import can
import cantools
import pytest
from cantools.database.errors import DecodeError
from cantools.subparsers import monitor
from hypothesis import given
from hypothesis import strategies as st
from test_can_protocol import layout_values
from transport_rigs import WAIT, free_zenoh_channel

from drivers.can import protocol as p
from drivers.can.card import cards_for
from drivers.can.config import JointConfig
from drivers.can.monitor import Monitor, frame_length
from drivers.can.motion_control import MotionControl
from drivers.can.rack import CardRack

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "drivers" / "can" / "icub_mc.dbc"


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))


def test_dbc_on_disk_is_what_the_tool_generates():
    gen = runpy.run_path(str(ROOT / "tools" / "gen_dbc.py"))
    assert DBC.read_text() == gen["dbc_text"](), "run: python tools/gen_dbc.py"


def physical(prefix: str, values: dict[str, int]) -> dict[str, float]:
    """Raw field values as the DBC's signals say them (prefixed names, units' scales)."""
    return {prefix + k: v * p.FIELD_UNITS.get(k, ("", 1))[1] for k, v in values.items()}


def decode(db, msg: can.Message, decode_choices: bool = False) -> dict:
    """Strict cantools decoding of a frame held to its exact DBC length."""
    message = db.get_message_by_frame_id(msg.arbitration_id)
    data = bytes(msg.data)
    if len(data) != frame_length(message, data):
        raise DecodeError(f"{message.name}: {len(data)} bytes, the DBC says {frame_length(message, data)}")
    # cantools decodes every multiplexer branch at the message length (cantools#401): pad past the
    # command's last signal, where none of its signals lies.
    return message.decode(data.ljust(message.length, b"\0"), decode_choices=decode_choices)


def encode(db, name: str, values: dict) -> can.Message:
    """The frame cantools encodes for message `name`, as it encodes it."""
    message = db.get_message_by_name(name)
    return can.Message(arbitration_id=message.frame_id, data=message.encode(values), is_extended_id=False)


def test_every_board_has_every_message_at_its_true_length(db):
    for b in p.BOARD_ADDRESSES:
        for replies, name in ((False, f"MC_CMD_B{b}"), (True, f"MC_REPLY_B{b}")):
            message = db.get_message_by_name(name)
            layouts = {c: s.reply if replies else s.request for c, s in p.COMMANDS.items()}
            layouts = {c: lay for c, lay in layouts.items() if lay}
            assert message.frame_id == p.make_id(p.MsgClass.POLLING_MC, b if replies else p.HOST, 0 if replies else b)
            assert message.length == max(lay.length for lay in layouts.values())
            assert replies or message.length == p.COMMAND_LENGTH
            assert {c: frame_length(message, bytes((c,))) for c in layouts} == {c: v.length for c, v in layouts.items()}
            attribute = message.dbc.attributes["CommandLengths"].value
            assert dict(kv.split("=") for kv in attribute.split()) == {
                c.name: str(v.length) for c, v in layouts.items()
            }
        fixed = [(p.make_id(p.MsgClass.PERIODIC_MC, b, t), lay.length) for t, lay in p.PERIODIC.items()]
        fixed.append((p.make_id(p.MsgClass.BOOTLOADER, b, p.HOST), p.DISCOVERY_REPLY.length))
        for frame_id, length in fixed:
            assert db.get_message_by_frame_id(frame_id).length == length
    assert db.get_message_by_frame_id(p.make_id(p.MsgClass.BOOTLOADER, p.HOST, p.BROADCAST)).length == 1


@given(st.data())
def test_cantools_encodes_and_decodes_commands_and_replies_like_the_code(db, data):
    cmd = data.draw(st.sampled_from(list(p.COMMANDS)))
    board = data.draw(st.sampled_from(list(p.BOARD_ADDRESSES)))
    joint = data.draw(st.integers(0, 1))
    spec = p.COMMANDS[cmd]
    for reply, layout in ((False, spec.request), (True, spec.reply)):
        if layout is None:
            continue
        values = data.draw(layout_values(layout))
        signals = {"CMD": cmd, "JOINT": joint, **physical(f"{cmd.name}_", values)}
        if reply:
            ours, name = p.encode_reply(board, cmd, joint, **values), f"MC_REPLY_B{board}"
            assert p.decode_reply(ours).values == values
        else:
            ours, name = p.encode_request(board, cmd, joint, **values), f"MC_CMD_B{board}"
            assert p.decode_request(ours).values == values
        theirs = encode(db, name, signals)  # our frame, zero-padded to the message's 7 bytes
        assert (theirs.arbitration_id, bytes(theirs.data)) == (ours.arbitration_id, bytes(ours.data).ljust(7, b"\0"))
        if not reply:
            assert p.decode_request(theirs).values == values
        assert decode(db, ours) == signals


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.PERIODIC[p.Periodic.POSITION]))
def test_cantools_round_trips_position_strictly(db, board, values):
    msg = p.encode_position(board, values["ticks0"], values["ticks1"])
    _, t0, t1 = p.decode_position(msg)
    assert db.decode_message(msg.arbitration_id, bytes(msg.data)) == {"ticks0": t0, "ticks1": t1}
    assert db.encode_message(msg.arbitration_id, values) == bytes(msg.data)


def test_signals_carry_the_protocols_units_and_scales(db):
    """Positions in ticks (with the degrees conversion in a comment), speeds in ticks/s at SPEED_UNIT a count."""
    seen = set()
    for message in db.messages:
        for signal in message.signals:
            field = next((f for f in p.FIELD_UNITS if signal.name.endswith(f"_{f}") or signal.name == f), None)
            unit, scale = p.FIELD_UNITS.get(field, (None, 1))
            assert (signal.unit, signal.scale, signal.offset) == (unit, scale, 0), signal.name
            if unit == "ticks":
                assert "ticks_per_deg" in signal.comment, signal.name
            seen.add(unit)
    assert seen == {None, "ticks", "ticks/s", "ticks/s^2", "frames"}
    move = db.get_message_by_name("MC_CMD_B3")
    assert move.get_signal_by_name("POSITION_MOVE_speed").scale == p.SPEED_UNIT == 10
    frame = p.encode_request(3, p.Cmd.POSITION_MOVE, 0, target=-900, speed=p.speed_field(455.0))
    assert db.decode_message(frame.arbitration_id, bytes(frame.data)) == {
        "CMD": "POSITION_MOVE",
        "JOINT": 0,
        "POSITION_MOVE_target": -900,
        "POSITION_MOVE_speed": 460,  # 455 ticks/s, in 10 ticks/s counts
    }


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.PERIODIC[p.Periodic.STATUS]))
def test_cantools_round_trips_status_strictly(db, board, values):
    msg = p.encode_status(board, p.Status(**values))
    _, status = p.decode_status(msg)
    got = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
    assert got == {n: getattr(status, n) for n in p.STATUS_FIELDS}
    assert db.encode_message(msg.arbitration_id, values) == bytes(msg.data)


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.DISCOVERY_REPLY))
def test_cantools_round_trips_discovery_strictly(db, board, values):
    ask = p.encode_discovery()
    assert db.decode_message(ask.arbitration_id, bytes(ask.data), decode_choices=False) == {"BL_CMD": 0xFF}
    assert db.encode_message(ask.arbitration_id, {"BL_CMD": "DISCOVERY"}) == bytes(ask.data)
    msg = p.encode_discovery_reply(p.BoardInfo(board, **values))
    info = p.decode_discovery_reply(msg)
    expected = {"BL_CMD": p.BOOTLOADER_DISCOVER, **{n: getattr(info, n) for n in values}}
    assert db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False) == expected
    assert db.encode_message(msg.arbitration_id, expected) == bytes(msg.data)


def test_decode_rejects_frames_of_another_length(db):
    good = p.encode_request(2, p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    for data in (bytes(good.data)[:1], bytes(good.data) + b"\0"):
        with pytest.raises(DecodeError):
            decode(db, can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False))


def test_cantools_names_commands_and_modes(db):
    got = decode(db, p.encode_request(2, p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION), decode_choices=True)
    assert (str(got["CMD"]), got["JOINT"], str(got["SET_CONTROL_MODE_mode"])) == ("SET_CONTROL_MODE", 1, "POSITION")
    msg = p.encode_status(2, p.Status(mode0=p.ControlMode.VELOCITY))
    assert str(db.decode_message(msg.arbitration_id, bytes(msg.data))["mode0"]) == "VELOCITY"


def ours(msg: can.Message) -> dict:
    """protocol.py's decoding of any frame, as the DBC names the signals, in the DBC's units."""
    cls, _, low = p.parse_id(msg.arbitration_id)
    if cls == p.MsgClass.PERIODIC_MC and low == p.Periodic.POSITION:
        _, t0, t1 = p.decode_position(msg)
        return {"ticks0": t0, "ticks1": t1}
    if cls == p.MsgClass.PERIODIC_MC:
        status = p.decode_status(msg)[1]
        return {n: getattr(status, n) for n in p.STATUS_FIELDS}
    if cls == p.MsgClass.BOOTLOADER and low == p.BROADCAST:
        p.decode_discovery(msg)
        return {"BL_CMD": p.BOOTLOADER_DISCOVER}
    if cls == p.MsgClass.BOOTLOADER:
        info = p.decode_discovery_reply(msg)
        return {"BL_CMD": p.BOOTLOADER_DISCOVER, **{n: getattr(info, n) for n in p.DISCOVERY_REPLY.names}}
    rep = p.decode_reply(msg) if low == p.HOST else p.decode_request(msg)
    return {"CMD": rep.cmd, "JOINT": rep.joint, **physical(f"{rep.cmd.name}_", rep.values)}


@pytest.fixture(scope="module")
def host_session() -> list[can.Message]:
    """Every frame on the bus while MotionControl drives cards in a CardRack through its whole API."""
    channel = f"dbc-{uuid.uuid4().hex}"
    joints = [
        JointConfig("a", 2, 0, min=-20, max=20),
        JointConfig("b", 2, 1, ticks_per_deg=-50.0),
        JointConfig("c", 3, 0),
    ]
    cards_bus, host_bus, sniffer = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    rack = CardRack(cards_bus, cards_for(joints))
    try:
        with rack, MotionControl("arm", joints, host_bus, reply_timeout=2.0) as mc:
            mc.discover()
            mc.set_control_mode("position")
            mc.position_move([2.0, -1.0, 1.0])
            mc.wait_motion_done(timeout=5.0)
            mc.encoders(), mc.read_encoders(), mc.control_modes(), mc.status()
            mc.stop()
            mc.set_control_mode("velocity", ["c"])
            mc.velocity_move([5.0], ["c"], acc=50.0)
            mc.stop(["c"])
            mc.set_broadcast_policy([p.Periodic.POSITION, p.Periodic.STATUS])
            time.sleep(0.05)
        frames = list(iter(lambda: sniffer.recv(0.01), None))
    finally:
        for bus in (cards_bus, host_bus, sniffer):
            bus.shutdown()
    assert rack.error is None and mc.rx_errors == {}
    assert all(c.errors == {} for c in rack.cards)
    return frames


def test_host_and_card_frames_decode_strictly_like_the_code(db, host_session):
    kinds = {p.parse_id(m.arbitration_id)[::2] for m in host_session}
    # commands to boards 2 and 3, replies, POSITION, STATUS, discovery and its replies
    assert {(0, 2), (0, 3), (0, 0), (1, 1), (1, 3), (7, 0), (7, 15)} <= kinds
    sent = {p.decode_request(m).cmd for m in host_session if p.parse_id(m.arbitration_id)[::2] in ((0, 2), (0, 3))}
    assert sent == set(p.COMMANDS) - {p.Cmd.GET_FIRMWARE_VERSION}  # the host never asks for the firmware version
    for msg in host_session:
        assert decode(db, msg) == ours(msg), msg


def test_commands_as_cantools_encodes_them_drive_a_card_over_a_virtual_bus(db):
    """HIL: every command built by cantools from the DBC and sent as cantools encodes it (zero-padded to 7
    bytes, no cutting) on a python-can virtual bus sets modes and moves joints of an emulated card; its replies
    and broadcasts, decoded by cantools, report it. The rack is ticked in robot time, 1 ms a step."""
    joints = [JointConfig("a", 6, 0, min=-10, max=10), JointConfig("b", 6, 1)]
    channel = f"dbc-hil-{uuid.uuid4().hex}"
    card_bus, host = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    rack = CardRack(card_bus, cards_for(joints))
    (card,) = rack.cards
    state = {"now": 0.0, "heard": []}
    sent: list[p.Cmd] = []
    reply_id = p.make_id(p.MsgClass.POLLING_MC, 6, p.HOST)

    def run(seconds: float) -> list[can.Message]:
        """Tick the rack for `seconds`; what the host heard meanwhile."""
        heard = []
        for _ in range(round(seconds / 0.001)):
            state["now"] += 0.001
            rack.tick(state["now"])
            heard += iter(lambda: host.recv(0), None)
        state["heard"] += heard
        return heard

    def send(cmd: p.Cmd, joint: int = 0, **fields: float | str) -> dict:
        """Send a cantools-encoded command (`fields` in the DBC's units); cantools' decoding of the reply, if any."""
        signals = {"CMD": cmd.name, "JOINT": joint, **{f"{cmd.name}_{k}": v for k, v in fields.items()}}
        frame = db.encode_message("MC_CMD_B6", signals)
        assert len(frame) == 7
        host.send(can.Message(arbitration_id=0x006, data=frame, is_extended_id=False))
        sent.append(cmd)
        replies = [m for m in run(0.001) if m.arbitration_id == reply_id]
        assert len(replies) == (p.COMMANDS[cmd].reply is not None), cmd
        # a reply is as long as its command: cantools decodes it with allow_truncated (--no-strict)
        return db.decode_message(reply_id, bytes(replies[0].data), allow_truncated=True) if replies else {}

    def broadcasts(name: str, heard: list[can.Message]) -> list[dict]:
        frame_id = db.get_message_by_name(name).frame_id
        return [db.decode_message(frame_id, bytes(m.data)) for m in heard if m.arbitration_id == frame_id]

    try:
        assert send(p.Cmd.GET_CONTROL_MODE)["GET_CONTROL_MODE_mode"] == "IDLE"
        send(p.Cmd.SET_CONTROL_MODE, mode="POSITION")
        assert broadcasts("STATUS_B6", state["heard"])[-1]["mode0"] == "POSITION"  # STATUS on change
        assert send(p.Cmd.GET_CONTROL_MODE)["GET_CONTROL_MODE_mode"] == "POSITION"
        send(p.Cmd.SET_MIN_POSITION, ticks=-50)
        send(p.Cmd.SET_MAX_POSITION, ticks=50)
        assert card.limits(0) == (-50, 50)
        send(p.Cmd.POSITION_MOVE, target=400, speed=100)  # ticks, ticks/s: clamped to the 50-tick limit
        # 50 ticks at 100 ticks/s: a 0.5 s minimum-jerk move, halfway at 0.25 s
        assert broadcasts("POSITION_B6", run(0.25))[-1]["ticks0"] == pytest.approx(25, abs=3)
        assert send(p.Cmd.MOTION_DONE)["MOTION_DONE_done"] == 0
        assert broadcasts("POSITION_B6", run(0.5))[-1]["ticks0"] == 50
        assert send(p.Cmd.MOTION_DONE)["MOTION_DONE_done"] == 1
        assert send(p.Cmd.GET_ENCODER_POSITION)["GET_ENCODER_POSITION_ticks"] == 50
        send(p.Cmd.POSITION_MOVE, target=-50, speed=100)
        run(0.2)
        send(p.Cmd.STOP_TRAJECTORY)
        stopped = card.position(0)
        run(0.5)
        assert card.position(0) == pytest.approx(stopped, abs=0.01)
        assert -50 / 11.375 < stopped < 50 / 11.375

        send(p.Cmd.SET_CONTROL_MODE, 1, mode="VELOCITY")
        send(p.Cmd.VELOCITY_MOVE, 1, vel=100, acc=0)  # ticks/s
        run(0.5)
        assert send(p.Cmd.GET_ENCODER_POSITION, 1)["GET_ENCODER_POSITION_ticks"] == pytest.approx(50, abs=2)
        assert send(p.Cmd.GET_ENCODER_POSITION, 1)["GET_ENCODER_POSITION_speed"] == 100

        status = send(p.Cmd.GET_ERROR_STATUS, 1)
        assert (status["GET_ERROR_STATUS_mode"], status["GET_ERROR_STATUS_rx_errors"]) == ("VELOCITY", 0)
        version = send(p.Cmd.GET_FIRMWARE_VERSION)
        assert (version["GET_FIRMWARE_VERSION_board_type"], version["GET_FIRMWARE_VERSION_proto_major"]) == (
            p.BoardType.MC4,
            p.PROTOCOL_VERSION[0],
        )
        mark = len(state["heard"])
        send(p.Cmd.SET_BCAST_POLICY, mask=p.policy_bit(p.Periodic.STATUS))
        run(0.1)
        assert {p.parse_id(m.arbitration_id)[::2] for m in state["heard"][mark:]} == {
            (p.MsgClass.PERIODIC_MC, p.Periodic.STATUS)
        }
        assert set(sent) == set(p.COMMANDS)
        # Every command shorter than 7 bytes came padded and was counted so; none was malformed.
        assert card.padded == sum(p.COMMANDS[c].request.length < 7 for c in sent) > 0
        assert (card.rx_errors, card.errors, card.ignored) == (0, {}, {})

        # Nonzero padding is still a malformed frame: ignored, counted, and STATUS (as cantools decodes it) says so.
        frame = bytearray(
            db.encode_message("MC_CMD_B6", {"CMD": "SET_CONTROL_MODE", "JOINT": 1, "SET_CONTROL_MODE_mode": "IDLE"})
        )
        frame[-1] = 1
        host.send(can.Message(arbitration_id=0x006, data=frame, is_extended_id=False))
        run(0.001)
        assert broadcasts("STATUS_B6", state["heard"])[-1]["rx_errors"] == 1
        assert card.errors == {"bad_padding": 1} and card.axes[1].mode == p.ControlMode.VELOCITY
    finally:
        card_bus.shutdown()
        host.shutdown()


def cli_values(line: str) -> tuple[str, dict[str, tuple[str, str | None]]]:
    """(message, {signal: (value, unit)}) of one `cantools decode --single-line` line; ("", {}) if it is an error."""
    found = re.search(r" :: (\w+)\((.*)\)$", line)
    if found is None:
        return "", {}
    pairs = (item.split(": ") for item in found[2].split(", ")) if found[2] else ()
    return found[1], {name: (*value.split(" ", 1), None)[:2] for name, value in pairs}


@pytest.mark.slow
def test_cantools_decode_command_line_reads_a_host_session_log(db, host_session, tmp_path):
    """The cantools command line on a candump log (python-can's writer) of a host session: with --no-strict,
    every frame, short polling frames included, decodes to protocol.py's values in the DBC's units; strict, every
    frame of its message's length does, and only shorter polling frames say "Wrong data size" (DBC has one length
    per message: docs/interfaces.md)."""
    log = tmp_path / "session.log"
    with can.CanutilsLogWriter(str(log), channel="can0") as writer:
        for msg in host_session:
            writer.on_message_received(msg)

    def cantools_decode(*options: str) -> list[str]:
        cmd = [sys.executable, "-m", "cantools", "decode", "--single-line", *options, str(DBC)]
        with log.open() as stdin:
            out = subprocess.run(cmd, stdin=stdin, capture_output=True, text=True, check=True, timeout=WAIT)
        assert out.stderr == ""
        lines = out.stdout.splitlines()
        assert len(lines) == len(host_session)
        return lines

    short, lines = 0, cantools_decode("--no-strict")
    for line, strict_line, msg in zip(lines, cantools_decode(), host_session, strict=True):
        name, got = cli_values(line)
        message = db.get_message_by_frame_id(msg.arbitration_id)
        assert name == message.name, line
        want = ours(msg)
        assert got.keys() == want.keys(), line
        for signal, (value, unit) in got.items():
            sig = message.get_signal_by_name(signal)
            number = next((k for k, v in sig.choices.items() if str(v) == value), None) if sig.choices else None
            assert (float(value) if number is None else number) == want[signal], line
            assert unit == sig.unit, line
        if len(msg.data) == message.length:
            assert strict_line == line
        else:
            assert p.parse_id(msg.arbitration_id)[0] == p.MsgClass.POLLING_MC
            assert strict_line.endswith(f":: Wrong data size: {len(msg.data)} instead of 7 bytes"), strict_line
            short += 1
    assert short and any("POSITION_MOVE_speed" in line for line in lines)


def stubbed_monitor(cls: type[monitor.Monitor]) -> monitor.Monitor:
    """A monitor of class `cls` on the DBC, its curses screen and bus stubbed out."""
    parser = argparse.ArgumentParser()
    monitor.add_subparser(parser.add_subparsers())
    args = parser.parse_args(["monitor", "-i", "virtual", "-c", "unused", str(DBC)])
    screen = mock.MagicMock()
    screen.getmaxyx.return_value = (40, 120)
    with (
        mock.patch("curses.use_default_colors"),
        mock.patch("curses.curs_set"),
        mock.patch("curses.init_pair"),
        mock.patch("can.cli.create_bus_from_namespace"),
        mock.patch("can.Notifier"),
    ):
        return cls(screen, args)


def test_cantools_monitor_decodes_every_frame_of_its_dbc_length(host_session):
    """cantools monitor's own decoding (its curses screen and bus stubbed out) of the host session."""
    mon = stubbed_monitor(monitor.Monitor)
    db = cantools.database.load_file(str(DBC))
    full = [m for m in host_session if len(m.data) == db.get_message_by_frame_id(m.arbitration_id).length]
    # Every broadcast and bootloader frame, and the polling frames as long as their message (7 bytes).
    kinds = {p.parse_id(m.arbitration_id)[::2] for m in full}
    assert {(0, 2), (0, 0), (1, 1), (1, 3), (7, 0), (7, 15)} <= kinds
    results = {mon.try_update_message(m) for m in full}
    assert results == {monitor.MessageFormattingResult.Ok}


def monitor_name(msg: can.Message) -> str:
    """The line protocol.py's decoding says the monitor should show this frame under."""
    cls, src, low = p.parse_id(msg.arbitration_id)
    if cls == p.MsgClass.PERIODIC_MC:
        return f"{p.Periodic(low).name}_B{src}"
    if cls == p.MsgClass.BOOTLOADER:
        return "BOOT_DISCOVER" if low == p.BROADCAST else f"BOOT_REPLY_B{src}"
    if low == p.HOST:
        return f"MC_REPLY_B{src} :: CMD={p.decode_reply(msg).cmd.name}"
    return f"MC_CMD_B{low} :: CMD={p.decode_request(msg).cmd.name}"


def test_drivers_monitor_decodes_and_names_every_frame_of_a_session(host_session):
    """python -m drivers.can.monitor's decoding, through its queue as on a bus, of every frame of the session."""
    mon = stubbed_monitor(Monitor)
    short = [m for m in host_session if len(m.data) < 7 and p.parse_id(m.arbitration_id)[0] == p.MsgClass.POLLING_MC]
    assert short, "the session has polling frames shorter than their message"
    for msg in host_session:
        mon.on_message_received(msg)
    assert mon.update_messages()
    assert (mon._received, mon._discarded, mon._errors) == (len(host_session), 0, 0)
    assert mon._messages_with_error == set()
    assert set(mon._formatted_messages) == {monitor_name(m) for m in host_session}
    lines = [line for m in mon._formatted_messages.values() for line in m]
    assert "GET_ENCODER_POSITION_ticks" in "\n".join(lines) and "undecoded" not in "\n".join(lines)


def test_drivers_monitor_flags_frames_of_another_length():
    mon = stubbed_monitor(Monitor)
    move = p.encode_request(2, p.Cmd.POSITION_MOVE, 0, target=100, speed=10)
    mode = p.encode_request(2, p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.POSITION)
    bad = [bytes(move.data)[:6], bytes(move.data) + b"\0", bytes(mode.data).ljust(6, b"\0"), b""]
    bad.append(bytes(mode.data).ljust(7, b"\1"))  # padded, but not with zeros
    for data in bad:
        msg = can.Message(arbitration_id=move.arbitration_id, data=data, is_extended_id=False)
        assert mon.try_update_message(msg) == monitor.MessageFormattingResult.DecodeError, data
    padded = can.Message(
        arbitration_id=mode.arbitration_id, data=bytes(mode.data).ljust(7, b"\0"), is_extended_id=False
    )
    for msg in (mode, padded):  # a command at its length, or zero-padded to the message's as cantools encodes it
        assert mon.try_update_message(msg) == monitor.MessageFormattingResult.Ok


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_drivers_monitor_under_tmux_shows_a_zenoh_session_with_no_errors(host_session):
    """The command itself, in a terminal, watching the session's frames sent on a zenoh bus."""
    channel = free_zenoh_channel("mon")
    tmux = ["tmux", "-f", "/dev/null", "-L", f"confsm-{uuid.uuid4().hex[:8]}"]
    cmd = f"{sys.executable} -m drivers.can.monitor --single-line -i zenoh -c {channel} {DBC}; sleep {WAIT}"
    env = {k: v for k, v in os.environ.items() if k not in ("LINES", "COLUMNS")}  # curses would take them
    subprocess.run([*tmux, "new-session", "-d", "-x", "200", "-y", "80", "-c", str(ROOT), cmd], check=True, env=env)

    def screen() -> str:
        return subprocess.run([*tmux, "capture-pane", "-p"], capture_output=True, text=True, check=True).stdout

    def wait_for(text: str) -> str:
        deadline = time.monotonic() + WAIT
        while text not in (shown := screen()):
            assert time.monotonic() < deadline, f"no {text!r} on the monitor's screen:\n{shown}"
            time.sleep(0.2)
        return shown

    try:
        with can.Bus(interface="zenoh", channel=channel) as bus:
            probe = p.encode_discovery()  # until the monitor has started and its subscription is routed
            deadline = time.monotonic() + 2 * WAIT
            while "BOOT_DISCOVER(" not in (shown := screen()):
                assert time.monotonic() < deadline, f"the monitor shows no probe:\n{shown}"
                bus.send(probe)
                time.sleep(0.2)
            for msg in host_session:
                bus.send(msg)
            # frames of one sender arrive in order: once the last one shows, every one was decoded
            bus.send(p.encode_discovery_reply(p.BoardInfo(14, p.BoardType.MC4, 1, 2, 3)))
            shown = wait_for("BOOT_REPLY_B14(")
    finally:
        subprocess.run([*tmux, "kill-server"], check=False)
    assert "Discarded: 0, Errors: 0" in shown, shown
    received = int(shown.split("Received: ")[1].split(",")[0])
    assert received >= len(host_session) + 2, shown
    missing = {name for name in map(monitor_name, host_session) if f"  {name}(" not in shown}
    assert missing == set(), shown
