"""The shipped DBC is generated from protocol.py and cantools decodes every frame the code emits alike."""

import runpy
from pathlib import Path

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_can_protocol import layout_values

from drivers.can import protocol as p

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
