"""Turns: the threads that share one robot run one at a time, in a fixed order, so that a run does not depend
on thread scheduling; and the cancel that ends every wait in a robot's time.

A robot whose time advances only while its threads wait (a lockstep simulator behind `drivers.clock.Clock`,
the direct robot of `confsm.envs.direct`) schedules them with `Turns`. The thread that made it, and the
threads started inside `fork(n)` that enter `participant(key)`, are the participants. One of them runs at a
time; when it waits, the ready participant with the smallest key runs next; when none is ready, the robot is
told (`_stalled`): the lockstep clock announces what they wait for to the world, the direct robot advances its
world to the earliest deadline. A subclass says when a wait has ended (`_due`) and what a stall does.

`cancel(reason)` is for a robot that is gone: its time has stopped, so no wait in it would end. Every wait,
now and from then on, raises instead (`Cancelled`, or the error the canceller names).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

ErrorFactory = Callable[[str], BaseException]


class Cancelled(RuntimeError):
    """A wait in a robot's time was cancelled (the robot is gone); the message says why."""


def _never() -> bool:
    return False


class Waits:
    """The condition that the waits in one robot's time block on, and their cancel."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._cancelled: tuple[str, ErrorFactory] | None = None

    def cancel(self, reason: str, error: ErrorFactory = Cancelled) -> None:
        """End every wait, now and from then on, by raising `error(reason)` (the first cancel stands).
        Safe from any thread."""
        with self._cond:
            if self._cancelled is None:
                self._cancelled = (reason, error)
            self._cond.notify_all()

    def _check_cancelled(self) -> None:
        """Raise the cancel's error if there was one (lock held: called before each wait)."""
        if self._cancelled is not None:
            reason, error = self._cancelled
            raise error(reason)


@dataclass
class Wait:
    """What a blocked participant waits for."""

    until: float | None  # a time (in the subclass's terms); None: none
    ready: Callable[[], bool] = _never  # something else that ends the wait (a reply, a frame)
    cameras: tuple[str, ...] = ()  # the cameras whose frames `ready` looks for
    key: str = ""  # the participant's, set when it waits
    timed_out: bool = False  # its wall-time timeout passed: it runs next, to give up

    @property
    def holds(self) -> bool:
        """Waits for something the robot gives at the current time (a reply): the robot must not advance."""
        return self.until is None and not self.cameras


class Turns(Waits):
    """Participant threads of one robot taking turns (module docstring); `TaskThreads` of `confsm.core.env`.

    Subclasses implement `_due` and `_stalled`, may override `_taking_turns` and `_woken`, and block a
    participant with `_wait_turn` (holding `_cond`). `poll` is how often (wall s) a waiting participant wakes
    to call `_woken` (None: only when told).
    """

    poll: float | None = None

    def __init__(self) -> None:
        super().__init__()
        me = threading.get_ident()
        self._members: dict[int, str] = {me: ""}  # participant threads: ident -> key
        self._holder: int | None = me  # the participant whose turn it is
        self._waits: dict[int, Wait] = {}  # participants blocked in a wait
        self._ready: dict[int, str] = {}  # participants that joined (or took their turn back) and wait for it
        self._joining = 0  # participants announced by `fork` that have not joined yet

    # ------------------------------------------------------------ what the robot says (subclasses)

    def _taking_turns(self) -> bool:
        """Whether the participants take turns now (a free-running robot: every thread runs as it likes)."""
        return True

    def _due(self, w: Wait) -> bool:
        """Whether the wait `w` has ended (lock held)."""
        raise NotImplementedError

    def _stalled(self) -> int | None:
        """Nobody can run (lock held): tell the robot, or advance it and return the participant that runs."""
        raise NotImplementedError

    def _woken(self) -> None:
        """A waiting participant woke (lock held)."""

    # ------------------------------------------------------------ scheduling (lock held)

    def _schedule(self) -> None:
        """Hand the turn to the ready participant with the smallest key, or stall.

        While a participant waits for a reply (`Wait.holds`) nobody runs, so the order of the threads never
        depends on how fast the robot answers.
        """
        if not self._taking_turns() or self._holder is not None or self._joining:
            return
        best: tuple[str, int] | None = None
        for ident, w in self._waits.items():
            if self._due(w):
                if best is None or w.key < best[0]:
                    best = (w.key, ident)
            elif w.holds:
                self._stalled()
                return
        for ident, key in self._ready.items():
            if best is None or key < best[0]:
                best = (key, ident)
        holder = self._stalled() if best is None else best[1]
        if holder is not None:
            self._holder = holder
            self._cond.notify_all()

    def _participates(self) -> bool:
        return threading.get_ident() in self._members

    def _wait_turn(self, w: Wait, deadline: float = math.inf) -> None:
        """Block the calling participant in `w` until it has the turn again; past `deadline` (monotonic s)
        the wait is due as timed out."""
        me = threading.get_ident()
        w.key = self._members[me]
        self._waits[me] = w
        if self._holder == me:
            self._holder = None
        self._schedule()
        try:
            self._until_turn(me, deadline, w)
        finally:
            del self._waits[me]

    def _until_turn(self, me: int, deadline: float = math.inf, w: Wait | None = None) -> None:
        while self._holder != me:
            self._check_cancelled()
            left = deadline - time.monotonic()
            if left <= 0 and w is not None and not w.timed_out:
                w.timed_out = True
                self._schedule()
                continue
            if left <= 0:
                nap = self.poll
            elif self.poll is None:
                nap = None if math.isinf(left) else left
            else:
                nap = max(min(left, self.poll), 0.001)
            self._cond.wait(nap)
            self._woken()

    def _join(self, me: int, key: str, joined: int) -> None:
        """Become a participant (again) with `key` and wait for the turn."""
        self._joining -= joined
        self._members[me] = key
        self._ready[me] = key
        if not self._taking_turns():
            self._holder = me
        self._schedule()
        try:
            self._until_turn(me)
        finally:
            del self._ready[me]

    # ------------------------------------------------------------ participant threads

    @contextlib.contextmanager
    def fork(self, n: int) -> Iterator[None]:
        """The calling participant hands its turn to `n` threads started in the block, each inside
        `participant(key)`; it takes its turn back when the block ends (after they finished)."""
        me = threading.get_ident()
        with self._cond:
            key = self._members.pop(me, None)  # None: not a participant, it takes no turn back
            self._joining += n
            if self._holder == me:
                self._holder = None
        try:
            yield
        finally:
            if key is not None:
                with self._cond:
                    self._join(me, key, joined=0)

    @contextlib.contextmanager
    def participant(self, key: str) -> Iterator[None]:
        """Run the block as a participant that `fork` announced; threads take turns in order of `key`."""
        me = threading.get_ident()
        try:
            with self._cond:
                self._join(me, key, joined=1)
            yield
        finally:
            with self._cond:
                del self._members[me]
                if self._holder == me:
                    self._holder = None
                self._schedule()
