"""The iCub motor-control CAN protocol: every ID, code and byte layout, and nothing else.

Facts from the public robotology sources (see `notes/icub-can-protocol.md`):
11-bit IDs `class << 8 | src << 4 | dst_or_type`, host address 0, boards 1..14,
0xF = broadcast, two joints per board, little-endian payloads. Polling motor-control
frames carry `data[0] = (joint & 1) << 7 | cmd` and a board answers by swapping source and
destination and echoing `data[0]`.

The byte layouts live in one table (`COMMANDS`, `PERIODIC`, `DISCOVERY_REPLY`): the
encoders, the decoders and `tools/gen_dbc.py` (which writes `icub_mc.dbc`) all read it,
so the DBC cannot drift from the code. Frames are exactly as long as their layout:
a frame of another length is malformed, with one exception: a board takes a polling command
padded with zeros to `COMMAND_LENGTH` (the DBC message's length: what cantools encodes), as many
real ECUs do, and counts it as padded; nonzero padding is malformed.

Where the notes leave a layout open (GET_ERROR_STATUS, GET_FIRMWARE_VERSION replies,
the board type code, VELOCITY_MOVE units) this module fixes one and says so below.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import can

HOST = 0
BROADCAST = 0xF
MAX_ID = 0x7FF  # 11-bit identifiers
BOARD_ADDRESSES = range(1, 15)
JOINT_BIT = 0x80
CMD_MASK = 0x7F
BOOTLOADER_DISCOVER = 0xFF
PROTOCOL_VERSION = (1, 0)  # of this emulation, reported by GET_FIRMWARE_VERSION
POSITION_PERIOD = 0.005  # s between a board's POSITION broadcasts


class ProtocolError(ValueError):
    """A frame that does not fit the protocol; `kind` names why (used as an error-counter key)."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(message)


class MsgClass(IntEnum):
    POLLING_MC = 0
    PERIODIC_MC = 1
    POLLING_ANALOG = 2
    PERIODIC_ANALOG = 3
    PERIODIC_SKIN = 4
    PERIODIC_INERTIAL = 5
    BOOTLOADER = 7


# Classes whose low ID nibble is a destination address (the others carry a message type there).
POLLING_CLASSES = frozenset({MsgClass.POLLING_MC, MsgClass.POLLING_ANALOG, MsgClass.BOOTLOADER})


class Cmd(IntEnum):
    """Polling motor-control commands (the low 7 bits of data[0])."""

    GET_CONTROL_MODE = 7
    MOTION_DONE = 8
    SET_CONTROL_MODE = 9
    GET_ENCODER_POSITION = 20
    POSITION_MOVE = 27
    VELOCITY_MOVE = 28
    STOP_TRAJECTORY = 46
    GET_ERROR_STATUS = 60
    SET_MIN_POSITION = 64
    SET_MAX_POSITION = 66
    SET_BCAST_POLICY = 73
    GET_FIRMWARE_VERSION = 91


# Old run/idle/PWM-enable codes, reused by newer firmware: never valid here.
DEPRECATED_CODES = frozenset({1, 2, 5, 6})


class Periodic(IntEnum):
    """Periodic motor-control message types (the low ID nibble of class 1)."""

    POSITION = 1
    STATUS = 3
    VELOCITY = 7


class ControlMode(IntEnum):
    IDLE = 0x00
    POSITION = 0x01
    VELOCITY = 0x02
    TORQUE = 0x03
    DIRECT = 0x08
    FORCE_IDLE = 0x09
    HW_FAULT = 0xA0
    NOT_CONFIGURED = 0xB0
    CONFIGURED = 0xB1


class Fault(IntFlag):
    """Per-axis fault bits (STATUS d0 / d2)."""

    UNDERVOLTAGE = 0x01
    OVERLOAD = 0x02
    EXTERNAL = 0x04
    OVERCURRENT = 0x08
    HALL = 0x10
    ABSOLUTE_ENCODER = 0x20
    OPTICAL_ENCODER = 0x40
    OVERTRAVEL = 0x80  # this emulation's firmware: the measured position left the limits by more than a margin


