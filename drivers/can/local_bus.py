"""python-can interface `local`: a CAN bus between the buses of one process, with declared burst fast paths.

Registered through the `can.interface` entry point, so `can.Bus(interface="local", channel="james")` opens
it. What python-can's `virtual` does for this project, it does too: the buses of one channel name in one
process see each other's frames (their own only with `receive_own_messages`), each receiver a copy of its
own stamped with the send time (the frame's own with `preserve_timestamps`), filters apply, and a receiver
whose bounded queue (`rx_queue_size`) is full makes the send raise `CanOperationError`. Beyond that it
declares the fast paths `drivers.can.bus` names: `rx_empty` and `take_waiting` (`BurstReceiver`) and
`send_many` (`BurstSender`), which hands a burst over to each receiver's queue at once. Unlike `virtual`,
a send never waits for room in a full queue.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import threading
import time
from collections.abc import Hashable, Iterable
from typing import Any

import can

from drivers.can.bus import DequeReceiver


class _Channel:
    """The buses open on one channel name, in the order they opened (a tuple replaced on each change, so a
    sender reads it without a lock)."""

    def __init__(self) -> None:
        self.buses: tuple[LocalBus, ...] = ()


_channels: dict[Hashable, _Channel] = {}
_channels_lock = threading.Lock()


def _copied(msg: can.Message) -> can.Message:
    """What `copy.deepcopy` gives for a frame, cheaper: its own payload, every other field immutable."""
    m = copy.copy(msg)
    m.data = bytearray(msg.data)
    return m


class LocalBus(DequeReceiver, can.BusABC):
    """A CAN bus shared by every `LocalBus` of the same channel name in this process.

    :param channel: bus name (any hashable value, as for `virtual`).
    :param receive_own_messages: also receive the frames this bus sends (as `is_rx=False`).
    :param rx_queue_size: frames kept unread at most (0: no bound); a send finding the queue full
        delivers what fits and raises `CanOperationError`.
    :param preserve_timestamps: deliver each frame with its own `timestamp` (robot time, say) instead of
        the wall-clock time of sending.
    """

    def __init__(
        self,
        channel: Hashable = "channel-0",
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        preserve_timestamps: bool = False,
        **kwargs: Any,
    ):
        super().__init__(channel, can_filters=can_filters, **kwargs)
        self.channel = channel
        self.channel_info = f"local bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        # Received frames: senders append under the lock; the receiver pops without it (deque ops are atomic).
        self._rx: collections.deque[can.Message] = collections.deque()
        self._rx_ready = threading.Condition(threading.Lock())
        self._rx_limit = rx_queue_size
        self._closed = False
        with _channels_lock:
            self._link = _channels.setdefault(channel, _Channel())
            self._link.buses = (*self._link.buses, self)

    def _check_open(self) -> None:
        if self._closed:
            raise can.CanOperationError(f"local: {self.channel_info} is shut down")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        rx = self._rx
        with contextlib.suppress(IndexError):  # the common case under load: a frame is waiting
            return rx.popleft(), False
        with self._rx_ready:
            self._rx_ready.wait_for(lambda: rx or self._closed, timeout)
        self._check_open()
        with contextlib.suppress(IndexError):
            return rx.popleft(), False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver a copy of `msg` to every other bus of the channel (`timeout` is unused: a send never waits)."""
        self._deliver([msg], handed=False)

    def send_many(self, msgs: Iterable[can.Message]) -> None:
        """Deliver a burst in order, to each receiver's queue at once: the messages themselves to the first
        receiver, copies to the others (`drivers.can.bus.BurstSender`: the sender does not touch them again)."""
        self._deliver(msgs if isinstance(msgs, list) else list(msgs), handed=True)

    def _deliver(self, msgs: list[can.Message], handed: bool) -> None:
        self._check_open()
        stamp = None if self.preserve_timestamps else time.time()
        all_in = True
        for bus in self._link.buses:
            if bus is self and not self.receive_own_messages:
                continue
            if handed:
                batch, handed = msgs, False  # the first receiver takes the messages themselves
            else:
                batch = [_copied(m) for m in msgs]
            is_rx = bus is not self
            for m in batch:
                m.channel, m.is_rx = self.channel, is_rx
                if stamp is not None:
                    m.timestamp = stamp
            all_in = bus._take_in(batch) and all_in
        if not all_in:
            raise can.CanOperationError(
                f"local: could not send to one or more recipients on {self.channel_info} (a receive queue is full)"
            )

    def _take_in(self, batch: list[can.Message]) -> bool:
        """Queue what fits of `batch`; whether all of it did."""
        with self._rx_ready:
            rx = self._rx
            room = len(batch) if self._rx_limit <= 0 else max(0, self._rx_limit - len(rx))
            fits = room >= len(batch)
            if not fits:
                batch = batch[:room]
            if batch:
                rx.extend(batch)
                self._rx_ready.notify(len(batch))
        return fits

    def shutdown(self) -> None:
        """Leave the channel; a receiver waiting in `recv` gets `CanOperationError`."""
        super().shutdown()
        if self._closed:
            return
        self._closed = True
        with _channels_lock:
            self._link.buses = tuple(b for b in self._link.buses if b is not self)
            if not self._link.buses:
                del _channels[self.channel]
        with self._rx_ready:
            self._rx_ready.notify_all()
