"""python-can interface `zenoh`: a CAN bus carried over a Zenoh session.

Registered through the `can.interface` entry point, so `can.Bus(interface="zenoh", channel="robot")`
and python-can's tools (`python -m can.logger -i zenoh -c robot ...`) use it.

Wire format. A frame of channel `C` is published on `can/C/frames/<key>` (`frame_key`), by the iCub id
layout (class, source, destination: drivers/can/protocol.py): the host's frames to board N on `to/<N in hex>`,
every board's frames on `from`, extended ids on `x`. So an ACL can grant a learner one part's boards (it may
put on their `to/` keys and nowhere else: drivers/security.py, `can:N,...`) and keep everyone but the card
racks off `from` (nobody else can speak as a board), while a rack's burst of its boards' broadcasts still
travels as one sample. A bus subscribes `can/C/frames/**`, which takes a sample put on `can/C/frames` too.
One Zenoh sample carries one or more frames of one key::

    header  <B version=1> <I sender> <I seq>          9 bytes, little-endian
    frame   <d timestamp> <I arbitration_id> <B flags> <B dlc> <B length> <data: length bytes>

`sender` is a random id per bus and `seq` the sequence number of the sample's first frame
(consecutive frames count up, across keys: one session delivers its samples of one priority in
order), so a receiver counts frames lost between two samples of one sender (`frames_lost`; a
frame the ACL kept from this receiver counts too). A received frame is a `ZenohMessage`: its
`sender` tells the buses apart (a host pins each board to the bus it first heard it from).
Flags: 0x01 extended id, 0x02 remote, 0x04 error, 0x08 FD, 0x10 bit rate switch, 0x20 error
state indicator. Samples are reliable, congestion control BLOCK,
priority REAL_TIME, express: `send` puts one frame per sample at once; `send_many` packs each
run of frames of one key in a burst into samples of up to `MAX_BATCH` frames (a tenth of the
cost per frame, no waiting).
Each bus also answers queries on `can/C/sync/<sender>`, which `shutdown` uses to make sure
what it sent has arrived before it closes the session.

Rendezvous (no `listen`, `connect` or `zenoh_config` given). Every bus of a channel derives
the same loopback port from the channel name (or takes `port=`). The first bus to start
listens on it; later ones fail to bind, listen on an ephemeral loopback port instead and
connect to it. Gossip scouting (over the TCP links, never multicast) then connects every bus
to every other, so the mesh survives the first bus exiting; a bus started after that takes
the free port over and the others, still retrying it, join it within about half a second.

Security (`security=`, see drivers/security.py): TLS on every link (the rendezvous and the mesh
too: `tcp/` endpoints become `tls/`), user/password authentication and the ACL, the same as the
robot's other sessions. `load_robot` puts the robot config's `security:` section into its `zenoh`
bus config; a command line passes the robot YAML (`--bus-kwargs security=configs/robots/r.yaml`).
A bus without the credentials that the others demand cannot join them: it fails to open.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import dataclasses
import itertools
import json
import os
import struct
import threading
import time
import weakref
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
import zenoh

from drivers.can.bus import DequeReceiver
from drivers.can.protocol import HOST
from drivers.security import Security, load_security
from drivers.zenoh_session import ZenohConfig, to_zenoh_config

_HEADER = struct.Struct("<BII")
_FRAME = struct.Struct("<dIBBB")
_VERSION = 1
MAX_BATCH = 64  # frames per sample: about 1.5 KB, well under one Zenoh batch
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20
# Rendezvous ports live below Linux's ephemeral range (32768-60999) so that no outgoing
# connection is handed one of them.
PORT_BASE, PORT_SPAN = 17000, 15000
# Zenoh settings a bus adds to its session unless given a whole zenoh_config: gossip builds the
# mesh; a fast retry lets survivors find a new listener quickly; a short lease drops a hung peer
# within a second; no scouting delay, since open() would otherwise wait 0.5 s now and then for
# peers that the bus's own join wait (matching subscribers) looks for anyway.
_SESSION_EXTRA = {
    "scouting/gossip/enabled": True,
    "scouting/delay": 0,
    "connect/retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
    "transport/link/tx/lease": 1000,
}
# On loopback a handshake takes milliseconds; a short bound also keeps shutdown() from waiting
# out a connection attempt to a port that some other program holds.
_LOOPBACK_EXTRA = {**_SESSION_EXTRA, "transport/unicast/open_timeout": 1000, "transport/unicast/accept_timeout": 1000}

_open_buses: weakref.WeakSet[ZenohBus] = weakref.WeakSet()


@atexit.register
def _close_open_buses() -> None:
    # A Zenoh session left open at interpreter exit can hang the process.
    for bus in list(_open_buses):
        bus.shutdown()


def rendezvous_port(channel: str) -> int:
    """The loopback port every bus of `channel` meets on when none is given."""
    return PORT_BASE + zlib.crc32(channel.encode()) % PORT_SPAN


def frames_key(channel: str) -> str:
    """Where the frames of `channel` travel: each under its own `frame_key`."""
    return f"can/{channel}/frames"


def frame_key(arbitration_id: int, is_extended_id: bool) -> str:
    """The key, below `frames_key`, of a frame with this id (pure: any python-can user gets the same)."""
    if is_extended_id:
        return "x"
    if (arbitration_id >> 4) & 0xF == HOST:
        return f"to/{arbitration_id & 0xF:x}"
    return "from"


class ZenohMessage(can.Message):
    """A frame as a `ZenohBus` receives it: `sender` is the id of the bus that sent it (random per bus)."""

    __slots__ = ("sender",)

    def __init__(self, *args: Any, sender: int, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.sender = sender

    def __copy__(self) -> ZenohMessage:  # can.Message's own copies would drop `sender`
        return ZenohMessage(sender=self.sender, **_fields(self))

    def __deepcopy__(self, memo: dict[int, Any] | None) -> ZenohMessage:
        return ZenohMessage(sender=self.sender, **{**_fields(self), "data": bytearray(self.data)})


def _fields(msg: can.Message) -> dict[str, Any]:
    return {name: getattr(msg, name) for name in _MESSAGE_FIELDS}


_MESSAGE_FIELDS = [n for n in can.Message.__slots__ if n != "__weakref__"]


def sync_key(channel: str, bus_id: str) -> str:
    """Each bus answers queries here (see `ZenohBus.shutdown`)."""
    return f"can/{channel}/sync/{bus_id}"


def encode_frame(msg: can.Message, timestamp: float) -> bytes:
    flags = (
        (_EXTENDED if msg.is_extended_id else 0)
        | (_REMOTE if msg.is_remote_frame else 0)
        | (_ERROR if msg.is_error_frame else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data or b"")
    return _FRAME.pack(timestamp, msg.arbitration_id, flags, msg.dlc, len(data)) + data


def decode_sample(payload: bytes, channel: str) -> tuple[int, int, list[can.Message]]:
    """(sender, seq of the first frame, frames: `ZenohMessage`s) of one sample; ValueError if malformed."""
    if len(payload) < _HEADER.size:
        raise ValueError("short sample")
    version, sender, seq = _HEADER.unpack_from(payload)
    if version != _VERSION:
        raise ValueError(f"wire version {version}")
    msgs = []
    off, end = _HEADER.size, len(payload)
    while off < end:
        if end - off < _FRAME.size:
            raise ValueError("truncated frame header")
        ts, arb, flags, dlc, length = _FRAME.unpack_from(payload, off)
        off += _FRAME.size
        if end - off < length:
            raise ValueError("truncated frame data")
        msgs.append(
            ZenohMessage(
                timestamp=ts,
                arbitration_id=arb,
                is_extended_id=bool(flags & _EXTENDED),
                is_remote_frame=bool(flags & _REMOTE),
                is_error_frame=bool(flags & _ERROR),
                is_fd=bool(flags & _FD),
                bitrate_switch=bool(flags & _BRS),
                error_state_indicator=bool(flags & _ESI),
                dlc=dlc,
                data=payload[off : off + length],
                channel=channel,
                sender=sender,
            )
        )
        off += length
    return sender, seq, msgs


def _copy(msg: can.Message, timestamp: float, channel: str, sender: int) -> ZenohMessage:
    """`msg` as this bus's own receive path shows it back (`is_rx=False`)."""
    return ZenohMessage(
        **{**_fields(msg), "timestamp": timestamp, "channel": channel, "is_rx": False, "data": msg.data},
        sender=sender,
    )