class CanStatus(IntFlag):
    """Board CAN-controller status bits (STATUS d4)."""

    TX_OVERFLOW = 0x01
    BUS_OFF = 0x02
    TX_ERROR = 0x04
    RX_ERROR = 0x08
    TX_OVERRUN = 0x10
    RX_WARNING = 0x20
    RX_OVERRUN = 0x40


class BoardType(IntEnum):
    """Board type byte in discovery and firmware replies (this emulation only emulates MC4)."""

    MC4 = 0x03


def limit_ticks(min_deg: float, max_deg: float, ticks_per_deg: float) -> tuple[int, int]:
    """SET_MIN_POSITION and SET_MAX_POSITION ticks for a joint's limits in degrees: rounded inwards, so the
    board's limits never exceed the configured ones (a reversed encoder swaps the ends)."""
    a, b = min_deg * ticks_per_deg, max_deg * ticks_per_deg
    return math.ceil(min(a, b)), math.floor(max(a, b))


def policy_bit(msg_type: Periodic) -> int:
    """The SET_BCAST_POLICY mask bit enabling one periodic message type."""
    return 1 << (msg_type - 1)


DEFAULT_BCAST_POLICY = policy_bit(Periodic.POSITION) | policy_bit(Periodic.STATUS)


# ---------------------------------------------------------------- layouts


@dataclass(frozen=True)
class Layout:
    """Named little-endian fields (struct codes b B h H i I) following an optional leading byte.

    `offset` is where the fields start: 1 after the data[0] of polling and bootloader
    frames, 0 for periodic frames.
    """

    fields: tuple[tuple[str, str], ...]
    offset: int = 1

    def __post_init__(self):
        object.__setattr__(self, "_struct", struct.Struct("<" + "".join(c for _, c in self.fields)))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)

    @property
    def length(self) -> int:
        return self.offset + self._struct.size

    def signals(self) -> list[tuple[str, int, int, bool]]:
        """(name, start byte, size in bytes, signed) per field: what a DBC signal needs."""
        out, pos = [], self.offset
        for name, code in self.fields:
            size = struct.calcsize("<" + code)
            out.append((name, pos, size, code.islower()))
            pos += size
        return out

    def pack(self, head: bytes, values: dict[str, int]) -> bytes:
        if set(values) != set(self.names):
            raise ProtocolError("bad_fields", f"fields {sorted(values)}, layout wants {list(self.names)}")
        try:
            return head + self._struct.pack(*(int(values[n]) for n in self.names))
        except struct.error as e:
            raise ProtocolError("bad_value", f"{values}: {e}") from None

    def unpack(self, data: bytes | bytearray) -> dict[str, int]:
        if len(data) != self.length:
            raise ProtocolError("bad_length", f"{len(data)} bytes, layout wants {self.length}")
        return dict(zip(self.names, self._struct.unpack_from(data, self.offset), strict=True))


@dataclass(frozen=True)
class CommandLayout:
    request: Layout
    reply: Layout | None  # None: the command has no reply


_NONE = Layout(())

