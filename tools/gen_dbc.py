"""Write drivers/can/icub_mc.dbc from the layout table in drivers/can/protocol.py.

    python tools/gen_dbc.py            # (re)write the DBC
    python tools/gen_dbc.py --check    # exit 1 if the file on disk is out of date

The DBC is built with cantools' database API (`Database`, `Message`, `Signal`) and written
by `Database.as_dbc_string()`, so cantools reads back exactly what was generated.

Messages (board b = 1..14, node B<b>; the host is node HOST):
- MC_CMD_B<b> (host -> board) and MC_REPLY_B<b> (board -> host): the polling commands and
  their replies, multiplexed on CMD = data[0] bits 0-6 (value table: the command names);
  JOINT = bit 7; the fields of a command are signals <COMMAND>_<field>.
- POSITION_B<b>, STATUS_B<b>: the periodic broadcasts.
- BOOT_DISCOVER (host -> all), BOOT_REPLY_B<b>: bootloader discovery.

Units. Positions are encoder ticks; speeds are ticks/s, VELOCITY_MOVE acc ticks/s^2, each
at scale protocol.SPEED_UNIT (one count is 10 ticks/s), so cantools encodes and decodes physical
values. Degrees are ticks / the joint's `ticks_per_deg` (a robot config's
can.parts.<part>.joints[].ticks_per_deg), which differs per joint: the signals' comments say so.

Lengths. Broadcasts and bootloader frames have one layout each: their messages have its
length, and cantools encodes and decodes them strictly. A polling ID carries every command
to (or from) one board, 1 to 7 bytes long, but a DBC message has one length: DBC has no
per-multiplexer length and cantools decodes every branch at the message's length (cantools
issue #401). The polling messages get their longest command's length, 7
(protocol.COMMAND_LENGTH), and each command's own length (where its last signal ends) is the
message's string attribute `CommandLengths` ("GET_CONTROL_MODE=1 MOTION_DONE=1 ...").
- Encoding: cantools encodes every command at 7 bytes, zero-padded, and a board takes a
  zero-padded command as the short one (counted in `MotorCard.padded`): what cantools
  encodes needs no cutting.
- Decoding: the host sends commands at their own length (a real board may hold a command to
  it) and boards reply at theirs, so a log holds polling frames shorter than 7 bytes. Strict
  cantools (`cantools decode`, `decode_message`) says "Wrong data size" for them; no DBC can
  avoid that (a polling message as long as its shortest command could not hold the others'
  signals). `cantools decode --no-strict` (`allow_truncated=True` in the API) decodes every
  frame of a session; `python -m drivers.can.monitor` is `cantools monitor` holding every
  frame to its command's length (`drivers.can.monitor.frame_length`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcSpecifics
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.conversion import BaseConversion

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.can import protocol as p  # noqa: E402

DBC_PATH = ROOT / "drivers" / "can" / "icub_mc.dbc"
MODES = {int(m): m.name for m in p.ControlMode}
# Fields that carry a control mode get the mode names as a value table.
MODE_FIELDS = {"mode", "mode0", "mode1"}
TICKS_COMMENT = (
    "Encoder ticks. Degrees = ticks / ticks_per_deg of the joint (robot config "
    "can.parts.<part>.joints[].ticks_per_deg, sign included; 11.375 = 4096/360 by default)."
)
SPEED_COMMENT = (
    f"One count is {p.SPEED_UNIT:g} {{unit}}. Degrees{{per}} = {{unit}} / ticks_per_deg of the joint "
    "(robot config can.parts.<part>.joints[].ticks_per_deg)."
)
# Each polling command's length in bytes, as a message attribute: a DBC message has one length.
LENGTHS = DbcAttributeDefinition("CommandLengths", default_value="", kind="BO_", type_name="STRING")


def _signal(
    name: str,
    start: int,
    bits: int,
    signed: bool,
    receivers: list[str],
    choices: dict[int, str] | None = None,
    mux: int | None = None,
    is_multiplexer: bool = False,
    field: str = "",
) -> Signal:
    """A little-endian integer signal at bit `start`, in branch `mux` of CMD if given, with the unit and scale
    protocol.FIELD_UNITS gives its `field`."""
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)
    unit, scale = p.FIELD_UNITS.get(field, (None, 1))
    per = unit[len("ticks") :] if unit else ""  # /s, /s^2
    comment = TICKS_COMMENT if unit == "ticks" else SPEED_COMMENT.format(unit=unit, per=per) if per else None
    return Signal(
        name,
        start=start,
        length=bits,
        is_signed=signed,
        conversion=BaseConversion.factory(scale=scale, choices=choices) if choices or scale != 1 else None,
        minimum=lo * scale,
        maximum=hi * scale,
        unit=unit,
        comment=comment,
        receivers=receivers,
        is_multiplexer=is_multiplexer,
        multiplexer_ids=None if mux is None else [mux],
        multiplexer_signal=None if mux is None else "CMD",
    )


def _layout_signals(layout: p.Layout, receivers: list[str], prefix: str = "", mux: int | None = None) -> list[Signal]:
    return [
        _signal(
            prefix + field,
            8 * start,
            8 * size,
            signed,
            receivers,
            MODES if field in MODE_FIELDS else None,
            mux,
            field=field,
        )
        for field, start, size, signed in layout.signals()
    ]


def _message(
    frame_id: int,
    name: str,
    length: int,
    signals: list[Signal],
    sender: str,
    comment: str | None = None,
    dbc: DbcSpecifics | None = None,
) -> Message:
    # Keep the signals in protocol order (cantools would sort them by start bit).
    return Message(
        frame_id, name, length, signals, senders=[sender], comment=comment, dbc_specifics=dbc, sort_signals=None
    )


def _polling_message(board: int, replies: bool) -> Message:
    node = f"B{board}"
    sender, receiver = (node, "HOST") if replies else ("HOST", node)
    layouts = {cmd: layout for cmd, spec in p.COMMANDS.items() if (layout := spec.reply if replies else spec.request)}
    signals = [
        _signal("CMD", 0, 7, False, [receiver], {int(c): c.name for c in layouts}, is_multiplexer=True),
        _signal("JOINT", 7, 1, False, [receiver]),
    ]
    for cmd, layout in layouts.items():
        signals += _layout_signals(layout, [receiver], f"{cmd.name}_", int(cmd))
    lengths = " ".join(f"{cmd.name}={layout.length}" for cmd, layout in layouts.items())
    length = max(layout.length for layout in layouts.values())
    if replies:
        comment = (
            "Polling replies: a frame is as long as its command (attribute CommandLengths), not as this message: "
            "cantools decode --no-strict or python -m drivers.can.monitor decodes every length."
        )
    else:
        comment = (
            "Polling commands: the host sends a frame as long as its command (attribute CommandLengths); a board "
            f"also takes one zero-padded to {length} bytes, as cantools encodes it. cantools decode --no-strict "
            "or python -m drivers.can.monitor decodes every length."
        )
    return _message(
        p.make_id(p.MsgClass.POLLING_MC, board if replies else p.HOST, p.HOST if replies else board),
        f"MC_{'REPLY' if replies else 'CMD'}_{node}",
        length,
        signals,
        sender,
        comment,
        DbcSpecifics(attributes={LENGTHS.name: DbcAttribute(lengths, LENGTHS)}),
    )


def _fixed_message(
    frame_id: int, name: str, layout: p.Layout, sender: str, receivers: list[str], comment: str | None = None
) -> Message:
    signals = _layout_signals(layout, receivers)
    if layout.offset:  # bootloader frames lead with the bootloader command byte
        signals.insert(0, _signal("BL_CMD", 0, 8, False, receivers, {p.BOOTLOADER_DISCOVER: "DISCOVERY"}))
    return _message(frame_id, name, layout.length, signals, sender, comment)


def database() -> Database:
    """The DBC's content, straight from protocol.py."""
    boards = [f"B{b}" for b in p.BOARD_ADDRESSES]
    messages = []
    for b, node in zip(p.BOARD_ADDRESSES, boards, strict=True):
        messages += [_polling_message(b, replies=False), _polling_message(b, replies=True)]
        for msg_type, layout in p.PERIODIC.items():
            frame_id = p.make_id(p.MsgClass.PERIODIC_MC, b, msg_type)
            messages.append(_fixed_message(frame_id, f"{msg_type.name}_{node}", layout, node, ["HOST"]))
        boot_id = p.make_id(p.MsgClass.BOOTLOADER, b, p.HOST)
        messages.append(_fixed_message(boot_id, f"BOOT_REPLY_{node}", p.DISCOVERY_REPLY, node, ["HOST"]))
    discover_id = p.make_id(p.MsgClass.BOOTLOADER, p.HOST, p.BROADCAST)
    comment = "Bootloader discovery: every board answers BOOT_REPLY."
    messages.append(_fixed_message(discover_id, "BOOT_DISCOVER", p.Layout(()), "HOST", boards, comment))
    host = Node("HOST", comment="Generated by tools/gen_dbc.py from drivers/can/protocol.py; do not edit.")
    dbc = DbcSpecifics(attribute_definitions={LENGTHS.name: LENGTHS})
    return Database(messages=messages, nodes=[host] + [Node(n) for n in boards], dbc_specifics=dbc)


def dbc_text() -> str:
    # cantools writes CRLF; the repository keeps text files LF.
    return database().as_dbc_string(sort_signals=None).replace("\r\n", "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the DBC on disk differs")
    ap.add_argument("--out", type=Path, default=DBC_PATH)
    args = ap.parse_args()
    text = dbc_text()
    if args.check:
        same = args.out.exists() and args.out.read_text() == text
        print(f"{args.out}: {'up to date' if same else 'OUT OF DATE (run tools/gen_dbc.py)'}")
        return 0 if same else 1
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
