"""IDs, codes and packing of the iCub motor-control CAN protocol (drivers/can/protocol.py)."""

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.can import protocol as p

INT_RANGES = {"b": (-128, 127), "B": (0, 255), "h": (-(2**15), 2**15 - 1), "H": (0, 2**16 - 1)}
INT_RANGES |= {"i": (-(2**31), 2**31 - 1), "I": (0, 2**32 - 1)}


def layout_values(layout: p.Layout) -> st.SearchStrategy[dict[str, int]]:
    return st.fixed_dictionaries({n: st.integers(*INT_RANGES[c]) for n, c in layout.fields})


def test_id_layout_matches_the_notes():
    # class 0, host -> board 5: low nibble is the destination
    assert p.make_id(p.MsgClass.POLLING_MC, p.HOST, 5) == 0x005
    # board 5 POSITION broadcast: class 1, source 5, type 1
    assert p.make_id(p.MsgClass.PERIODIC_MC, 5, p.Periodic.POSITION) == 0x151
    assert p.make_id(p.MsgClass.BOOTLOADER, p.HOST, p.BROADCAST) == 0x70F
    assert p.parse_id(0x7A3) == (7, 0xA, 3)


@given(st.integers(0, 7), st.integers(0, 15), st.integers(0, 15))
def test_id_round_trip(cls, src, dst):
    ident = p.make_id(cls, src, dst)
    assert 0 <= ident <= 0x7FF
    assert p.parse_id(ident) == (cls, src, dst)


@pytest.mark.parametrize("args", [(8, 0, 0), (0, 16, 0), (0, 0, -1)])
def test_make_id_rejects_out_of_range(args):
    with pytest.raises(p.ProtocolError):
        p.make_id(*args)


def test_parse_id_rejects_extended():
    with pytest.raises(p.ProtocolError):
        p.parse_id(0x800)


def test_data0_carries_joint_bit_and_command():
    msg = p.encode_request(3, p.Cmd.POSITION_MOVE, joint=1, target=-1000, speed=50)
    assert msg.arbitration_id == 0x003 and not msg.is_extended_id
    assert msg.data[0] == 0x80 | 27
    assert bytes(msg.data[1:]) == (-1000).to_bytes(4, "little", signed=True) + (50).to_bytes(2, "little")
    assert len(msg.data) == 7


@given(st.sampled_from([0, 1]), st.sampled_from(list(p.Cmd)))
def test_head_is_data0_and_splits_back(joint, cmd):
    msg = p.encode_request(4, cmd, joint=joint, **dict.fromkeys(p.COMMANDS[cmd].request.names, 0))
    assert msg.data[0] == p.head(joint, cmd) and p.split_head(msg.data[0]) == (joint, cmd)
    assert p.decode_request(msg).head == msg.data[0]


def test_head_rejects_a_third_channel():
    with pytest.raises(p.ProtocolError, match="joint 2"):
        p.head(2, p.Cmd.MOTION_DONE)


def test_standard_frames_are_11_bit_non_error_frames():
    assert p.standard(frame(p.MAX_ID, b""))
    assert not p.standard(frame(0x005, b"", ext=True))
    assert not p.standard(can.Message(arbitration_id=0x005, is_extended_id=False, is_error_frame=True))
    assert not p.standard(can.Message(arbitration_id=p.MAX_ID + 1, is_extended_id=False, check=False))


@pytest.mark.parametrize(
    "lo, hi, tpd, ticks",
    [(-60.0, 45.0, 11.375, (-682, 511)), (-60.0, 45.0, -11.375, (-511, 682)), (-10.0, 80.0, 100.0, (-1000, 8000))],
)
def test_limit_ticks_round_inwards(lo, hi, tpd, ticks):
    assert p.limit_ticks(lo, hi, tpd) == ticks


def test_reply_swaps_source_and_destination_and_echoes_data0():
    req = p.encode_request(9, p.Cmd.GET_ENCODER_POSITION, joint=1)
    rep = p.encode_reply(9, p.Cmd.GET_ENCODER_POSITION, joint=1, ticks=12345, speed=-3)
    assert p.parse_id(rep.arbitration_id) == (0, 9, 0)
    assert p.parse_id(req.arbitration_id) == (0, 0, 9)
    assert rep.data[0] == req.data[0]


