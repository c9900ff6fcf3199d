"""The CAN bus factory: python-can buses from config, with the project's defaults per interface.

`make_bus(cfg.can.bus)` is the only way the project opens a bus, so that a config change
(`interface: local` -> `socketcan`, `udp_multicast`, `zenoh`, or any adapter python-can knows)
is all it takes to move the cards and the host onto another transport.

A bus may declare fast paths for bursts (`BurstReceiver`, `BurstSender`: this project's `local` and
`zenoh` interfaces); its users look for them once, with `isinstance`, and use `recv`/`send` on any other.
A bus that loses or doubles frames on purpose (`faulty`) declares so (`ReportsFaults`), so that those who
count frames for a lockstep barrier count what the wire carried.
"""

from __future__ import annotations

import collections
import contextlib
from collections.abc import Callable, Iterable
from typing import Any, Protocol, runtime_checkable

import can

# Per interface, what the project wants unless the config says otherwise.
DEFAULTS: dict[str, dict[str, Any]] = {
    # Cards stamp their frames with robot time; the host must see those stamps, not send times.
    "local": {"preserve_timestamps": True, "receive_own_messages": False},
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
        raise BusOpenError("CAN bus config needs 'interface' (local, virtual, socketcan, udp_multicast, zenoh, ...)")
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
    """Send a burst in order: in one `send_many` call where the bus declares it (`BurstSender`), else one by
    one. The messages are the bus's once sent."""
    if isinstance(bus, BurstSender):
        bus.send_many(msgs)
        return
    for msg in msgs:
        bus.send(msg)


@runtime_checkable
class BurstReceiver(Protocol):
    """A bus that declares the fast paths of its receive queue (`local`, `zenoh`): a cheap look at whether a
    frame waits, and the frames waiting taken at once by its single receiver."""

    filters: Any

    def rx_empty(self) -> bool: ...

    def take_waiting(self, n: int) -> list[can.Message]: ...


@runtime_checkable
class BurstSender(Protocol):
    """A bus that sends a burst in one call (`local`, `zenoh`): the frames in order, what a loop of `send`
    delivers, for a fraction of the cost. The sender hands the messages over: it does not touch them again."""

    def send_many(self, msgs: Iterable[can.Message]) -> None: ...


# What a `ReportsFaults` bus tells its watchers: "send" or "recv", the frame, copies that went on (0 lost, 2 doubled).
FaultWatcher = Callable[[str, can.Message, int], None]


@runtime_checkable
class ReportsFaults(Protocol):
    """A bus that loses or doubles frames (an emulated faulty link, `faulty`) and says which, as it happens:
    a frame lost on its way out is not on the wire, one lost on its way in was (CAN's error frames make a
    real loss visible to every node). A watcher runs in the thread that sent or received the frame, before
    `send` returns or the next frame is handed out."""

    def watch_faults(self, watcher: FaultWatcher) -> None: ...

    def unwatch_faults(self, watcher: FaultWatcher) -> None: ...


def watch_faults(bus: can.BusABC, watcher: FaultWatcher) -> Callable[[], None]:
    """Let `watcher` hear of the frames `bus` loses or doubles (a `ReportsFaults` bus; others lose none);
    returns what stops it."""
    if not isinstance(bus, ReportsFaults):
        return lambda: None
    bus.watch_faults(watcher)
    return lambda: bus.unwatch_faults(watcher)


class DequeReceiver:
    """The `BurstReceiver` fast paths of a bus (ours: `local`, `zenoh`) whose frames wait in a deque `_rx`
    that its receive callback appends to and its single receiver pops from (both atomic)."""

    _rx: collections.deque[can.Message]

    def rx_empty(self) -> bool:
        """Whether no frame waits."""
        return not self._rx

    def take_waiting(self, n: int) -> list[can.Message]:
        """Up to `n` of the frames waiting, without blocking: what `n` calls of `recv(0)` give a single
        receiver with no filters set."""
        rx, out = self._rx, []
        with contextlib.suppress(IndexError):
            for _ in range(min(n, len(rx))):
                out.append(rx.popleft())
        return out


def rx_empty(bus: can.BusABC) -> Callable[[], bool] | None:
    """A cheap "nothing received yet" test for a `BurstReceiver`, or None (then only `recv` can tell). A False
    answer means "call `recv`": filters and the rest of `recv` still apply."""
    return bus.rx_empty if isinstance(bus, BurstReceiver) else None


def waiting_frames(bus: can.BusABC) -> Callable[[int], list[can.Message]] | None:
    """For a `BurstReceiver` with no filters set, a function that takes up to `n` of the frames waiting
    without blocking: what `n` calls of `recv(0)` give a single receiver (one `can.Notifier`), draining a
    burst at a fraction of the cost. None for other buses."""
    return bus.take_waiting if isinstance(bus, BurstReceiver) and not bus.filters else None
