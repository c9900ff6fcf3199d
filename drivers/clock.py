"""Robot time: the `<robot>/clock` ticks over Zenoh, the wall clock for a real robot, and the lockstep client.

Robot time is absolute seconds (a simulator's epoch is the wall time at its start, or configured), so
frames, logs and run folders line up with the rest of the world; on a real robot it is the wall clock.
Everything that waits in robot time goes through a clock (`RobotTime`): sleeping until a time, and
waiting for a reply, an encoder broadcast or a camera frame (`wait_for`). Timeouts are wall seconds,
so nothing hangs when the robot stops; a robot known to be gone cancels the clock (`cancel`), and every
wait in it raises at once.

With a simulator in lockstep (`drivers.lockstep` has the protocol) the `Clock` is also the client that
tells the world what the learner waits for, and it runs the learner's threads one at a time, in a
fixed order of their keys (`drivers.turns.Turns`), so that a run is the same whatever the thread scheduling.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import zenoh

from drivers.liveliness import declare_alive
from drivers.lockstep import CLIENT_PREFIX, TIME_TOLERANCE, Announcement, reached, sync_key
from drivers.teardown import Closing
from drivers.turns import Cancelled, ErrorFactory, Turns, Wait, Waits

log = logging.getLogger(__name__)

# Robot time, stop number, CAN frames the cards sent and camera frames published so far, flags, and of those the
# ones sent during the advance that ended at this stop (stamped after the previous stop).
_TICK = struct.Struct("<dQQQBII")
_LOCKSTEP = 1
_PACED = 2  # a lockstep world running free because no lockstep client is attached (`sim.sync: auto`)
_LOST = 4  # a stop at the same time: the world answered every frame but its bus lost some (`Tick.lost`)
HELLO_PERIOD = 0.2  # wall s between announcements of a client that has seen no tick yet
BARRIER_TIMEOUT = 1.0  # wall s a tick waits for the frames it counts before it is applied anyway


def clock_key(robot: str) -> str:
    return f"{robot}/clock"


class ClockTimeout(TimeoutError):
    """The robot's clock did not reach a time (or did not tick at all) within a wall-time timeout."""


class RobotTime(Protocol):
    """What the HAL needs of a clock: robot time, and waiting in it."""

    lockstep: bool = False  # whether the robot advances only while its clients wait (a lockstep simulator)

    def now(self) -> float: ...

    def sleep_until(self, t: float, timeout: float | None = None) -> float: ...

    def wait_for(
        self, ready: Callable[[], bool], timeout: float, until: float | None = None, cameras: Iterable[str] = ()
    ) -> bool: ...

    def notify(self) -> None: ...

    def count(self, sent: int = 0, received: Sequence[float] = (), images: Sequence[float] = ()) -> None: ...

    def track(self, can: bool = False, cameras: bool = False) -> None: ...

    def cancel(self, reason: str, error: ErrorFactory = Cancelled) -> None:
        """Every wait, now and from then on, raises `error(reason)`: the robot is gone (its time has stopped)."""


@dataclass(frozen=True)
class Tick:
    time: float
    seq: int = 0
    frames: int = 0  # CAN frames the cards had sent when the tick was published
    images: int = 0  # camera frames the robot had published then
    lockstep: bool = False
    paced: bool = False  # a lockstep world between clients, paced at its realtime factor: not a stop
    burst: int = 0  # of `frames`, those the cards sent during the advance to this stop (`lost`: since the last)
    burst_images: int = 0  # of `images`, those published during the advance
    # No advance: while a client waited for a reply the world answered every frame it received, and its bus lost
    # a frame meanwhile (a query or a reply): what a waiter holds for at this time is not coming.
    lost: bool = False

    def encode(self) -> bytes:
        flags = (_LOCKSTEP if self.lockstep else 0) | (_PACED if self.paced else 0) | (_LOST if self.lost else 0)
        return _TICK.pack(self.time, self.seq, self.frames, self.images, flags, self.burst, self.burst_images)

    @classmethod
    def decode(cls, data: bytes) -> Tick:
        t, seq, frames, images, flags, burst, burst_images = _TICK.unpack(data)
        lockstep, paced, lost = bool(flags & _LOCKSTEP), bool(flags & _PACED), bool(flags & _LOST)
        return cls(t, seq, frames, images, lockstep, paced, burst, burst_images, lost)


