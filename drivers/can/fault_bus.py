"""python-can interface `faulty`: any other bus, with frames dropped, delayed, duplicated or corrupted.

Registered through the `can.interface` entry point, so a config change puts faults between the
host and the cards (`bus: {interface: faulty, wrapped: {interface: zenoh, channel: icub}, drop: 0.02}`)
and python-can's tools take it too::

    python -m can.logger -i faulty -c icub --bus-kwargs wrapped_interface=zenoh drop=0.1 seed=1

The wrapped bus is opened with the project's defaults (`drivers.can.bus.make_bus`) from `wrapped`
(a mapping) and any `wrapped_<name>=` keyword (how a command line passes it); it takes this bus's
channel unless it names its own. Each frame, sent or received as `apply_to` says, goes through
these faults in turn, each drawn at its own rate from its own seeded random stream (so changing
one rate does not move the others' choices, and one seed replays the same faults on the same
traffic):

* `drop`: the frame is lost (nothing else happens to it);
* `corrupt`: `flip_bits` distinct bits of its payload are flipped (frames without data are left alone);
* `truncate`: its payload is cut to a random shorter length (`dlc` follows; FD frames keep a valid FD length);
* `duplicate`: it is delivered twice;
* `delay`: it is held back `delay_time` seconds (a number, or `[min, max]` drawn uniformly) and
  delivered later. With `reorder: false` (the default) later frames queue behind it, so order is
  kept, as in a congested link; with `reorder: true` they overtake it.

Held frames keep their timestamps. A held outgoing frame is sent by a background thread when due;
`shutdown` sends those still held before it shuts the wrapped bus down. What the bus did is counted
in `stats` (`stats.send`, `stats.recv`); who counts frames (a lockstep world and its clients) hears of
each frame lost or doubled as it happens (`drivers.can.bus.ReportsFaults`).
"""

from __future__ import annotations

import copy
import heapq
import itertools
import logging
import math
import os
import random
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.can.bus import BurstSender, FaultWatcher, rx_empty, waiting_frames

log = logging.getLogger(__name__)

DIRECTIONS = ("send", "recv")
FAULTS = ("drop", "corrupt", "truncate", "dup", "delay")
APPLY_TO = ("both", "send", "recv")
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
# python-can's own settings, which its tools, a config file or an environment variable may add to
# any bus's config: they belong to the wrapped bus, which gets them unless it sets them itself.
FORWARDED = (
    "bitrate",
    "data_bitrate",
    "fd",
    "timing",
    "state",
    "single_handle",
    "receive_own_messages",
    "preserve_timestamps",
)


@dataclass
class FaultCounts:
    """What the fault stage did to the frames of one direction."""

    frames: int = 0  # frames that went through it
    dropped: int = 0
    delayed: int = 0
    duplicated: int = 0
    corrupted: int = 0  # frames with payload bits flipped
    truncated: int = 0
    errors: int = 0  # held frames that the wrapped bus failed to send when due

    @property
    def delivered(self) -> int:
        """Frames passed on (held ones included): each kept frame once, a duplicated one twice."""
        return self.frames - self.dropped + self.duplicated


@dataclass
class FaultStats:
    send: FaultCounts = field(default_factory=FaultCounts)
    recv: FaultCounts = field(default_factory=FaultCounts)


def _fail(what: str) -> can.CanInitializationError:
    return can.CanInitializationError(f"faulty: {what}")


