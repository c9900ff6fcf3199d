"""The robot's clock over Zenoh (`<robot>/clock`).

The simulator publishes its simulated time; a real robot publishes wall time (`WallClockPublisher`).
Every stamp on the robot's CAN frames and camera frames is in this clock, so a learner that waits
with `Clock` waits in robot time: its dt = 1 s is simulated time when the robot is simulated.
Timeouts are always wall seconds, so nothing hangs when the clock stops.
"""

from __future__ import annotations

import logging
import struct
import threading
import time

import zenoh

log = logging.getLogger(__name__)
_TIME = struct.Struct("<d")


def clock_key(robot: str) -> str:
    return f"{robot}/clock"


class ClockTimeout(TimeoutError):
    """The robot's clock did not reach a time (or did not tick at all) within a wall-time timeout."""


class ClockPublisher:
    """Publishes robot time on `<robot>/clock`; a lost update only delays sleepers to the next one."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._pub = session.declare_publisher(
            clock_key(robot), congestion_control=zenoh.CongestionControl.DROP, express=True
        )

    def publish(self, t: float) -> None:
        self._pub.put(_TIME.pack(t))

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> ClockPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class WallClockPublisher:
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

    def __enter__(self) -> WallClockPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Clock:
    """The robot's time as last received on `<robot>/clock`.

    `now()` waits up to `first_timeout` wall seconds for the first tick, then raises ClockTimeout.
    """

    def __init__(self, session: zenoh.Session, robot: str, first_timeout: float = 10.0):
        self.robot = robot
        self.first_timeout = first_timeout
        self._cond = threading.Condition(threading.Lock())
        self._t: float | None = None
        self._sub = session.declare_subscriber(clock_key(robot), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if len(data) != _TIME.size:  # skip it: a malformed publisher must not stop the clock's readers
            log.warning(
                "%s: skipped a %d-byte sample (a tick is %d bytes)", clock_key(self.robot), len(data), _TIME.size
            )
            return
        with self._cond:
            self._t = _TIME.unpack(data)[0]
            self._cond.notify_all()

    def _wait_first(self, timeout: float) -> float:
        """Latest time, waiting up to `timeout` for the first tick; called with the condition held."""
        if self._t is None and not self._cond.wait_for(lambda: self._t is not None, timeout):
            raise ClockTimeout(f"no time on {clock_key(self.robot)} within {timeout:g} s (is the robot up?)")
        return self._t

    def now(self) -> float:
        """The latest robot time received (seconds)."""
        with self._cond:
            return self._wait_first(self.first_timeout)

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        """Block until robot time reaches `t`; returns the robot time then.

        Raises ClockTimeout if that takes more than `timeout` wall seconds (None: as long as it takes once
        the clock ticks; the first tick is awaited at most `first_timeout`).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            now = self._wait_first(self.first_timeout if timeout is None else min(timeout, self.first_timeout))
            while now < t:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise ClockTimeout(
                        f"{clock_key(self.robot)}: robot time {now:.6f} did not reach {t:.6f} within {timeout:g} s"
                    )
                self._cond.wait(remaining)
                now = self._t
            return now

    def wait(self, dt: float, timeout: float | None = None) -> float:
        """Sleep `dt` seconds of robot time; returns the robot time then."""
        return self.sleep_until(self.now() + dt, timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> Clock:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class WallClock:
    """The same interface on the local wall clock (`time.time()`), for a robot that stamps in wall time."""

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        if timeout is not None and t - time.time() > timeout:
            raise ClockTimeout(f"wall time {t:.6f} is more than {timeout:g} s away")  # known now: fail at once
        # time.sleep may wake a little early on some systems; loop until the time has passed
        while (now := time.time()) < t:
            time.sleep(t - now)
        return now

    def wait(self, dt: float, timeout: float | None = None) -> float:
        return self.sleep_until(time.time() + dt, timeout)

    def close(self) -> None:
        pass

    def __enter__(self) -> WallClock:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