# Speeds are ticks/s / SPEED_UNIT (POSITION_MOVE speed, GET_ENCODER_POSITION speed, VELOCITY_MOVE vel);
# VELOCITY_MOVE acc is ticks/s^2 / SPEED_UNIT (0: step to the new velocity). See `speed_field`.
# GET_ERROR_STATUS replies for the addressed axis; GET_FIRMWARE_VERSION mirrors discovery plus
# the protocol version. These two reply layouts are this emulation's choice.
COMMANDS: dict[Cmd, CommandLayout] = {
    Cmd.GET_CONTROL_MODE: CommandLayout(_NONE, Layout((("mode", "B"),))),
    Cmd.MOTION_DONE: CommandLayout(_NONE, Layout((("done", "h"),))),
    Cmd.SET_CONTROL_MODE: CommandLayout(Layout((("mode", "B"),)), None),
    Cmd.GET_ENCODER_POSITION: CommandLayout(_NONE, Layout((("ticks", "i"), ("speed", "h")))),
    Cmd.POSITION_MOVE: CommandLayout(Layout((("target", "i"), ("speed", "h"))), None),
    Cmd.VELOCITY_MOVE: CommandLayout(Layout((("vel", "h"), ("acc", "h"))), None),
    Cmd.STOP_TRAJECTORY: CommandLayout(_NONE, None),
    Cmd.GET_ERROR_STATUS: CommandLayout(
        _NONE,
        Layout(
            (
                ("faults", "B"),
                ("mode", "B"),
                ("can_status", "B"),
                ("board_status", "B"),
                ("tx_errors", "B"),
                ("rx_errors", "B"),
            )
        ),
    ),
    Cmd.SET_MIN_POSITION: CommandLayout(Layout((("ticks", "i"),)), None),
    Cmd.SET_MAX_POSITION: CommandLayout(Layout((("ticks", "i"),)), None),
    Cmd.SET_BCAST_POLICY: CommandLayout(Layout((("mask", "I"),)), None),
    Cmd.GET_FIRMWARE_VERSION: CommandLayout(
        _NONE,
        Layout(
            (
                ("board_type", "B"),
                ("fw_major", "B"),
                ("fw_minor", "B"),
                ("build", "B"),
                ("proto_major", "B"),
                ("proto_minor", "B"),
            )
        ),
    ),
}

# The longest command's length, the DBC's MC_CMD length: a board also takes a shorter command zero-padded to it.
COMMAND_LENGTH = max(spec.request.length for spec in COMMANDS.values())

SPEED_UNIT = 10.0  # ticks/s per count of a speed field (ticks/s^2 per count of VELOCITY_MOVE acc)
_FIELD16 = (-(2**15), 2**15 - 1)

# Physical unit and scale (unit per count) of the fields that have one, by field name: the DBC's units.
# Positions are encoder ticks; degrees are ticks / the joint's `ticks_per_deg` (robot config), per joint.
FIELD_UNITS: dict[str, tuple[str, float]] = {
    **dict.fromkeys(("target", "ticks", "ticks0", "ticks1"), ("ticks", 1)),
    **dict.fromkeys(("speed", "vel"), ("ticks/s", SPEED_UNIT)),
    "acc": ("ticks/s^2", SPEED_UNIT),
    **dict.fromkeys(("tx_errors", "rx_errors"), ("frames", 1)),
}


def speed_ticks(field: int) -> float:
    """Ticks/s of a speed field's value (ticks/s^2 for VELOCITY_MOVE acc)."""
    return field * SPEED_UNIT


def speed_field(ticks_per_s: float) -> int:
    """The POSITION_MOVE speed field of a move at `ticks_per_s` (its magnitude): at least 1 (0 asks for the
    board's reference speed), at most the 16-bit field's maximum."""
    return min(max(1, round(abs(ticks_per_s) / SPEED_UNIT)), _FIELD16[1])


def velocity_field(ticks_per_s: float) -> int:
    """A signed 16-bit speed field of `ticks_per_s`, saturated: VELOCITY_MOVE vel and acc (ticks/s^2),
    the GET_ENCODER_POSITION reply's measured speed."""
    f = round(ticks_per_s / SPEED_UNIT)
    return _FIELD16[0] if f < _FIELD16[0] else _FIELD16[1] if f > _FIELD16[1] else f


STATUS_FIELDS = (
    "faults0",  # axis-0 fault bits
    "mode0",
    "faults1",
    "mode1",
    "can_status",
    "board_status",  # reserved, always 0 in this emulation
    "tx_errors",
    "rx_errors",  # malformed frames received, saturating at 255
)