@given(st.data())
def test_every_command_request_and_reply_round_trip(data):
    cmd = data.draw(st.sampled_from(list(p.COMMANDS)))
    board = data.draw(st.sampled_from(list(p.BOARD_ADDRESSES)))
    joint = data.draw(st.integers(0, 1))
    spec = p.COMMANDS[cmd]
    values = data.draw(layout_values(spec.request))
    got = p.decode_request(p.encode_request(board, cmd, joint, **values))
    assert got == p.Polling(p.HOST, board, joint, cmd, values)
    if spec.reply is not None:
        values = data.draw(layout_values(spec.reply))
        got = p.decode_reply(p.encode_reply(board, cmd, joint, **values))
        assert got == p.Polling(board, p.HOST, joint, cmd, values)


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1))
def test_position_round_trip(board, t0, t1):
    msg = p.encode_position(board, t0, t1)
    assert len(msg.data) == 8
    assert p.decode_position(msg) == (board, t0, t1)


@given(st.sampled_from(list(p.BOARD_ADDRESSES)), layout_values(p.PERIODIC[p.Periodic.STATUS]))
def test_status_round_trip(board, values):
    status = p.Status(**values)
    msg = p.encode_status(board, status)
    assert p.parse_id(msg.arbitration_id) == (1, board, p.Periodic.STATUS)
    assert p.decode_status(msg) == (board, status)


def test_status_accessors():
    st_ = p.Status(faults0=0, faults1=int(p.Fault.OVERCURRENT | p.Fault.HALL), mode0=1, mode1=0xA0)
    assert st_.faults(1) == p.Fault.OVERCURRENT | p.Fault.HALL
    assert st_.faults(0) == p.Fault(0)
    assert st_.mode(1) == p.ControlMode.HW_FAULT


def test_discovery_round_trip():
    req = p.encode_discovery()
    assert req.arbitration_id == 0x70F and bytes(req.data) == b"\xff"
    assert p.decode_discovery(req) == p.HOST
    info = p.BoardInfo(address=4, board_type=p.BoardType.MC4, fw_major=1, fw_minor=2, build=3)
    rep = p.encode_discovery_reply(info)
    assert rep.arbitration_id == 0x740
    assert bytes(rep.data) == bytes([0xFF, 3, 1, 2, 3])
    assert p.decode_discovery_reply(rep) == info


def test_policy_bits():
    assert p.policy_bit(p.Periodic.POSITION) == 1
    assert p.policy_bit(p.Periodic.STATUS) == 4
    assert p.DEFAULT_BCAST_POLICY == 5


def frame(ident: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=kw.pop("ext", False), **kw)


@pytest.mark.parametrize(
    "msg, kind",
    [
        (frame(0x001, b""), "bad_length"),
        (frame(0x001, bytes([99])), "unknown_command"),
        (frame(0x001, bytes([0x80 | 2])), "deprecated_command"),
        (frame(0x001, bytes([27, 1, 2])), "bad_length"),  # POSITION_MOVE wants 7 bytes
        (frame(0x001, bytes([46, 0])), "bad_length"),  # STOP_TRAJECTORY wants 1 (or 7, zero-padded)
        (frame(0x001, bytes([9, 1, 0, 0, 0, 0, 0, 0])), "bad_length"),  # padded past the longest command
        (frame(0x001, bytes([9, 1, 0, 0, 0, 0, 1])), "bad_padding"),
        (frame(0x201, bytes([7])), "bad_class"),
        (frame(0x001, bytes([7]), ext=True), "extended_id"),
        (frame(0x001, b"", is_remote_frame=True, dlc=1), "remote_frame"),
    ],
)
def test_malformed_requests_raise_protocol_error_with_kind(msg, kind):
    with pytest.raises(p.ProtocolError) as e:
        p.decode_request(msg)
    assert e.value.kind == kind


@given(st.sampled_from(list(p.Cmd)), st.integers(0, 1), st.data())
def test_a_command_zero_padded_to_the_longest_commands_length_decodes_as_the_short_one(cmd, joint, data):
    layout = p.COMMANDS[cmd].request
    short = p.encode_request(5, cmd, joint, **data.draw(layout_values(layout)))
    padded = frame(short.arbitration_id, bytes(short.data).ljust(p.COMMAND_LENGTH, b"\0"))
    got, want = p.decode_request(padded), p.decode_request(short)
    assert (got.cmd, got.joint, got.values) == (want.cmd, want.joint, want.values)
    assert got.padded == (layout.length < p.COMMAND_LENGTH)
    assert not want.padded
    if layout.length < p.COMMAND_LENGTH:
        with pytest.raises(p.ProtocolError) as e:
            p.decode_request(frame(short.arbitration_id, bytes(short.data).ljust(p.COMMAND_LENGTH, b"\1")))
        assert e.value.kind == "bad_padding"
    reply = p.COMMANDS[cmd].reply
    if reply is not None and reply.length < 7:  # a host holds replies to their length, not the DBC's 7
        ours = p.encode_reply(5, cmd, joint, **data.draw(layout_values(reply)))
        with pytest.raises(p.ProtocolError) as e:
            p.decode_reply(frame(ours.arbitration_id, bytes(ours.data).ljust(7, b"\0")))
        assert e.value.kind == "bad_length"