def _json_list(conf: zenoh.Config, key: str) -> list[str]:
    value = json.loads(conf.get_json(key) or "null")
    return value if isinstance(value, list) else []


def _endpoints(value: str | list[str] | None) -> list[str]:
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


class ZenohBus(DequeReceiver, can.BusABC):
    """A CAN bus shared by every `ZenohBus` of the same channel on one Zenoh network.

    :param channel: bus name; frames travel on `can/<channel>/frames/**` (`frame_key`).
    :param port: loopback rendezvous port (default: derived from the channel name).
    :param listen: Zenoh endpoints to listen on (`tcp/<this host's address>:PORT` for other hosts
        to connect to); with `connect` or `zenoh_config` it replaces the rendezvous.
    :param connect: Zenoh endpoints to connect to (`tcp/<robot host's address>:PORT`).
    :param zenoh_config: a Zenoh config file path or JSON5 text, used as is except that
        multicast scouting stays off unless the config sets it.
    :param receive_own_messages: also receive the frames this bus sends (as `is_rx=False`).
    :param preserve_timestamps: send each frame with its own `timestamp` (robot time, say)
        instead of the wall-clock time of sending.
    :param rx_queue_size: frames kept unread before the oldest are dropped (counted in
        `rx_overruns`, like a controller's RX overrun); 0 keeps all.
    :param join_timeout: seconds a connecting bus waits for another bus to be reachable.
    :param drain_timeout: seconds `shutdown` waits for the other buses to take in what this one sent.
    :param security: TLS, user/password and ACL for this bus's session: a `drivers.security.Security`,
        a YAML file (a robot config with a `security:` section, or the section alone) or the section
        as a mapping. Its `can` key group is this bus's channel.
    """

    def __init__(
        self,
        channel: str | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        port: int | None = None,
        listen: str | list[str] | None = None,
        connect: str | list[str] | None = None,
        zenoh_config: str | None = None,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        rx_queue_size: int = 100_000,
        join_timeout: float = 2.0,
        drain_timeout: float = 1.0,
        security: Security | str | dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        channel = "can0" if channel is None else str(channel)
        if not channel or any(c in channel for c in "*$?#"):
            raise can.CanInitializationError(f"zenoh: channel {channel!r} must be a Zenoh key without wildcards")
        super().__init__(channel, can_filters=can_filters, **kwargs)
        self.channel = channel
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._can_protocol = can.CanProtocol.CAN_FD
        # Received frames: a deque its one receiver may also drain a burst at a time (`take_waiting`).
        self._rx: collections.deque[can.Message] = collections.deque()
        self._rx_ready = threading.Condition(threading.Lock())
        self._rx_limit = rx_queue_size
        self._sender = int.from_bytes(os.urandom(4), "little")
        self._seq = 0
        self._tx_lock = threading.Lock()
        self._sent_any = False
        self._drain_timeout = drain_timeout
        self._expected: dict[int, int] = {}
        self.frames_lost = 0
        self.rx_overruns = 0
        self.malformed = 0

        try:
            self._security = self._load_security(security, channel)
            self._session = self._open_session(port, listen, connect, zenoh_config)
        except BaseException:
            self._is_shutdown = True  # nothing to shut down; keeps BusABC.__del__ quiet
            raise
        try:
            key = frames_key(channel)
            # Called on Zenoh's own thread (indirect=False): an indirect callback runs on a
            # non-daemon Python thread that keeps the interpreter from exiting.
            self._sub = self._session.declare_subscriber(
                f"{key}/**", zenoh.handlers.Callback(self._on_sample, indirect=False)
            )
            # One publisher per frame key, declared as first used, found by id; this one, on the key above
            # them all, only tells whether another bus is reachable (it matches their subscribers).
            self._pubs: dict[str, zenoh.Publisher] = {}
            self._pub_of: dict[tuple[int, bool], zenoh.Publisher] = {}
            self._pub = self._publisher(key)
            here = sync_key(channel, f"{self._sender:08x}")
            self._sync = self._session.declare_queryable(
                here,
                zenoh.handlers.Callback(lambda q: q.reply(here, b""), indirect=False),
                allowed_origin=zenoh.Locality.REMOTE,
            )
            if self._joining:
                self._wait_for_peer(join_timeout)
        except BaseException:
            self._is_shutdown = True
            self._session.close()
            raise
        _open_buses.add(self)

    def _publisher(self, key: str) -> zenoh.Publisher:
        # Remote destinations only: this bus delivers its own frames itself when asked to.
        return self._session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            reliability=zenoh.Reliability.RELIABLE,
            allowed_destination=zenoh.Locality.REMOTE,
        )

    def _frame_publisher(self, arbitration_id: int, is_extended_id: bool) -> zenoh.Publisher:
        """The publisher of a frame's key (the tx lock held)."""
        key = frame_key(arbitration_id, is_extended_id)
        pub = self._pubs.get(key)
        if pub is None:
            self._pubs[key] = pub = self._publisher(f"{frames_key(self.channel)}/{key}")
        if not is_extended_id:  # at most 2048 standard ids; extended ones are looked up by key each time
            self._pub_of[arbitration_id, is_extended_id] = pub
        return pub

    @staticmethod
    def _load_security(spec: Any, channel: str) -> Security | None:
        if spec is None:
            return None
        try:
            return load_security(spec, can_channel=channel)
        except ValueError as e:  # ConfigError included: one line naming the file and the field
            raise can.CanInitializationError(f"zenoh: security: {e}") from e

    def _secured(self, endpoints: list[str]) -> list[str]:
        """`endpoints` as this bus's security turns them (tcp/ into tls/)."""
        if self._security is None:
            return endpoints
        try:
            return [self._security.endpoint(ep) for ep in endpoints]
        except ValueError as e:
            raise can.CanInitializationError(f"zenoh: {e}") from e

    def _config(self, cfg: ZenohConfig) -> zenoh.Config:
        try:
            return to_zenoh_config(dataclasses.replace(cfg, security=self._security))
        except ValueError as e:
            raise can.CanInitializationError(f"zenoh: {e}") from e

    def _open_session(self, port: int | None, listen: Any, connect: Any, zenoh_config: str | None) -> zenoh.Session:
        self._rendezvous = None
        if port is not None and (zenoh_config is not None or listen is not None or connect is not None):
            raise can.CanInitializationError(
                "zenoh: port= is the loopback rendezvous; with listen/connect/zenoh_config, put it in an endpoint"
            )
        if zenoh_config is not None:
            conf = self._load_config(zenoh_config)
            self.channel_info = f"Zenoh CAN bus {self.channel} ({zenoh_config})"
            self._joining = bool(json.loads(conf.get_json("connect/endpoints") or "[]"))
            if self._security is not None:
                self._secure(conf)
            return self._zopen(conf)
        if listen is not None or connect is not None:
            cfg = ZenohConfig(listen=_endpoints(listen), connect=_endpoints(connect), extra=_SESSION_EXTRA)
            shown = [self._secured(cfg.listen), self._secured(cfg.connect)]
            self.channel_info = f"Zenoh CAN bus {self.channel} (listen {shown[0]}, connect {shown[1]})"
            self._joining = bool(cfg.connect)
            return self._zopen(self._config(cfg))
        self._rendezvous = port if port is not None else rendezvous_port(self.channel)
        (here,) = self._secured([f"tcp/127.0.0.1:{self._rendezvous}"])
        self.channel_info = f"Zenoh CAN bus {self.channel} (loopback {here})"
        first = self._config(ZenohConfig(listen=[here], extra=_LOOPBACK_EXTRA))
        try:
            session = zenoh.open(first)
            self._joining = False
            return session
        except zenoh.ZError:
            # Someone holds the port: normally the channel's first bus, which we join.
            self._joining = True
            cfg = ZenohConfig(listen=["tcp/127.0.0.1:0"], connect=[here], extra=_LOOPBACK_EXTRA)
            return self._zopen(self._config(cfg))

    def _secure(self, conf: zenoh.Config) -> None:
        """Apply this bus's security to a whole Zenoh config given as `zenoh_config`."""
        sec = self._security
        assert sec is not None
        try:
            eps = {k: [sec.endpoint(ep) for ep in _json_list(conf, f"{k}/endpoints")] for k in ("listen", "connect")}
            for k, v in eps.items():
                conf.insert_json5(f"{k}/endpoints", json.dumps(v))
            for key, value in sec.settings(listening=bool(eps["listen"]), where=self.channel_info).items():
                conf.insert_json5(key, json.dumps(value))
        except ValueError as e:
            raise can.CanInitializationError(f"zenoh: {e}") from e

    def _zopen(self, conf: zenoh.Config) -> zenoh.Session:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            raise can.CanInitializationError(f"zenoh: cannot open a session for {self.channel_info}: {e}") from e

    @staticmethod
    def _load_config(spec: str) -> zenoh.Config:
        try:
            conf = zenoh.Config.from_file(spec) if Path(spec).is_file() else zenoh.Config.from_json5(spec)
        except zenoh.ZError as e:
            raise can.CanInitializationError(f"zenoh: zenoh_config {spec!r}: {e}") from e
        if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
            conf.insert_json5("scouting/multicast/enabled", "false")
        return conf

    def _wait_for_peer(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._pub.matching_status.matching:
            if time.monotonic() > deadline:
                if self._rendezvous is not None and not self._session.info.peers_zid():
                    refused = (
                        " (or it refused this bus's TLS certificate or credentials)"
                        if self._security
                        else " (or it demands TLS and credentials: security=...)"
                    )
                    raise can.CanInitializationError(
                        f"zenoh: channel {self.channel}: port {self._rendezvous} on 127.0.0.1 is taken but no "
                        f"Zenoh bus answers there{refused}; pass port=... or listen/connect endpoints"
                    )
                return  # a peer without buses yet (or a remote host still starting): frames flow once it has one
            time.sleep(0.005)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: decode and queue, nothing more.
        try:
            sender, seq, msgs = decode_sample(sample.payload.to_bytes(), self.channel)
        except ValueError:
            self.malformed += 1
            return
        expected = self._expected.get(sender)
        if expected is not None and seq != expected:
            self.frames_lost += (seq - expected) % (1 << 32)
        self._expected[sender] = (seq + len(msgs)) % (1 << 32)
        self._enqueue(msgs)

    def _enqueue(self, msgs: list[can.Message]) -> None:
        """Queue a sample's frames at once; past `rx_queue_size` the oldest go (counted in `rx_overruns`)."""
        with self._rx_ready:
            rx = self._rx
            rx.extend(msgs)
            if self._rx_limit:
                for _ in range(len(rx) - self._rx_limit):
                    rx.popleft()
                    self.rx_overruns += 1
            self._rx_ready.notify()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        with contextlib.suppress(IndexError):  # the common case under load: a frame is waiting
            return rx.popleft(), False
        with self._rx_ready:
            if not self._rx_ready.wait_for(lambda: rx, timeout):
                return None, False
            return rx.popleft(), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish one frame, express. BLOCK congestion control: waits while the network is congested."""
        self.send_many((msg,))

    def send_many(self, msgs: Iterable[can.Message]) -> None:
        """Publish frames in order as few samples (one per run of frames of one key, up to `MAX_BATCH`:
        a card rack's burst is one run).

        What a sender with a burst in hand (a card rack's tick) calls instead of a loop of
        `send`: receivers get the same frames, at a fraction of the cost per frame
        (`drivers.can.bus.BurstSender`).
        """
        if self._is_shutdown:
            raise can.CanOperationError("zenoh: send on a bus that is shut down")
        now = time.time()
        stamped = [(m, m.timestamp if self.preserve_timestamps else now) for m in msgs]
        with self._tx_lock:  # the runs in order: their seq numbers count up across keys
            pub_of, find = self._pub_of, self._frame_publisher

            def publisher(mt: tuple[can.Message, float]) -> zenoh.Publisher:
                ident = (mt[0].arbitration_id, mt[0].is_extended_id)
                return pub_of.get(ident) or find(*ident)

            for pub, run in itertools.groupby(stamped, key=publisher):
                frames = list(run)
                for i in range(0, len(frames), MAX_BATCH):
                    chunk = frames[i : i + MAX_BATCH]
                    try:
                        pub.put(
                            _HEADER.pack(_VERSION, self._sender, self._seq)
                            + b"".join(encode_frame(m, t) for m, t in chunk)
                        )
                    except zenoh.ZError as e:
                        raise can.CanOperationError(f"zenoh: send on {self.channel_info}: {e}") from e
                    self._seq = (self._seq + len(chunk)) % (1 << 32)
                    self._sent_any = True
        if self.receive_own_messages:
            self._enqueue([_copy(m, t, self.channel, self._sender) for m, t in stamped])

    def _drain(self) -> None:
        """Wait until every other bus has taken in what this one sent (or `drain_timeout` passes).

        Closing a session right after a burst would lose its tail: Zenoh's close message travels
        at CONTROL priority, ahead of the REAL_TIME frames still queued. A query on the frames'
        priority lane is answered only after the frames before it, so its replies mean delivered.
        """
        replies = self._session.get(
            sync_key(self.channel, "*"),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self._drain_timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        for _ in replies:
            pass

    def shutdown(self) -> None:
        """Deliver what was sent (bounded by `drain_timeout`), then close the session."""
        if self._is_shutdown:
            return
        super().shutdown()
        _open_buses.discard(self)
        with contextlib.suppress(zenoh.ZError):
            if self._sent_any:
                self._drain()
            self._sync.undeclare()
            self._sub.undeclare()
            for pub in (*self._pubs.values(), self._pub):
                pub.undeclare()
        self._session.close()