PERIODIC: dict[Periodic, Layout] = {
    Periodic.POSITION: Layout((("ticks0", "i"), ("ticks1", "i")), offset=0),
    Periodic.STATUS: Layout(tuple((n, "B") for n in STATUS_FIELDS), offset=0),
}

DISCOVERY_REPLY = Layout((("board_type", "B"), ("fw_major", "B"), ("fw_minor", "B"), ("build", "B")))


# ---------------------------------------------------------------- IDs


def make_id(cls: int, src: int, dst: int) -> int:
    """The 11-bit ID; `dst` is the destination for polling classes, the message type otherwise."""
    if not (0 <= cls <= 7 and 0 <= src <= 0xF and 0 <= dst <= 0xF):
        raise ProtocolError("bad_id", f"class {cls}, src {src}, dst {dst} out of range")
    return (cls << 8) | (src << 4) | dst


def parse_id(arbitration_id: int) -> tuple[int, int, int]:
    """(class, source, destination-or-type) of an 11-bit ID."""
    if not 0 <= arbitration_id <= MAX_ID:
        raise ProtocolError("bad_id", f"id {arbitration_id:#x} is not an 11-bit identifier")
    return arbitration_id >> 8, (arbitration_id >> 4) & 0xF, arbitration_id & 0xF


def standard(msg: can.Message) -> bool:
    """Whether a frame has an 11-bit ID this protocol can parse (not extended, not an error frame)."""
    return not (msg.is_extended_id or msg.is_error_frame) and 0 <= msg.arbitration_id <= MAX_ID


def destination(msg: can.Message) -> int | None:
    """The board a frame is addressed to (BROADCAST for all), or None for frames no board receives."""
    if not standard(msg):
        return None
    cls, _, dst = parse_id(msg.arbitration_id)
    return dst if cls in POLLING_CLASSES else None


def board_stamps(frames: Iterable[can.Message]) -> list[float]:
    """The timestamps of the standard frames among `frames` that a board sent (any source but the host), in
    bulk: a host counts every frame it takes from the boards."""
    # standard(m) and parse_id(m.arbitration_id)[1] != HOST, inlined: ~400 frames per robot second pass here
    return [
        m.timestamp
        for m in frames
        if not (m.is_extended_id or m.is_error_frame)
        and 0 <= (aid := m.arbitration_id) <= MAX_ID
        and (aid >> 4) & 0xF != HOST
    ]


def _message(cls: int, src: int, dst: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=make_id(cls, src, dst), data=data, is_extended_id=False)


def _check_frame(msg: can.Message) -> tuple[int, int, int]:
    if msg.is_extended_id:
        raise ProtocolError("extended_id", f"extended id {msg.arbitration_id:#x}")
    if msg.is_remote_frame:
        raise ProtocolError("remote_frame", f"remote frame {msg.arbitration_id:#x}")
    if msg.is_error_frame:
        raise ProtocolError("error_frame", "error frame")
    return parse_id(msg.arbitration_id)


# ---------------------------------------------------------------- polling commands


@dataclass(frozen=True)
class Polling:
    """One decoded polling motor-control frame (request or reply)."""

    src: int
    dst: int
    joint: int  # 0 or 1: the channel on the board
    cmd: Cmd
    values: dict[str, int]
    padded: bool = False  # a command padded with zeros past its layout (see COMMAND_LENGTH)

    @property
    def head(self) -> int:
        """data[0] of the frame (a reply echoes its request's)."""
        return head(self.joint, self.cmd)


def head(joint: int, cmd: Cmd) -> int:
    """data[0] of a polling frame: the board channel in the top bit, the command code below."""
    if joint not in (0, 1):
        raise ProtocolError("bad_joint", f"joint {joint} (boards have channels 0 and 1)")
    return (joint << 7) | cmd


def split_head(byte: int) -> tuple[int, int]:
    """(channel, command code) of a polling frame's data[0]."""
    return byte >> 7, byte & CMD_MASK


