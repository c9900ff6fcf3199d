"""CAN transports: the HIL contract over zenoh, udp_multicast and socketcan, and the zenoh interface itself."""

from __future__ import annotations

import importlib.metadata
import itertools
import json
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass

import can
import pytest
import zenoh
from can_contract import CONTRACT_JOINTS, MotionControlContract
from transport_rigs import (
    ROOT,
    WAIT,
    CardServer,
    free_zenoh_channel,
    in_private_netns,
    netns_unavailable,
    readline,
    stop_process,
    wait_for_frame,
    wait_until,
)
from zenoh_peer import DATA, ECHO, PING, PONG, data_frame

from drivers.can.bus import BusOpenError, make_bus, send_all
from drivers.can.card import cards_for
from drivers.can.config import JointConfig
from drivers.can.rack import CardRack
from drivers.can.zenoh_bus import MAX_BATCH, ZenohBus, frames_key, rendezvous_port
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session

PEER = ROOT / "tests" / "zenoh_peer.py"


@pytest.fixture
def channel() -> str:
    return free_zenoh_channel()


@pytest.fixture
def pair(channel):
    """Two zenoh buses on one channel in this process (each with its own Zenoh session)."""
    a = ZenohBus(channel, preserve_timestamps=True)
    b = ZenohBus(channel)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def recv_n(bus: can.BusABC, n: int) -> list[can.Message]:
    out = []
    deadline = time.monotonic() + WAIT
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None:
            out.append(msg)
    return out


