"""A rack of emulated control cards behind one python-can bus node, as boards share one CAN segment.

`CardRack` routes received frames to the cards (`drivers.can.card.MotorCard`), ticks their 1 ms control
loop (in robot time from a simulator's world loop, or in wall time on its own thread) and sends what they
emit, stamped with robot time: each tick's frames in one `send_many` call where the bus declares it
(`drivers.can.bus.BurstSender`: the `local` and `zenoh` interfaces).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable

import can

from drivers.can import protocol as p
from drivers.can.bus import BurstSender, rx_empty, watch_faults
from drivers.can.card import CONTROL_PERIOD, MotorCard

log = logging.getLogger(__name__)


class CardRack:
    """Many cards behind one python-can bus node, as boards share one CAN segment.

    The cards run on the rack's time (seconds from its start); every frame they send is stamped
    `epoch + now`, robot time. The rack counts the frames it received and sent (a lockstep world
    reports them to its clients). It does not shut the bus down: whoever opened it does.
    """

    MAX_FRAMES_PER_TICK = 512  # keeps the control loop ticking under a flood (a real bus carries ~9/ms)
    MAX_CATCH_UP = 50  # ticks replayed after a stall before the schedule skips ahead

    def __init__(
        self, bus: can.BusABC, cards: Iterable[MotorCard], epoch: float = 0.0, skip_still: bool = False
    ) -> None:
        self.bus = bus
        self.cards = list(cards)
        self.epoch = epoch
        # skip_still: backends whose set point write is idempotent (a simulator's actuator) let a card that
        # holds still skip the control steps between its broadcasts (`next_step_due`): the same frames and set
        # points as stepping it every ms. Backends that move on every write (FollowerJoint) must not.
        self.skip_still = skip_still
        self._quiet = [-math.inf] * len(self.cards)  # per card: robot time of its next needed step
        self._touched: set[int] = set()  # cards that handled a frame since their last step
        self._index = {id(c): i for i, c in enumerate(self.cards)}
        self._rx_empty = rx_empty(bus)
        # One call per tick (or lockstep burst) where the bus declares it.
        self._send_many = bus.send_many if isinstance(bus, BurstSender) else None
        # What the wire carried (a lockstep world's barrier counts on them): a frame the bus lost on its way
        # out was not sent, one lost on its way in was received (`drivers.can.bus.ReportsFaults`).
        self.frames_received = 0
        self.frames_sent = 0
        self.frames_lost = 0  # frames the bus lost, either way
        watch_faults(bus, self._on_fault)
        self._held: list[tuple[MotorCard, can.Message]] | None = None  # `hold`: frames kept until `flush`
        self._by_address: dict[int, MotorCard] = {}
        for c in self.cards:
            if c.address in self._by_address:
                raise ValueError(f"two cards at address {c.address}")
            self._by_address[c.address] = c
        self._calls: collections.deque[Callable[[], None]] = collections.deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.skipped_ticks = 0  # real-time ticks dropped because the loop fell too far behind
        self.error: BaseException | None = None  # what ended the real-time thread, if anything

    def _on_fault(self, direction: str, msg: can.Message, copies: int) -> None:
        self.frames_lost += copies == 0
        if direction == "send":
            self.frames_sent += copies - 1  # counted once after `send`
        else:
            self.frames_received += 1 - copies  # each copy handed out is counted

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run `fn` in the rack's thread at the start of the next tick (thread-safe)."""
        self._calls.append(fn)

    def tick(self, now: float) -> None:
        """Route received frames, step every card (with `skip_still`: every card that needs it), send what
        they emit."""
        # Nothing arrived and nothing to call, the common case every ms, skips `_receive`.
        out = self._receive(now, 0.0) if self._calls or self._rx_empty is None or not self._rx_empty() else []
        if not self.skip_still:
            for card in self.cards:
                out.extend((card, m) for m in card.tick(now))
        else:
            quiet, touched = self._quiet, self._touched
            for i, card in enumerate(self.cards):
                if now < quiet[i] and i not in touched and not card.status_pending:
                    continue
                sent = card.tick(now)
                if sent:  # most steps send nothing
                    out.extend((card, m) for m in sent)
                quiet[i] = card.next_step_due(now)
            touched.clear()
        if out:
            self._send(out, now)

    def next_step(self) -> float:
        """The earliest robot time a card needs a control step (`skip_still`; else -inf: every tick)."""
        if not self.skip_still or self._touched:
            return -math.inf
        return min(self._quiet, default=math.inf)

    def service(self, now: float, timeout: float = 0.0) -> int:
        """Answer the frames received so far at `now`, without a control step (the first waited for up
        to `timeout` wall seconds); returns how many frames were taken."""
        n = self.frames_received
        self._send(self._receive(now, timeout), now)
        return self.frames_received - n

    def _receive(self, now: float, timeout: float) -> list[tuple[MotorCard, can.Message]]:
        out: list[tuple[MotorCard, can.Message]] = []
        if self._calls:
            while self._calls:
                self._calls.popleft()()
            self._touched.update(range(len(self.cards)))
        if timeout <= 0 and self._rx_empty is not None and self._rx_empty():
            return out
        recv = self.bus.recv
        for _ in range(self.MAX_FRAMES_PER_TICK):
            msg = recv(timeout)
            if msg is None:
                break
            timeout = 0.0
            self.frames_received += 1
            dst = p.destination(msg)
            if dst is None:
                continue
            targets = self.cards if dst == p.BROADCAST else (self._by_address.get(dst),)
            for card in targets:
                if card is not None:
                    self._touched.add(self._index[id(card)])
                    out.extend((card, m) for m in card.handle(msg, now))
        return out

    def get_state(self) -> dict:
        """The cards' firmware state and the rack's schedule (not its frame counters, which a lockstep
        world's clients count on and which only grow), as plain values."""
        return {
            "epoch": self.epoch,
            "cards": [c.get_state() for c in self.cards],
            "quiet": list(self._quiet),
            "touched": sorted(self._touched),
        }

    def check_state(self, state: dict) -> None:
        """ValueError unless `state` is a `get_state` of a rack of the same boards and channels."""
        boards = [(c["address"], sorted(int(ch) for ch in c["axes"])) for c in state["cards"]]
        ours = [(c.address, sorted(c.axes)) for c in self.cards]
        if boards != ours:
            raise ValueError(f"a state of boards {boards}, this rack has {ours}")

    def set_state(self, state: dict) -> None:
        """Bring back a `get_state` of a rack of the same boards (ValueError otherwise)."""
        self.check_state(state)
        for card, cs in zip(self.cards, state["cards"], strict=True):
            card.set_state(cs)
        self.epoch = state["epoch"]
        self._quiet = list(state["quiet"])
        self._touched = set(state["touched"])

    def hold(self) -> None:
        """Keep the frames the cards emit (stamped when emitted) until `flush`: a lockstep world advancing
        while every client waits hands them over in one burst, as they would have arrived by then."""
        if self._held is None:
            self._held = []

    def flush(self) -> None:
        """Send the frames kept since `hold`, in order, and stop keeping them."""
        held, self._held = self._held, None
        if held:
            self._put(held)

    def _send(self, out: list[tuple[MotorCard, can.Message]], now: float) -> None:
        """Send one tick's frames: in one `send_many` call where the bus batches, else frame by frame."""
        if not out:
            return
        stamp = self.epoch + now
        for _, msg in out:
            msg.timestamp = stamp
        if self._held is not None:
            self._held.extend(out)
            return
        self._put(out)

    def _put(self, out: list[tuple[MotorCard, can.Message]]) -> None:
        if self._send_many is not None:
            try:
                self._send_many([msg for _, msg in out])
            except can.CanError:  # which frames went before the failure is not known: every sender notes it
                for card in {id(c): c for c, _ in out}.values():
                    card.note_tx_error()
            else:
                self.frames_sent += len(out)
            return
        send = self.bus.send
        for card, msg in out:
            try:
                send(msg)
            except can.CanError:
                card.note_tx_error()
            else:
                self.frames_sent += 1

    def run_realtime(self, stop_event: threading.Event, period: float = CONTROL_PERIOD) -> None:
        """Tick every `period` wall seconds (time.monotonic) until `stop_event` is set; frames are stamped
        with the wall clock (robot time on real hardware).

        Ticks follow an absolute schedule, so they do not drift; after a stall the missed ticks
        are replayed at their scheduled times (up to MAX_CATCH_UP, then the schedule skips ahead).
        """
        self.epoch = time.time() - time.monotonic()
        next_t = time.monotonic()
        while not stop_event.is_set():
            now = time.monotonic()
            if now < next_t:
                stop_event.wait(next_t - now)
                continue
            behind = math.floor((now - next_t) / period)
            if behind > self.MAX_CATCH_UP:
                skip = behind - self.MAX_CATCH_UP
                self.skipped_ticks += skip
                next_t += skip * period
            self.tick(next_t)
            next_t += period

    def start(self) -> CardRack:
        """Run `run_realtime` on a daemon thread."""
        if self._thread is not None:
            raise RuntimeError("rack already started")
        self._stop.clear()

        def run() -> None:
            try:
                self.run_realtime(self._stop)
            except Exception as e:  # the bus went away or a backend failed: record it, stop ticking
                self.error = e
                log.exception("card rack stopped")

        self._thread = threading.Thread(target=run, name="CardRack", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout)
        self._thread = None

    def __enter__(self) -> CardRack:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