def encode_request(dst: int, cmd: Cmd, joint: int = 0, src: int = HOST, **values: int) -> can.Message:
    """A polling command to board `dst`, e.g. `encode_request(3, Cmd.POSITION_MOVE, 1, target=900, speed=50)`."""
    cmd = Cmd(cmd)
    data = COMMANDS[cmd].request.pack(bytes((head(joint, cmd),)), values)
    return _message(MsgClass.POLLING_MC, src, dst, data)


def encode_reply(src: int, cmd: Cmd, joint: int = 0, dst: int = HOST, **values: int) -> can.Message:
    """Board `src`'s answer to a query (source and destination swapped, data[0] echoed)."""
    cmd = Cmd(cmd)
    layout = COMMANDS[cmd].reply
    if layout is None:
        raise ProtocolError("no_reply", f"{cmd.name} has no reply")
    return _message(MsgClass.POLLING_MC, src, dst, layout.pack(bytes((head(joint, cmd),)), values))


def _decode_polling(msg: can.Message, reply: bool) -> Polling:
    cls, src, dst = _check_frame(msg)
    if cls != MsgClass.POLLING_MC:
        raise ProtocolError("bad_class", f"class {cls} is not polling motor control")
    data = msg.data
    if len(data) < 1:
        raise ProtocolError("bad_length", "empty polling frame")
    joint, code = split_head(data[0])
    if code in DEPRECATED_CODES:
        raise ProtocolError("deprecated_command", f"deprecated command code {code}")
    try:
        cmd = Cmd(code)
    except ValueError:
        raise ProtocolError("unknown_command", f"unknown command code {code}") from None
    layout = COMMANDS[cmd].reply if reply else COMMANDS[cmd].request
    if layout is None:
        raise ProtocolError("unexpected_reply", f"{cmd.name} has no reply")
    padded = not reply and len(data) == COMMAND_LENGTH > layout.length
    if padded:
        if any(data[layout.length :]):
            pad = bytes(data[layout.length :]).hex()
            raise ProtocolError("bad_padding", f"{cmd.name}: padding {pad} past its {layout.length} bytes is not zeros")
        data = data[: layout.length]
    return Polling(src, dst, joint, cmd, layout.unpack(data), padded)


def decode_request(msg: can.Message) -> Polling:
    """A polling command as a board receives it, zero padding to COMMAND_LENGTH allowed; ProtocolError if
    malformed."""
    return _decode_polling(msg, reply=False)


def decode_reply(msg: can.Message) -> Polling:
    """A board's answer as the host receives it; ProtocolError if malformed."""
    return _decode_polling(msg, reply=True)


# ---------------------------------------------------------------- periodic messages


@dataclass(frozen=True)
class Status:
    """The STATUS broadcast of one board (fields as `STATUS_FIELDS`)."""

    faults0: int = 0
    mode0: int = ControlMode.IDLE
    faults1: int = 0
    mode1: int = ControlMode.IDLE
    can_status: int = 0
    board_status: int = 0
    tx_errors: int = 0
    rx_errors: int = 0

    def faults(self, channel: int) -> Fault:
        return Fault(self.faults1 if channel else self.faults0)

    def mode(self, channel: int) -> int:
        return self.mode1 if channel else self.mode0


def encode_position(src: int, ticks0: int, ticks1: int) -> can.Message:
    data = PERIODIC[Periodic.POSITION].pack(b"", {"ticks0": ticks0, "ticks1": ticks1})
    return _message(MsgClass.PERIODIC_MC, src, Periodic.POSITION, data)


def encode_status(src: int, status: Status) -> can.Message:
    data = PERIODIC[Periodic.STATUS].pack(b"", {n: getattr(status, n) for n in STATUS_FIELDS})
    return _message(MsgClass.PERIODIC_MC, src, Periodic.STATUS, data)


