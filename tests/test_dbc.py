"""The shipped DBC is generated from protocol.py and cantools decodes every frame the code emits alike."""

import runpy
from pathlib import Path

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_can_protocol import layout_values

from drivers.can import protocol as p
from drivers.can.backend import IdealJoint
from drivers.can.card import MotorCard
from drivers.can.config import JointConfig

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "drivers" / "can" / "icub_mc.dbc"


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))


def test_dbc_on_disk_is_what_the_tool_generates():
    gen = runpy.run_path(str(ROOT / "tools" / "gen_dbc.py"))
    assert DBC.read_text() == gen["dbc_text"](), "run: python tools/gen_dbc.py"


def decode(db, msg):
    return db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False, allow_truncated=True)


def test_every_board_has_every_message(db):
    ids = {m.frame_id for m in db.messages}
    for b in p.BOARD_ADDRESSES:
        assert p.make_id(p.MsgClass.POLLING_MC, p.HOST, b) in ids
        assert p.make_id(p.MsgClass.POLLING_MC, b, p.HOST) in ids
        assert p.make_id(p.MsgClass.PERIODIC_MC, b, p.Periodic.POSITION) in ids
        assert p.make_id(p.MsgClass.PERIODIC_MC, b, p.Periodic.STATUS) in ids
        assert p.make_id(p.MsgClass.BOOTLOADER, b, p.HOST) in ids


@given(st.data())
def test_cantools_decodes_commands_and_replies_like_the_code(db, data):
    cmd = data.draw(st.sampled_from(list(p.COMMANDS)))
    board = data.draw(st.sampled_from(list(p.BOARD_ADDRESSES)))
    joint = data.draw(st.integers(0, 1))
    spec = p.COMMANDS[cmd]
    for reply, layout in ((False, spec.request), (True, spec.reply)):
        if layout is None:
            continue
        values = data.draw(layout_values(layout))
        if reply:
            msg = p.encode_reply(board, cmd, joint, **values)
            ours = p.decode_reply(msg)
        else:
            msg = p.encode_request(board, cmd, joint, **values)
            ours = p.decode_request(msg)
        theirs = decode(db, msg)
        assert theirs.pop("CMD") == ours.cmd and theirs.pop("JOINT") == ours.joint
        assert theirs == {f"{cmd.name}_{k}": v for k, v in ours.values.items()}


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.PERIODIC[p.Periodic.POSITION]))
def test_cantools_decodes_position(db, board, values):
    msg = p.encode_position(board, values["ticks0"], values["ticks1"])
    _, t0, t1 = p.decode_position(msg)
    assert decode(db, msg) == {"ticks0": t0, "ticks1": t1}


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.PERIODIC[p.Periodic.STATUS]))
def test_cantools_decodes_status(db, board, values):
    msg = p.encode_status(board, p.Status(**values))
    _, status = p.decode_status(msg)
    assert decode(db, msg) == {n: getattr(status, n) for n in p.STATUS_FIELDS}


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.DISCOVERY_REPLY))
def test_cantools_decodes_discovery(db, board, values):
    assert decode(db, p.encode_discovery()) == {"BL_CMD": p.BOOTLOADER_DISCOVER}
    msg = p.encode_discovery_reply(p.BoardInfo(board, **values))
    info = p.decode_discovery_reply(msg)
    assert decode(db, msg) == {"BL_CMD": p.BOOTLOADER_DISCOVER, **{n: getattr(info, n) for n in values}}


def test_cantools_names_commands_and_modes(db):
    msg = p.encode_request(2, p.Cmd.SET_CONTROL_MODE, 1, mode=p.ControlMode.POSITION)
    got = db.decode_message(msg.arbitration_id, bytes(msg.data), allow_truncated=True)
    assert str(got["CMD"]) == "SET_CONTROL_MODE" and str(got["SET_CONTROL_MODE_mode"]) == "POSITION"


def ours(msg):
    """The code's own decoding of any frame, as cantools names the signals."""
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
    return {"CMD": rep.cmd, "JOINT": rep.joint, **{f"{rep.cmd.name}_{k}": v for k, v in rep.values.items()}}


def test_cantools_decodes_a_card_session_like_the_code(db):
    """Every frame a host and a card exchange in a session that uses every command."""
    joints = [JointConfig("a", 6, 0, min=-10, max=10), JointConfig("b", 6, 1, ticks_per_deg=-50.0)]
    card = MotorCard(6, joints, {0: IdealJoint(), 1: IdealJoint()})
    requests = [p.encode_request(6, p.Cmd.SET_CONTROL_MODE, ch, mode=p.ControlMode.POSITION) for ch in (0, 1)]
    requests += [p.encode_request(6, p.Cmd.POSITION_MOVE, ch, target=-400, speed=30) for ch in (0, 1)]
    requests += [p.encode_request(6, cmd, ch) for cmd, s in p.COMMANDS.items() if s.reply for ch in (0, 1)]
    requests += [
        p.encode_request(6, p.Cmd.STOP_TRAJECTORY, 1),
        p.encode_request(6, p.Cmd.SET_MIN_POSITION, 0, ticks=-50),
        p.encode_request(6, p.Cmd.SET_MAX_POSITION, 0, ticks=50),
        p.encode_request(6, p.Cmd.SET_CONTROL_MODE, 0, mode=p.ControlMode.VELOCITY),
        p.encode_request(6, p.Cmd.VELOCITY_MOVE, 0, vel=-20, acc=5),
        p.encode_request(6, p.Cmd.SET_BCAST_POLICY, 0, mask=p.DEFAULT_BCAST_POLICY),
        p.encode_discovery(),
    ]
    frames = list(requests)
    for k, req in enumerate(requests):
        frames += card.handle(req, k * 0.01)
        for n in range(10):
            frames += card.tick(k * 0.01 + n * 0.001)
    kinds = {p.parse_id(m.arbitration_id)[::2] for m in frames}
    assert {(0, 6), (0, 0), (1, 1), (1, 3), (7, 0), (7, 15)} <= kinds
    for msg in frames:
        assert decode(db, msg) == ours(msg), msg