def recv_id(bus: can.BusABC, arbitration_id: int) -> can.Message:
    """The next frame with this id, skipping others."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == arbitration_id:
            return msg
    raise AssertionError(f"no frame {arbitration_id:#x} on {bus.channel_info}")


SYNC_NONCES = itertools.count(1)


def sync(sender: can.BusABC, receiver: can.BusABC) -> None:
    """Ping until `receiver` hears `sender`, then take in every ping sent: nothing of it is left in flight."""
    nonce = next(SYNC_NONCES)  # tells this sync's pings from an earlier one's

    def ping_seq(msg: can.Message | None) -> int:
        if msg is None or msg.arbitration_id != PING or len(msg.data) != 8:
            return -1
        n, seq = struct.unpack("<II", msg.data)
        return seq if n == nonce else -1

    deadline = time.monotonic() + WAIT
    sent, heard = 0, -1
    while heard < 0:
        assert time.monotonic() < deadline, "buses never heard each other"
        sender.send(can.Message(arbitration_id=PING, data=struct.pack("<II", nonce, sent), is_extended_id=False))
        sent += 1
        heard = ping_seq(receiver.recv(0.05))
    while heard < sent - 1:  # frames of one sender arrive in order: the last ping comes last
        assert time.monotonic() < deadline, "pings lost"
        heard = max(heard, ping_seq(receiver.recv(0.1)))


# ---------------------------------------------------------------- the zenoh interface in one process


def test_zenoh_is_a_python_can_interface(channel):
    names = [ep.name for ep in importlib.metadata.entry_points(group="can.interface")]
    assert "zenoh" in names
    bus = can.Bus(interface="zenoh", channel=channel)
    try:
        assert isinstance(bus, ZenohBus)
        assert f"127.0.0.1:{rendezvous_port(channel)}" in bus.channel_info
    finally:
        bus.shutdown()


FRAMES = [
    can.Message(timestamp=1.5, arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
    can.Message(timestamp=2.25, arbitration_id=0x1ABCDEF, data=bytes(range(8)), is_extended_id=True),
    can.Message(timestamp=3.0, arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(timestamp=4.0, arbitration_id=0x0, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False),
    can.Message(timestamp=5.0, arbitration_id=0x10, data=b"", is_extended_id=False),
    can.Message(
        timestamp=6.0,
        arbitration_id=0x18DAF110,
        data=bytes(range(64)),
        is_fd=True,
        bitrate_switch=True,
        error_state_indicator=True,
    ),
]


def test_every_kind_of_frame_crosses_unchanged_with_its_timestamp(pair):
    a, b = pair
    sync(a, b)
    for msg in FRAMES:
        a.send(msg)
    got = recv_n(b, len(FRAMES))
    assert len(got) == len(FRAMES)
    for sent, received in zip(FRAMES, got, strict=True):
        assert received.equals(sent, timestamp_delta=0.0, check_channel=False), (sent, received)
        assert received.is_rx and received.channel == a.channel
    assert b.frames_lost == 0 and b.malformed == 0


def test_send_many_splits_a_long_burst_into_samples_in_order(pair):
    a, b = pair
    sync(a, b)
    n = 3 * MAX_BATCH + 5
    a.send_many(data_frame(i) for i in range(n))
    got = recv_n(b, n)
    assert [struct.unpack_from("<I", m.data)[0] for m in got] == list(range(n))
    assert b.frames_lost == 0


def test_own_frames_come_back_only_when_asked_for(channel):
    a = ZenohBus(channel, receive_own_messages=True)
    b = ZenohBus(channel)
    try:
        sync(b, a)
        a.send(can.Message(arbitration_id=0x42, data=b"\x07", is_extended_id=False))
        own = a.recv(WAIT)
        assert own.arbitration_id == 0x42 and not own.is_rx
        assert b.recv(WAIT).arbitration_id == 0x42
        b.send(can.Message(arbitration_id=0x43, is_extended_id=False))
        assert b.recv(0.2) is None  # b does not hear itself
        assert a.recv(WAIT).arbitration_id == 0x43
        # send time, not the message's own stamp, unless preserve_timestamps
        before = time.time()
        b.send(can.Message(timestamp=1.0, arbitration_id=0x44, is_extended_id=False))
        assert a.recv(WAIT).timestamp >= before
    finally:
        a.shutdown()
        b.shutdown()


def test_a_full_receive_queue_drops_the_oldest_and_counts_them(channel):
    a = ZenohBus(channel)
    b = ZenohBus(channel, rx_queue_size=10)
    try:
        sync(a, b)
        a.send_many(data_frame(i) for i in range(50))
        wait_until(lambda: b.rx_overruns == 40, "40 overruns")
        got = recv_n(b, 10)
        assert [struct.unpack_from("<I", m.data)[0] for m in got] == list(range(40, 50))
        assert b.recv(0.1) is None and b.frames_lost == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_malformed_samples_and_sequence_gaps_are_counted(channel):
    bus = ZenohBus(channel)
    raw = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{rendezvous_port(channel)}"]))
    try:
        pub = raw.declare_publisher(frames_key(channel), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, "the bus's subscriber")
        frame = bytes.fromhex("000000000000000023010000000101aa")  # ts 0, id 0x123, 1 byte
        pub.put(b"\x01")  # shorter than a header
        pub.put(struct.pack("<BII", 2, 7, 0) + frame)  # unknown wire version
        pub.put(struct.pack("<BII", 1, 7, 0) + frame[:-2])  # truncated frame
        pub.put(struct.pack("<BII", 1, 7, 0) + frame)  # sender 7, seq 0
        pub.put(struct.pack("<BII", 1, 7, 5) + frame)  # seq 5: 4 frames lost in between
        got = recv_n(bus, 2)
        assert [m.arbitration_id for m in got] == [0x123, 0x123] and got[0].data == b"\xaa"
        assert bus.malformed == 3 and bus.frames_lost == 4
    finally:
        raw.close()
        bus.shutdown()


def test_endpoints_and_zenoh_config_join_buses_explicitly(channel):
    ep = free_tcp_endpoint()
    a = ZenohBus(channel, listen=[ep])
    b = ZenohBus(channel, connect=ep)
    c = ZenohBus(channel, zenoh_config=json.dumps({"mode": "peer", "connect": {"endpoints": [ep]}}))
    try:
        assert ep in a.channel_info and ep in b.channel_info
        sync(b, a)
        sync(c, a)
        sync(c, b)
        b.send(can.Message(arbitration_id=0x55, is_extended_id=False))
        assert recv_id(a, 0x55).data == recv_id(c, 0x55).data == b""
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    # a zenoh_config that leaves multicast scouting unset gets it off; one that sets it keeps it
    assert ZenohBus._load_config("{}").get_json("scouting/multicast/enabled") == "false"


@pytest.mark.slow
def test_a_foreign_program_on_the_rendezvous_port_is_a_named_error(channel):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(can.CanInitializationError, match=f"port {port} .* no Zenoh bus answers"):
            ZenohBus(channel, port=port, join_timeout=0.5)


def test_bad_arguments_are_named_errors():
    with pytest.raises(can.CanInitializationError, match="without wildcards"):
        ZenohBus("robot/*")
    with pytest.raises(can.CanInitializationError, match="port= is the loopback rendezvous"):
        ZenohBus("robot", port=7448, connect="tcp/127.0.0.1:7448")


# ---------------------------------------------------------------- make_bus


def test_make_bus_fills_project_defaults_without_overriding_the_config(channel):
    v = make_bus({"interface": "virtual", "channel": channel})
    w = make_bus({"interface": "virtual", "channel": channel, "preserve_timestamps": False})
    z = make_bus({"interface": "zenoh", "channel": channel})
    try:
        assert v.preserve_timestamps and not v.receive_own_messages and not w.preserve_timestamps
        assert isinstance(z, ZenohBus) and z.preserve_timestamps
        w.send(can.Message(timestamp=12.5, arbitration_id=1, is_extended_id=False))
        v.send(can.Message(timestamp=12.5, arbitration_id=2, is_extended_id=False))
        assert v.recv(WAIT).timestamp != 12.5 and w.recv(WAIT).timestamp == 12.5  # robot time kept
    finally:
        for bus in (v, w, z):
            bus.shutdown()


def test_make_bus_errors_name_interface_channel_and_cause():
    with pytest.raises(BusOpenError, match="'interface'"):
        make_bus({"channel": "x"})
    with pytest.raises(BusOpenError, match=r"interface='nope'.*python-can knows: .*virtual.*zenoh"):
        make_bus({"interface": "nope", "channel": "x"})
    # an adapter that is not there: no AF_CAN in this kernel, or no such device
    with pytest.raises(BusOpenError, match=r"interface='socketcan' channel='nocan9'.*ip link add dev vcan0 type vcan"):
        make_bus({"interface": "socketcan", "channel": "nocan9"})


def test_send_all_sends_a_burst_in_order_on_any_bus(channel):
    for interface in ("zenoh", "local", "virtual"):
        a = make_bus({"interface": interface, "channel": channel})
        b = make_bus({"interface": interface, "channel": channel})
        try:
            sync(a, b)
            send_all(a, [data_frame(i) for i in range(100)])
            assert [struct.unpack_from("<I", m.data)[0] for m in recv_n(b, 100)] == list(range(100)), interface
        finally:
            a.shutdown()
            b.shutdown()


# ---------------------------------------------------------------- zenoh across processes


def start_peer(*args: object) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, str(PEER), *map(str, args)], stdout=subprocess.PIPE, text=True)
    if readline(proc).strip() != "ready":
        stop_process(proc)
        raise RuntimeError(f"zenoh peer {args} did not start")
    return proc


def test_two_processes_share_a_zenoh_bus_given_only_the_channel(channel):
    n = 5000
    peer = start_peer("burst", channel, n)
    bus = can.Bus(interface="zenoh", channel=channel)
    try:
        deadline = time.monotonic() + WAIT
        while (msg := bus.recv(0.05)) is None or msg.arbitration_id != PONG:
            bus.send(can.Message(arbitration_id=PING, is_extended_id=False))
            assert time.monotonic() < deadline, "the other process never answered"
        for i in range(n):
            bus.send(data_frame(i))
        got = []
        deadline = time.monotonic() + WAIT
        while len(got) < n and time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == DATA:
                got.append(struct.unpack_from("<I", msg.data)[0])
        assert got == list(range(n))
        assert json.loads(readline(peer)) == {"in_order": True, "received": n, "lost": 0}
        assert bus.frames_lost == 0
    finally:
        bus.shutdown()
        stop_process(peer)


class Pinger:
    """Pings a zenoh bus and collects which echo peers answer pings sent since `echoes` was called."""

    def __init__(self, bus: can.BusABC):
        self.bus, self.seq = bus, 0

    def echoes(self, tags: set[int]) -> set[int]:
        first, seen = self.seq, set()
        deadline = time.monotonic() + WAIT
        while not tags <= seen:
            assert time.monotonic() < deadline, f"echoes from {sorted(tags)} expected, got {sorted(seen)}"
            self.bus.send(can.Message(arbitration_id=PING, data=struct.pack("<I", self.seq), is_extended_id=False))
            self.seq += 1
            end = time.monotonic() + 0.05
            while (msg := self.bus.recv(max(0.0, end - time.monotonic()))) is not None:
                if msg.arbitration_id == ECHO and struct.unpack_from("<I", msg.data, 1)[0] >= first:
                    seen.add(msg.data[0])
        return seen


def test_the_bus_survives_its_first_process_exiting_and_a_newcomer_takes_its_port(channel):
    first = start_peer("echo", channel, 1)  # listens on the channel's port
    second = start_peer("echo", channel, 2)
    newcomer = None
    bus = can.Bus(interface="zenoh", channel=channel)
    try:
        ping = Pinger(bus)
        ping.echoes({1, 2})
        first.kill()  # the worst case: no goodbye
        first.wait(WAIT)
        assert ping.echoes({2}) == {2}  # the others stay connected to each other
        newcomer = start_peer("echo", channel, 3)  # binds the free port; the others find it again
        assert ping.echoes({2, 3}) == {2, 3}
    finally:
        bus.shutdown()
        for proc in (first, second, newcomer):
            if proc is not None:
                stop_process(proc)


# ---------------------------------------------------------------- the HIL contract over other transports


@dataclass
class ProcessRig:
    """Host bus in this process; the cards in a card server process on the same bus."""

    bus: can.BusABC
    joints: list[JointConfig]
    server: CardServer

    def inject_fault(self, joint: JointConfig, bits: int) -> None:
        self.server.inject_fault(joint, bits)


@dataclass
class RackRig:
    """Host bus in this process; the cards in a rack thread on a bus of their own."""

    bus: can.BusABC
    joints: list[JointConfig]
    rack: CardRack

    def inject_fault(self, joint: JointConfig, bits: int) -> None:
        card = next(c for c in self.rack.cards if c.address == joint.board)
        self.rack.call_soon(lambda: card.inject_fault(joint.channel, bits))


class TestZenoh(MotionControlContract):
    """Cards in another process, each side given only `interface: zenoh` and the channel."""

    @pytest.fixture(scope="class")
    @classmethod
    def rig(cls, tmp_path_factory):
        bus_cfg = {"interface": "zenoh", "channel": free_zenoh_channel("hil")}
        server = CardServer(tmp_path_factory.mktemp("zenoh_rig"), bus_cfg, CONTRACT_JOINTS)
        server.start()
        bus = None
        try:
            bus = make_bus(bus_cfg)
            wait_for_frame(bus)
            yield ProcessRig(bus, CONTRACT_JOINTS, server)
        finally:
            if bus is not None:
                bus.shutdown()
            assert server.stop() == 130  # SIGINT: stopped, as every daemon says


UDP_SKIP = netns_unavailable()


@pytest.mark.skipif(UDP_SKIP is not None, reason=f"udp_multicast runs only in a private network namespace: {UDP_SKIP}")
class TestUdpMulticast(MotionControlContract):
    """Cards in another process; both in a private network namespace (multicast on its loopback)."""

    @pytest.fixture(scope="class")
    @classmethod
    def rig(cls, tmp_path_factory):
        bus_cfg = {"interface": "udp_multicast"}  # make_bus picks the IPv4 group
        server = CardServer(tmp_path_factory.mktemp("udp_rig"), bus_cfg, CONTRACT_JOINTS)
        bus = None

        def open_inside():
            server.start()
            return make_bus(bus_cfg)

        try:
            bus = in_private_netns(open_inside)
            wait_for_frame(bus)
            yield ProcessRig(bus, CONTRACT_JOINTS, server)
        finally:
            if bus is not None:
                bus.shutdown()
            assert server.stop() == 130  # SIGINT: stopped, as every daemon says


def vcan0_missing() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind(("vcan0",))
    except OSError as e:
        return f"no usable vcan0 ({e}); create one with `ip link add dev vcan0 type vcan && ip link set up vcan0`"
    return None


VCAN_SKIP = vcan0_missing()


@pytest.mark.skipif(VCAN_SKIP is not None, reason=f"socketcan needs vcan0: {VCAN_SKIP}")
class TestSocketcan(MotionControlContract):
    """Cards in a rack thread on their own socketcan socket, the host on another, both on vcan0."""

    @pytest.fixture(scope="class")
    @classmethod
    def rig(cls):
        bus_cfg = {"interface": "socketcan", "channel": "vcan0"}
        cards_bus, host_bus = make_bus(bus_cfg), make_bus(bus_cfg)
        rack = CardRack(cards_bus, cards_for(CONTRACT_JOINTS))
        try:
            rack.start()
            wait_for_frame(host_bus)
            yield RackRig(host_bus, CONTRACT_JOINTS, rack)
        finally:
            rack.stop()
            host_bus.shutdown()
            cards_bus.shutdown()
        assert rack.error is None


def test_the_local_bus_hand_over_delivers_a_burst_in_order_and_names_a_full_queue():
    """`LocalBus.send_many`: the first receiver gets the frames themselves, another equal copies; a bounded
    receive queue takes what fits, and the sender hears that some did not go."""
    channel = f"handover-{time.monotonic_ns()}"
    with (
        can.Bus(interface="local", channel=channel, preserve_timestamps=True) as tx,
        can.Bus(interface="local", channel=channel, preserve_timestamps=True) as first,
        can.Bus(interface="local", channel=channel, preserve_timestamps=True, rx_queue_size=3) as small,
    ):
        send_many = tx.send_many
        burst = [
            can.Message(arbitration_id=0x100 + i, data=[i], is_extended_id=False, timestamp=7.0 + i) for i in range(5)
        ]
        with pytest.raises(can.CanOperationError, match="one or more recipients"):
            send_many(burst)
        got = [first.recv(0) for _ in range(5)]
        assert [m is b for m, b in zip(got, burst, strict=True)] == [True] * 5 and first.recv(0) is None
        kept = [small.recv(0) for _ in range(3)]
        assert [(m.arbitration_id, bytes(m.data), m.timestamp) for m in kept] == [
            (0x100 + i, bytes([i]), 7.0 + i) for i in range(3)
        ]
        assert all(m is not b and m.is_rx for m, b in zip(kept, burst, strict=False)) and small.recv(0) is None