def _decode_periodic(msg: can.Message, msg_type: Periodic) -> tuple[int, dict[str, int]]:
    cls, src, typ = _check_frame(msg)
    if cls != MsgClass.PERIODIC_MC or typ != msg_type:
        raise ProtocolError("bad_class", f"id {msg.arbitration_id:#x} is not a periodic {msg_type.name}")
    return src, PERIODIC[msg_type].unpack(msg.data)


def decode_position(msg: can.Message) -> tuple[int, int, int]:
    """(board, joint-0 ticks, joint-1 ticks) of a POSITION broadcast."""
    src, v = _decode_periodic(msg, Periodic.POSITION)
    return src, v["ticks0"], v["ticks1"]


# A standard ID is a POSITION broadcast's when all but its source bits are these (an ID above MAX_ID never is).
_POSITION_ID, _SOURCE_BITS = (MsgClass.PERIODIC_MC << 8) | Periodic.POSITION, 0xF0
_POSITION_LENGTH = PERIODIC[Periodic.POSITION].length
_POSITION_UNPACK = PERIODIC[Periodic.POSITION]._struct.unpack_from


def decode_positions(frames: Sequence[can.Message], start: int = 0) -> tuple[list[tuple[float, int, int, int]], int]:
    """The well-formed POSITION broadcasts from `frames[start]` on, in bulk: [(timestamp, board, joint-0 ticks,
    joint-1 ticks)] (what `decode_position` says of each) and the index of the first other frame, len(frames)
    if none. A host takes ~200 broadcasts per board and robot second: this is `decode_position` without its
    per-frame checks and calls."""
    out = []
    for k in range(start, len(frames)):
        m = frames[k]
        aid, data = m.arbitration_id, m.data
        if (
            aid & ~_SOURCE_BITS != _POSITION_ID
            or m.is_extended_id
            or m.is_error_frame
            or m.is_remote_frame
            or len(data) != _POSITION_LENGTH
        ):
            return out, k
        out.append((m.timestamp, (aid >> 4) & 0xF, *_POSITION_UNPACK(data, 0)))
    return out, len(frames)


def decode_status(msg: can.Message) -> tuple[int, Status]:
    """(board, Status) of a STATUS broadcast."""
    src, v = _decode_periodic(msg, Periodic.STATUS)
    return src, Status(**v)


# ---------------------------------------------------------------- bootloader discovery


@dataclass(frozen=True)
class BoardInfo:
    """A board's answer to discovery."""

    address: int
    board_type: int
    fw_major: int
    fw_minor: int
    build: int


def encode_discovery(src: int = HOST) -> can.Message:
    """The broadcast asking every board to identify itself."""
    return _message(MsgClass.BOOTLOADER, src, BROADCAST, bytes((BOOTLOADER_DISCOVER,)))


def decode_discovery(msg: can.Message) -> int:
    """The sender of a discovery request (ProtocolError for any other bootloader frame)."""
    cls, src, _ = _check_frame(msg)
    if cls != MsgClass.BOOTLOADER:
        raise ProtocolError("bad_class", f"class {cls} is not bootloader")
    if bytes(msg.data) != bytes((BOOTLOADER_DISCOVER,)):
        raise ProtocolError("unknown_command", f"bootloader frame {bytes(msg.data).hex()} is not discovery")
    return src


def encode_discovery_reply(info: BoardInfo, dst: int = HOST) -> can.Message:
    values = {n: getattr(info, n) for n in DISCOVERY_REPLY.names}
    data = DISCOVERY_REPLY.pack(bytes((BOOTLOADER_DISCOVER,)), values)
    return _message(MsgClass.BOOTLOADER, info.address, dst, data)


def decode_discovery_reply(msg: can.Message) -> BoardInfo:
    cls, src, _ = _check_frame(msg)
    if cls != MsgClass.BOOTLOADER or not msg.data or msg.data[0] != BOOTLOADER_DISCOVER:
        raise ProtocolError("bad_class", f"id {msg.arbitration_id:#x} is not a discovery reply")
    return BoardInfo(src, **DISCOVERY_REPLY.unpack(msg.data))