def _rate(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise _fail(f"{name} must be a rate in [0, 1], got {value!r}")
    return float(value)


def _seconds(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise _fail(f"{name} must be seconds >= 0, got {value!r}")
    return float(value)


def _delay_range(value: Any) -> tuple[float, float]:
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != 2:
            raise _fail(f"delay_time must be seconds or [min, max] seconds, got {value!r}")
        lo, hi = _seconds("delay_time[0]", value[0]), _seconds("delay_time[1]", value[1])
        if lo > hi:
            raise _fail(f"delay_time must be [min, max] with min <= max, got {list(value)!r}")
        return lo, hi
    t = _seconds("delay_time", value)
    return t, t


class _Faults:
    """The seeded fault decisions of one direction."""

    def __init__(self, bus: FaultBus, direction: str, counts: FaultCounts, seed: int):
        self.bus = bus
        self.counts = counts
        # One stream per fault: string seeds hash the same in every process (sha512, not hash()).
        self.rng = {f: random.Random(f"{seed}/{direction}/{f}") for f in FAULTS}

    def apply(self, msg: can.Message, now: float) -> list[tuple[float, can.Message]]:
        """(when due, frame) for what becomes of `msg`: nothing, itself, or two copies."""
        bus, counts, rng = self.bus, self.counts, self.rng
        counts.frames += 1
        if bus.drop and rng["drop"].random() < bus.drop:
            counts.dropped += 1
            return []
        out = msg
        if bus.corrupt and rng["corrupt"].random() < bus.corrupt and msg.data:
            out = self._flipped(out, rng["corrupt"])
            counts.corrupted += 1
        if bus.truncate and rng["truncate"].random() < bus.truncate and msg.data:
            out = self._truncated(out, rng["truncate"])
            counts.truncated += 1
        copies = 1
        if bus.duplicate and rng["dup"].random() < bus.duplicate:
            copies = 2
            counts.duplicated += 1
        due = now
        if bus.delay and rng["delay"].random() < bus.delay:
            lo, hi = bus.delay_time
            due = now + (lo if lo == hi else rng["delay"].uniform(lo, hi))
            counts.delayed += 1
        if out is msg:
            out = copy.copy(msg)  # never hand on the caller's own object
        return [(due, out if i == 0 else copy.copy(out)) for i in range(copies)]

    def _flipped(self, msg: can.Message, rng: random.Random) -> can.Message:
        data = bytearray(msg.data)
        for bit in rng.sample(range(8 * len(data)), min(self.bus.flip_bits, 8 * len(data))):
            data[bit // 8] ^= 1 << (bit % 8)
        out = copy.copy(msg)
        out.data = data
        return out

    @staticmethod
    def _truncated(msg: can.Message, rng: random.Random) -> can.Message:
        n = len(msg.data)
        lengths = [k for k in FD_LENGTHS if k < n] if msg.is_fd else list(range(n))
        keep = rng.choice(lengths)
        out = copy.copy(msg)
        out.data = bytearray(msg.data[:keep])
        out.dlc = keep
        return out


class FaultBus(can.BusABC):
    """Another bus (`wrapped`) behind seeded frame faults; see the module docstring.

    :param channel: the wrapped bus's channel unless `wrapped` names one.
    :param wrapped: the wrapped bus's config, as for `make_bus` (`interface` required).
    :param drop: rate of frames lost.
    :param delay: rate of frames held back `delay_time` seconds.
    :param delay_time: seconds a held frame waits: a number, or `[min, max]` drawn uniformly.
    :param reorder: let later frames overtake a held one (default: they queue behind it).
    :param duplicate: rate of frames delivered twice.
    :param corrupt: rate of frames with `flip_bits` payload bits flipped.
    :param flip_bits: bits flipped in a corrupted frame (at most its payload's bits).
    :param truncate: rate of frames cut to a shorter payload.
    :param apply_to: `both` (default), `send` or `recv`: which frames the faults hit.
    :param seed: seeds the faults (default: a random one, kept in `seed` to replay a run).
    """

    def __init__(
        self,
        channel: Any = None,
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        wrapped: Mapping[str, Any] | None = None,
        drop: float = 0.0,
        delay: float = 0.0,
        delay_time: float | Sequence[float] = 0.01,
        reorder: bool = False,
        duplicate: float = 0.0,
        corrupt: float = 0.0,
        flip_bits: int = 1,
        truncate: float = 0.0,
        apply_to: str = "both",
        seed: int | None = None,
        **kwargs: Any,
    ):
        self.drop = _rate("drop", drop)
        self.delay = _rate("delay", delay)
        self.duplicate = _rate("duplicate", duplicate)
        self.corrupt = _rate("corrupt", corrupt)
        self.truncate = _rate("truncate", truncate)
        self.delay_time = _delay_range(delay_time)
        if not isinstance(reorder, bool):
            raise _fail(f"reorder must be true or false, got {reorder!r}")
        self.reorder = reorder
        if isinstance(flip_bits, bool) or not isinstance(flip_bits, int) or flip_bits < 1:
            raise _fail(f"flip_bits must be an integer >= 1, got {flip_bits!r}")
        self.flip_bits = flip_bits
        if apply_to not in APPLY_TO:
            raise _fail(f"apply_to must be one of {', '.join(APPLY_TO)}, got {apply_to!r}")
        self.apply_to = apply_to
        if seed is None:
            seed = int.from_bytes(os.urandom(4), "little")
        elif isinstance(seed, bool) or not isinstance(seed, int):
            raise _fail(f"seed must be an integer, got {seed!r}")
        self.seed = seed
        wrapped_cfg = self._wrapped_config(channel, wrapped, kwargs)

        from drivers.can.bus import make_bus  # here: drivers.can.bus names this module's interface

        self.wrapped = make_bus(wrapped_cfg)
        channel = channel if channel is not None else wrapped_cfg.get("channel")
        try:
            super().__init__(channel, can_filters=can_filters)
        except BaseException:
            self.wrapped.shutdown()
            raise
        self.channel = channel
        self._can_protocol = self.wrapped.protocol
        self.stats = FaultStats()
        counts = {"send": self.stats.send, "recv": self.stats.recv}
        self._faults = {d: _Faults(self, d, counts[d], seed) for d in DIRECTIONS if apply_to in ("both", d)}
        rates = ", ".join(f"{n}={getattr(self, n):g}" for n in ("drop", "delay", "duplicate", "corrupt", "truncate"))
        self.channel_info = f"faulty {self.wrapped.channel_info} ({rates}, apply_to={apply_to}, seed={seed})"
        self._order = itertools.count()
        # Held outgoing frames: a heap of (due, order, frame), sent by `_tx_thread` when due.
        self._tx_cond = threading.Condition()
        self._tx_held: list[tuple[float, int, can.Message]] = []
        self._tx_last_due = 0.0
        self._tx_stop = False
        self._tx_thread: threading.Thread | None = None
        # Received frames not yet handed out (held ones and a duplicate's second copy).
        self._rx_lock = threading.Lock()
        self._rx_held: list[tuple[float, int, can.Message]] = []
        self._rx_last_due = 0.0
        self._watchers: list[FaultWatcher] = []
        # The wrapped bus's burst fast paths, looked up once (a Protocol isinstance costs microseconds); this bus
        # receives in bursts only where the wrapped one does (a method set to None is not there for `isinstance`).
        self._wrapped_send_many = self.wrapped.send_many if isinstance(self.wrapped, BurstSender) else None
        self._wrapped_rx_empty = rx_empty(self.wrapped)
        self._wrapped_waiting = waiting_frames(self.wrapped)
        if self._wrapped_rx_empty is None or self._wrapped_waiting is None:
            self.rx_empty = self.take_waiting = None  # type: ignore[assignment]

    def watch_faults(self, watcher: FaultWatcher) -> None:
        """`watcher(direction, frame, copies)` for each frame lost (0 copies) or doubled (2), from the thread
        that sent or received it (`drivers.can.bus.ReportsFaults`)."""
        self._watchers = [*self._watchers, watcher]  # copy on write: senders iterate unlocked

    def unwatch_faults(self, watcher: FaultWatcher) -> None:
        self._watchers = [w for w in self._watchers if w != watcher]

    def _tell(self, direction: str, msg: can.Message, copies: int) -> None:
        for watcher in self._watchers:
            watcher(direction, msg, copies)

    @staticmethod
    def _wrapped_config(channel: Any, wrapped: Mapping[str, Any] | None, kwargs: dict[str, Any]) -> dict[str, Any]:
        if wrapped is not None and not isinstance(wrapped, Mapping):
            raise _fail(f"wrapped must be a mapping (the wrapped bus's config), got {wrapped!r}")
        cfg = dict(wrapped or {})
        for key, value in kwargs.items():
            if key.startswith("wrapped_") and len(key) > len("wrapped_"):
                cfg.setdefault(key.removeprefix("wrapped_"), value)
            elif key in FORWARDED:
                cfg.setdefault(key, value)
            else:
                raise _fail(
                    f"unknown parameter {key!r} (the wrapped bus's own settings go in wrapped= or as wrapped_{key}=)"
                )
        if "interface" not in cfg:
            raise _fail("wrapped needs an interface (wrapped={'interface': 'virtual', ...} or wrapped_interface=...)")
        if channel is not None:
            cfg.setdefault("channel", channel)
        return cfg

    # ------------------------------------------------------------------ sending
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("faulty: send on a bus that is shut down")
        faults = self._faults.get("send")
        if faults is None:
            self.wrapped.send(msg, timeout)
            return

        def one_by_one(frames: list[can.Message]) -> None:
            for out in frames:
                self.wrapped.send(out, timeout)

        with self._tx_cond:
            self._through_faults(faults, (msg,), one_by_one)

    def _through_faults(
        self, faults: _Faults, msgs: Iterable[can.Message], send: Callable[[list[can.Message]], None]
    ) -> None:
        """`msgs` through the send faults (lock held): what passes at once goes to `send`, in order; a held frame
        to the heap of `_send_held` (the frames before it sent first, so that order is kept)."""
        now = time.monotonic()
        ready: list[can.Message] = []
        for msg in msgs:
            outs = faults.apply(msg, now)
            if len(outs) != 1:
                self._tell("send", msg, len(outs))
            for due, out in outs:
                if not self.reorder:
                    due = max(due, self._tx_last_due)
                    self._tx_last_due = due
                if due <= now and (self.reorder or not self._tx_held):
                    ready.append(out)
                    continue
                if ready:
                    send(ready)
                    ready = []
                heapq.heappush(self._tx_held, (due, next(self._order), out))
                self._start_tx_thread()
                self._tx_cond.notify()
        if ready:
            send(ready)

    def _start_tx_thread(self) -> None:
        if self._tx_thread is None:
            self._tx_thread = threading.Thread(target=self._send_held, name=f"faulty-{self.channel}", daemon=True)
            self._tx_thread.start()

    def _send_held(self) -> None:
        with self._tx_cond:
            while not self._tx_stop:
                now = time.monotonic()
                while self._tx_held and self._tx_held[0][0] <= now:
                    self._send_now(heapq.heappop(self._tx_held)[2])
                wait = self._tx_held[0][0] - time.monotonic() if self._tx_held else None
                self._tx_cond.wait(wait if wait is None or wait > 0 else 0)

    def _send_now(self, msg: can.Message) -> None:
        try:
            self.wrapped.send(msg)
        except can.CanError as e:
            self.stats.send.errors += 1
            log.warning("faulty %s: a held frame was not sent: %s", self.channel, e)

    def flush_tx_buffer(self) -> None:
        """Discard the held outgoing frames, and what the wrapped bus has queued."""
        with self._tx_cond:
            self._tx_held.clear()
        self.wrapped.flush_tx_buffer()

    # ------------------------------------------------------------------ receiving
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        faults = self._faults.get("recv")
        if faults is None:
            return self.wrapped.recv(timeout), False
        deadline = None if timeout is None else time.monotonic() + timeout
        polled = False
        while True:
            now = time.monotonic()
            with self._rx_lock:
                if self._rx_held and self._rx_held[0][0] <= now:
                    return heapq.heappop(self._rx_held)[2], False
                next_due = self._rx_held[0][0] if self._rx_held else None
            if polled and deadline is not None and now >= deadline:
                return None, False
            waits = [t - now for t in (deadline, next_due) if t is not None]
            msg = self.wrapped.recv(max(0.0, min(waits)) if waits else None)
            polled = msg is None  # a frame in hand: look for more before giving up
            if msg is not None:
                self._take_in(faults, msg)

    def _take_in(self, faults: _Faults, msg: can.Message) -> None:
        with self._rx_lock:
            outs = faults.apply(msg, time.monotonic())
            if len(outs) != 1:
                self._tell("recv", msg, len(outs))
            for due, out in outs:
                if not self.reorder:
                    due = max(due, self._rx_last_due)
                    self._rx_last_due = due
                heapq.heappush(self._rx_held, (due, next(self._order), out))

    # ------------------------------------------------------------------ bursts (`drivers.can.bus`)
    def send_many(self, msgs: Iterable[can.Message]) -> None:
        """A burst in order, each frame through the faults as `send` takes it: what passes at once goes on in
        one call of the wrapped bus's `send_many` where it declares one (`BurstSender`)."""
        faults, send_many = self._faults.get("send"), self._wrapped_send_many
        if send_many is None:
            for msg in msgs:
                self.send(msg)
            return
        if self._is_shutdown:
            raise can.CanOperationError("faulty: send on a bus that is shut down")
        if faults is None:
            send_many(msgs)
            return
        with self._tx_cond:
            self._through_faults(faults, msgs, send_many)

    def rx_empty(self) -> bool:
        """Whether no frame waits (False, "call `recv`", where a frame is held)."""
        return not self._rx_held and self._wrapped_rx_empty()

    def take_waiting(self, n: int) -> list[can.Message]:
        """Up to `n` frames that are due, each received frame through the faults, without blocking: what `n`
        calls of `recv(0)` give (only where the wrapped bus declares `take_waiting`, `BurstReceiver`)."""
        take, faults = self._wrapped_waiting, self._faults.get("recv")
        if faults is None:
            return take(n)
        for msg in take(n):
            self._take_in(faults, msg)
        out: list[can.Message] = []
        now = time.monotonic()
        with self._rx_lock:
            held = self._rx_held
            while held and held[0][0] <= now and len(out) < n:
                out.append(heapq.heappop(held)[2])
        return out

    # ------------------------------------------------------------------ the rest
    @property
    def state(self) -> can.BusState:
        return self.wrapped.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.wrapped.state = new_state

    def shutdown(self) -> None:
        """Send the frames still held, then shut the wrapped bus down."""
        if self._is_shutdown:
            return
        super().shutdown()
        with self._tx_cond:
            self._tx_stop = True
            self._tx_cond.notify()
        if self._tx_thread is not None:
            self._tx_thread.join()
        with self._tx_cond:
            while self._tx_held:
                self._send_now(heapq.heappop(self._tx_held)[2])
        self.wrapped.shutdown()