def test_reply_of_a_command_without_reply_is_malformed():
    with pytest.raises(p.ProtocolError):
        p.decode_reply(frame(0x010, bytes([46])))
    with pytest.raises(p.ProtocolError):
        p.encode_reply(1, p.Cmd.STOP_TRAJECTORY)


def test_encoding_checks_fields_and_ranges():
    with pytest.raises(p.ProtocolError):
        p.encode_request(1, p.Cmd.POSITION_MOVE, target=1)  # speed missing
    with pytest.raises(p.ProtocolError):
        p.encode_request(1, p.Cmd.SET_CONTROL_MODE, mode=256)
    with pytest.raises(p.ProtocolError):
        p.encode_request(1, p.Cmd.STOP_TRAJECTORY, joint=2)


KINDS = {
    "bad_class", "bad_fields", "bad_id", "bad_joint", "bad_length", "bad_padding", "bad_value", "deprecated_command",
    "error_frame", "extended_id", "no_reply", "remote_frame", "unexpected_reply", "unknown_command",
}  # fmt: skip
REENCODE = {
    p.decode_request: lambda r: p.encode_request(r.dst, r.cmd, r.joint, r.src, **r.values),
    p.decode_reply: lambda r: p.encode_reply(r.src, r.cmd, r.joint, r.dst, **r.values),
    p.decode_position: lambda r: p.encode_position(*r),
    p.decode_status: lambda r: p.encode_status(*r),
    p.decode_discovery: lambda src: p.encode_discovery(src),
}


@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_every_frame_is_decoded_exactly_or_rejected_with_a_kind(ident, data, ext):
    """Fuzz: a decoder either rejects a frame with a ProtocolError of a known kind (the counter key a
    card or host increments), or accepts it and the encoder makes the same bytes of what it read (a padded
    command: up to the zero padding)."""
    msg = frame(ident, data, ext=ext)
    for decode, encode in REENCODE.items():
        try:
            value = decode(msg)
        except p.ProtocolError as e:
            assert e.kind in KINDS, e
            continue
        again = encode(value)
        pad = p.COMMAND_LENGTH if getattr(value, "padded", False) else 0
        assert bytes(again.data).ljust(pad, b"\0") == data and not ext
        if decode is not p.decode_discovery:  # a discovery request may name any destination
            assert again.arbitration_id == ident


def test_destination_routes_polling_classes_only():
    assert p.destination(p.encode_request(5, p.Cmd.STOP_TRAJECTORY)) == 5
    assert p.destination(p.encode_discovery()) == p.BROADCAST
    assert p.destination(p.encode_position(5, 0, 0)) is None
    assert p.destination(frame(0x005, b"", ext=True)) is None


@given(
    st.lists(
        st.tuples(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.booleans(), st.booleans(), st.booleans()),
        max_size=12,
    ),
    st.integers(0, 3),
)
def test_the_bulk_decoders_say_what_the_frame_by_frame_ones_do(specs, start):
    """`decode_positions` takes the run of POSITION broadcasts `decode_position` accepts; `board_stamps` the
    stamps of the standard frames whose source is a board."""
    frames = []
    for k, (ident, data, ext, err, remote) in enumerate(specs):
        if k % 3:  # runs of two broadcasts between fuzzed frames
            m = p.encode_position(1 + k % 14, k, -k)
        else:
            ident = ident if ext else ident & (0x7FF if k % 2 else 0xFFF)  # 11-bit IDs, and some just beyond
            m = can.Message(arbitration_id=ident, data=data, is_extended_id=ext, check=False)
            m.is_error_frame, m.is_remote_frame = err, remote
        m.timestamp = float(k)
        frames.append(m)

    def one(m):
        try:
            return (m.timestamp, *p.decode_position(m))
        except p.ProtocolError:
            return None

    start = min(start, len(frames))
    expected = []
    for m in frames[start:]:
        if one(m) is None:
            break
        expected.append(one(m))
    assert p.decode_positions(frames, start) == (expected, start + len(expected))
    from_boards = [m.timestamp for m in frames if p.standard(m) and p.parse_id(m.arbitration_id)[1] != p.HOST]
    assert p.board_stamps(frames) == from_boards


def test_speed_fields_count_tens_of_ticks_per_second():
    assert p.speed_ticks(50) == 500.0 and p.speed_field(-504.9) == 50 and p.speed_field(505.1) == 51
    assert p.speed_field(0.0) == 1 and p.speed_field(1e9) == 2**15 - 1  # 0 would ask for the reference speed
    assert p.velocity_field(-504.9) == -50 and p.velocity_field(-1e9) == -(2**15) and p.velocity_field(1e9) == 2**15 - 1
    assert p.velocity_field(0.0) == 0