class ClockPublisher(Closing):
    """Publishes ticks on `<robot>/clock`; a lost free-running tick only delays sleepers to the next one."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._pub = session.declare_publisher(
            clock_key(robot), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )

    def publish(
        self,
        t: float,
        seq: int = 0,
        frames: int = 0,
        images: int = 0,
        lockstep: bool = False,
        paced: bool = False,
        burst: int = 0,
        burst_images: int = 0,
        lost: bool = False,
    ) -> None:
        self._pub.put(Tick(t, seq, frames, images, lockstep, paced, burst, burst_images, lost).encode())

    def close(self) -> None:
        self._pub.undeclare()


class WallClockPublisher(Closing):
    """For a real robot without a simulator: publishes `time.time()` every `period` wall seconds from a thread."""

    def __init__(self, session: zenoh.Session, robot: str, period: float = 0.01):
        self._pub = ClockPublisher(session, robot)
        self._period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{robot}-wallclock", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._pub.publish(time.time())
            self._stop.wait(self._period)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._pub.close()


class Clock(Turns, Closing):
    """Robot time from `<robot>/clock`; in lockstep also the client that lets the world advance.

    `now()` waits up to `first_timeout` wall seconds for the first tick, then raises ClockTimeout.
    In lockstep only *participant* threads may wait (`drivers.turns.Turns`: the thread that made the clock,
    and the threads started inside `fork(n)` that enter `participant(key)`); when none is ready, the world
    is told what they wait for. A free-running robot needs none of this and any thread may wait.
    """

    poll = HELLO_PERIOD  # a waiting participant also looks at the tick barrier's timeout this often

    def __init__(self, session: zenoh.Session, robot: str, first_timeout: float = 10.0, name: str = "learner"):
        super().__init__()
        self.robot = robot
        self.first_timeout = first_timeout
        self.client = f"{name}-{uuid.uuid4().hex[:8]}"
        self._t: float | None = None
        self._seq = -1
        self._lockstep = False
        self._pending: Tick | None = None  # a lockstep tick waiting for the cards' frames
        self._pending_since = 0.0
        self._sent = 0  # CAN frames the host sent
        # Lockstep: CAN frames from the cards and camera frames that arrived stamped after the latest tick
        # taken (what the next tick's burst counts: frames of earlier stops, or from before this client's bus
        # and cameras opened, never count; a client joining a running world waits for nothing it cannot get).
        self._fresh = 0
        self._fresh_images = 0
        self._here = 0  # CAN frames from the cards stamped at the latest tick's time that arrived after it (replies)
        self._give_up = False  # a `Tick.lost` came while a participant ran: its next wait, if a hold, gives up
        self._can = self._cams = False  # whether the tick barrier counts CAN frames, camera frames
        self.barrier_timeouts = 0
        self._number = 0
        self._last: tuple | None = None  # the last announcement's content
        self._hello_at = 0.0
        self._closed = False
        self._announce = session.declare_publisher(sync_key(robot, self.client), express=True)
        self._token = declare_alive(session, robot, CLIENT_PREFIX + self.client)
        self._sub = session.declare_subscriber(clock_key(robot), self._on_tick)
        self._say(force=True)

    # ------------------------------------------------------------ ticks in, announcements out

    def _on_tick(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if len(data) != _TICK.size:  # skip it: a malformed publisher must not stop the clock's readers
            log.warning("%s: skipped a %d-byte tick (a tick is %d bytes)", clock_key(self.robot), len(data), _TICK.size)
            return
        tick = Tick.decode(data)
        if tick.paced:  # no lockstep client attached yet: our announcements attach us, the next tick is a stop
            return
        with self._cond:
            if not tick.lockstep:
                self._lockstep = False
                self._t = tick.time
                self._cond.notify_all()
                return
            if tick.seq < self._seq or (self._pending is not None and tick.seq < self._pending.seq):
                return
            if tick.seq == self._seq and self._pending is None:
                if self._holder is None:  # the world asks again (it missed us, or we joined late)
                    self._say(force=True)
                return
            if self._pending is None or tick.seq > self._pending.seq:  # a tick asked again keeps its wait
                self._pending, self._pending_since = tick, time.monotonic()
            self._apply()

    def _apply(self, force: bool = False) -> None:
        """Take the pending tick once the frames it counts (CAN, camera: other channels than the tick's)
        have arrived; lock held."""
        tick = self._pending
        if tick is None:
            return
        if tick.lost:  # the frames it counts are the replies at the current time
            behind = self._can and self._here < tick.burst
        else:
            behind = self._t is not None and (
                (self._can and self._fresh < tick.burst) or (self._cams and self._fresh_images < tick.burst_images)
            )
        if behind and not force:
            return
        if behind:
            self.barrier_timeouts += 1
            log.warning(
                "%s: tick %d: the cards sent %d CAN and %d camera frames since the last stop, %d and %d arrived "
                "within %g s",
                clock_key(self.robot),
                tick.seq,
                tick.burst,
                tick.burst_images,
                self._fresh,
                self._fresh_images,
                BARRIER_TIMEOUT,
            )
        self._fresh = self._fresh_images = self._here = 0
        self._pending = None
        self._t, self._seq, self._lockstep = tick.time, tick.seq, True
        if tick.lost:
            self._lost_reply()
        self._cond.notify_all()
        self._schedule()

    def _lost_reply(self) -> None:
        """A `Tick.lost`: the holds in progress give up (as if their timeout had passed; the caller asks again),
        or, while a participant runs, its next wait if that is a hold. Lock held."""
        holds = [w for w in self._waits.values() if w.holds and not w.timed_out]
        for w in holds:
            w.timed_out = True
        self._give_up = not holds and self._holder is not None

    # ------------------------------------------------------------ turns in lockstep (`Turns`)

    def _taking_turns(self) -> bool:
        return self._lockstep

    def _due(self, w: Wait) -> bool:
        return w.timed_out or w.ready() or (w.until is not None and reached(self._t, w.until))

    def _stalled(self) -> None:
        """The world goes on once it hears what the participants wait for (it ticks when it has)."""
        self._say()

    def _woken(self) -> None:
        self._check_barrier()

    def _say(self, force: bool = False) -> None:
        """Announce what the blocked participants wait for (lock held; the put does not call back here)."""
        if self._closed:
            return
        waits = list(self._waits.values())
        hold = any(w.holds and not w.timed_out for w in waits)
        untils = [w.until for w in waits if w.until is not None]
        cameras = tuple(sorted({c for w in waits for c in w.cameras}))
        content = (self._seq, self._sent, hold, min(untils, default=math.inf), cameras)
        if content == self._last and not force:
            return
        self._last = content
        self._number += 1
        self._hello_at = time.monotonic()
        self._announce.put(Announcement(self.client, self._number, *content).encode())

    # ------------------------------------------------------------ hooks for the HAL

    def count(self, sent: int = 0, received: Sequence[float] = (), images: Sequence[float] = ()) -> None:
        """CAN frames the host sent; the robot-time stamps of frames from the cards it has fully processed
        and of camera frames that arrived (a lockstep tick is applied once those of its advance are here)."""
        with self._cond:
            self._sent += sent
            if self._t is not None:
                after, here = self._t + TIME_TOLERANCE, self._t - TIME_TOLERANCE
                for s in received:
                    if s > after:
                        self._fresh += 1
                    elif s >= here:
                        self._here += 1
                self._fresh_images += sum(1 for s in images if s > after)
            if not self._lockstep:
                if images:
                    self._cond.notify_all()
            elif self._pending is not None:
                self._apply()

    def track(self, can: bool = False, cameras: bool = False) -> None:
        """Count this client's CAN frames from the cards / camera frames in the tick barrier (the HAL's
        bus reader and camera subscribers say so when they start)."""
        with self._cond:
            self._can |= can
            self._cams |= cameras

    def notify(self) -> None:
        """Something a waiter may be waiting for arrived (a reply, a frame): look again."""
        with self._cond:
            if not self._lockstep:
                self._cond.notify_all()
            elif any(w.holds for w in self._waits.values()):
                # Only a hold can end between ticks: a frame or deadline counts once its tick is here.
                self._schedule()

    # ------------------------------------------------------------ time

    @property
    def lockstep(self) -> bool:
        """Whether the robot runs in lockstep with this client (known once a tick arrived)."""
        self.now()
        return self._lockstep

    def _wait_first(self, timeout: float) -> float:
        """Latest time, waiting up to `timeout` for the first tick; called with the condition held."""
        deadline = time.monotonic() + timeout
        while self._t is None:
            self._check_cancelled()
            left = deadline - time.monotonic()
            if left <= 0:
                raise ClockTimeout(f"no time on {clock_key(self.robot)} within {timeout:g} s (is the robot up?)")
            if time.monotonic() - self._hello_at >= HELLO_PERIOD:
                self._say(force=True)  # the world may have started after our first announcement
            self._cond.wait(min(left, HELLO_PERIOD))
        return self._t

    def now(self) -> float:
        """The robot time of the latest tick (seconds)."""
        with self._cond:
            return self._wait_first(self.first_timeout)

    def wait_for(
        self, ready: Callable[[], bool], timeout: float, until: float | None = None, cameras: Iterable[str] = ()
    ) -> bool:
        """Block until `ready()` or robot time reaches `until`; False after `timeout` wall seconds.

        `cameras` names the cameras whose frames `ready` looks for (a lockstep world stops after such a
        frame); with neither `until` nor `cameras`, what is awaited comes at the current robot time.
        """
        cameras = tuple(cameras)
        deadline = time.monotonic() + timeout
        with self._cond:
            self._wait_first(min(timeout, self.first_timeout))
            if ready() or (until is not None and reached(self._t, until)):
                return True
            if not self._lockstep:
                while True:
                    self._check_cancelled()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return False
                    self._cond.wait(left)
                    if ready() or (until is not None and reached(self._t, until)):
                        return True
            if not self._participates():
                raise RuntimeError(f"{clock_key(self.robot)}: a thread waited in lockstep without being a participant")
            w = Wait(until, ready, cameras)
            if self._give_up:
                self._give_up = False
                w.timed_out = w.holds
            self._wait_turn(w, deadline)
            return not w.timed_out or w.ready() or (w.until is not None and reached(self._t, w.until))

    def _check_barrier(self) -> None:
        if self._pending is not None and time.monotonic() - self._pending_since > BARRIER_TIMEOUT:
            self._apply(force=True)

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        """Block until robot time reaches `t`; returns the robot time then.

        Raises ClockTimeout if that takes more than `timeout` wall seconds (None: as long as it takes once
        the clock ticks; the first tick is awaited at most `first_timeout`).
        """
        if not self.wait_for(lambda: False, math.inf if timeout is None else timeout, until=t):
            raise ClockTimeout(
                f"{clock_key(self.robot)}: robot time {self.now():.6f} did not reach {t:.6f} within {timeout:g} s"
            )
        return self.now()

    def wait(self, dt: float, timeout: float | None = None) -> float:
        """Sleep `dt` seconds of robot time; returns the robot time then."""
        return self.sleep_until(self.now() + dt, timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True  # a tick arriving meanwhile must not announce on an undeclared publisher
        self._sub.undeclare()
        self._token.undeclare()
        self._announce.undeclare()


class WallClock(Waits, Closing):
    """The same interface on the local wall clock (`time.time()`), for a robot that stamps in wall time."""

    lockstep = False

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        if timeout is not None and t - time.time() > timeout:
            raise ClockTimeout(f"wall time {t:.6f} is more than {timeout:g} s away")  # known now: fail at once
        # a wait may wake a little early (or be woken by `notify`); loop until the time has passed
        with self._cond:
            while (now := time.time()) < t:
                self._check_cancelled()
                self._cond.wait(t - now)
        return now

    def wait(self, dt: float, timeout: float | None = None) -> float:
        return self.sleep_until(time.time() + dt, timeout)

    def wait_for(
        self, ready: Callable[[], bool], timeout: float, until: float | None = None, cameras: Iterable[str] = ()
    ) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not (ready() or (until is not None and reached(time.time(), until))):
                self._check_cancelled()
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left if until is None else min(left, until - time.time()))
            return True

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def count(self, sent: int = 0, received: Sequence[float] = (), images: Sequence[float] = ()) -> None:
        """Frame counts matter only to a lockstep simulator; a frame may end a wait."""
        if images:
            self.notify()

    def track(self, can: bool = False, cameras: bool = False) -> None:
        """Only a lockstep simulator has a tick barrier."""

    def close(self) -> None:
        pass
