"""The CAN bus factory: python-can buses from config, with the project's defaults per interface.

`make_bus(cfg.can.bus)` is the only way the project opens a bus, so that a config change
(`interface: virtual` -> `socketcan`, `udp_multicast`, `zenoh`, or any adapter python-can knows)
is all it takes to move the cards and the host onto another transport.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol, runtime_checkable

import can
from can.interfaces.virtual import VirtualBus

# Per interface, what the project wants unless the config says otherwise.
DEFAULTS: dict[str, dict[str, Any]] = {
    # Cards stamp their frames with robot time; the host must see those stamps, not send times.
    "virtual": {"preserve_timestamps": True, "receive_own_messages": False},
    "zenoh": {"preserve_timestamps": True, "receive_own_messages": False},
    # python-can's IPv6 default group failed inside a network namespace here; IPv4 works.
    "udp_multicast": {"channel": "239.74.163.2"},
}

# What usually fixes a bus that will not open, per interface.
HINTS: dict[str, str] = {
    "socketcan": (
        "the kernel needs CAN support (AF_CAN) and the device must exist and be up; for a virtual one: "
        "`ip link add dev vcan0 type vcan && ip link set up vcan0`"
    ),
    "udp_multicast": (
        "needs msgpack and a multicast route (`ip route add 224.0.0.0/4 dev lo` inside a private "
        "network namespace on machines that allow only loopback)"
    ),
    "zenoh": "check the listen/connect endpoints or zenoh_config, and that the port is not taken by another program",
}


class BusOpenError(can.CanInitializationError):
    """A configured bus that python-can could not open; the message names interface, channel and cause."""


def make_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """`can.Bus(**kwargs)` with `DEFAULTS` for the interface filled in where `kwargs` leaves them out."""
    if "interface" not in kwargs:
        raise BusOpenError("CAN bus config needs 'interface' (virtual, socketcan, udp_multicast, zenoh, ...)")
    interface = kwargs["interface"]
    full = {**DEFAULTS.get(interface, {}), **kwargs}
    where = f"interface={interface!r} channel={full.get('channel')!r}"
    try:
        return can.Bus(**full)
    except can.CanInterfaceNotImplementedError as e:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"cannot open CAN bus {where}: {e} (python-can knows: {known})") from e
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as e:
        hint = HINTS.get(interface)
        more = f"; {hint}" if hint else ""
        raise BusOpenError(f"cannot open CAN bus {where}: {type(e).__name__}: {e}{more}") from e


def send_all(bus: can.BusABC, msgs: Iterable[can.Message]) -> None:
    """Send a burst in order: as few Zenoh samples where the bus batches (`send_many`), else one by one."""
    send_many = getattr(bus, "send_many", None)
    if send_many is not None:
        send_many(msgs)
        return
    for msg in msgs:
        bus.send(msg)


@runtime_checkable
class BurstReceiver(Protocol):
    """A bus that declares the fast paths of its receive queue (this project's `ZenohBus`): a cheap look at
    whether a frame waits, and the frames waiting taken at once by its single receiver."""

    filters: Any

    def rx_empty(self) -> bool: ...

    def take_waiting(self, n: int) -> list[can.Message]: ...


def rx_empty(bus: can.BusABC) -> Callable[[], bool] | None:
    """A cheap "nothing received yet" test for a bus whose receive queue can be looked at without taking
    a frame (a `BurstReceiver`, python-can's `virtual`), or None (then only `recv` can tell). A False answer
    means "call `recv`": filters and the rest of `recv` still apply."""
    if isinstance(bus, BurstReceiver):
        return bus.rx_empty
    q = getattr(bus, "queue", None) if type(bus) is VirtualBus else None
    if q is None or not hasattr(q, "queue"):
        return None
    frames = q.queue  # queue.Queue's deque: its length is read atomically
    return lambda: not frames


def waiting_frames(bus: can.BusABC) -> Callable[[int], list[can.Message]] | None:
    """For python-can's `virtual` bus (exactly: not a subclass) with no filters set, a function that takes
    up to `n` of the frames waiting in its receive queue without blocking: what `n` calls of `recv(0)` give,
    for a single receiver (one `can.Notifier`) draining a burst at a fraction of the cost. None for other
    buses. A `BurstReceiver` with no filters set offers its own."""
    if isinstance(bus, BurstReceiver):
        return None if bus.filters else bus.take_waiting
    if type(bus) is not VirtualBus or bus.filters:
        return None
    frames = bus.queue.queue  # queue.Queue's deque (unbounded): popleft is atomic, senders append

    def take(n: int) -> list[can.Message]:
        out = []
        for _ in range(min(n, len(frames))):
            out.append(frames.popleft())
        return out

    return take


def handing_sender(bus: can.BusABC) -> Callable[[list[can.Message]], None] | None:
    """For python-can's `virtual` bus (exactly: not a subclass), a `send_many` that hands a burst of messages
    to each receiver's queue at once: the messages themselves to the first receiver and copies to each other
    one (VirtualBus deep-copies every message for every receiver, one queue put at a time), for a sender that
    never touches a message again once sent (the card rack's fresh frames). A receiver's full queue takes what
    fits, and `CanOperationError` says some did not go. None for other buses (use `bus.send`)."""
    if type(bus) is not VirtualBus:
        return None
    vbus: Any = bus

    def send_many(msgs: list[can.Message]) -> None:
        vbus._check_if_open()
        if not vbus.preserve_timestamps:
            now = time.time()
            for m in msgs:
                m.timestamp = now
        own, first, all_sent = vbus.queue, True, True
        for bus_queue in vbus.channel:
            if bus_queue is own and not vbus.receive_own_messages:
                continue
            batch = msgs if first else [_copied(m) for m in msgs]
            first = False
            is_rx = bus_queue is not own
            for m in batch:
                m.channel, m.is_rx = vbus.channel_id, is_rx
            with bus_queue.mutex:  # what put_nowait does for each message, once for the burst
                room = len(batch) if bus_queue.maxsize <= 0 else max(0, bus_queue.maxsize - bus_queue._qsize())
                if room < len(batch):
                    all_sent, batch = False, batch[:room]
                if batch:
                    bus_queue.queue.extend(batch)
                    bus_queue.unfinished_tasks += len(batch)
                    bus_queue.not_empty.notify(len(batch))
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    return send_many


def _copied(msg: can.Message) -> can.Message:
    m = copy.copy(msg)
    m.data = bytearray(msg.data)
    return m
