"""The learner's watch on the robot side: its liveliness token (`<robot>/alive/sim` for a simulator,
`<robot>/alive/robot` for `confsm robot`) and the instance that token names.

When the token vanishes the robot's time stops, so nothing waiting in robot time would notice for
tens of seconds: the watch says so at once, in one line (that this learner was stopped, if it was: a process
stopped longer than its Zenoh lease is dropped by its peers, and the robot vanishes from its view), from the
liveliness callback, and cancels the robot client it `cancels` (`drivers.robot_client.RobotClient.cancel`):
every wait in the robot's time, in any thread, raises `RobotLost` from then on. What follows is the
experiment's `on_robot_lost`: `exit` (the run stops, `--resume` continues it) or `wait` (the learner
reconnects when a robot side is back and resumes from its store).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from confsm.run import progress
from drivers.liveliness import LivelinessWatcher, alive_key, robots_alive
from drivers.turns import ErrorFactory

ROBOT_SIDES = ("sim", "robot")  # the daemons that are the robot: the simulator, a real robot's side
SAY_AFTER = 2.0  # wall s before a learner started without a robot says it is waiting for one
EXIT_ROBOT_LOST = 3  # `confsm run|learn`'s exit status when the robot is gone (`--resume` continues)
BEAT = 0.25  # wall s between the watch's heartbeats: a longer gap means this process did not run (SIGSTOP)
STALLED = 2.0  # wall s without a heartbeat, with the process using next to no CPU, that count as a stop
RECENT = 30.0  # wall s after a stop during which a lost robot is put down to it


class RobotLost(RuntimeError):
    """The robot side's token vanished (`said`: the watch has said so) or none appeared."""

    def __init__(self, message: str, said: bool = False):
        super().__init__(message)
        self.said = said


class Cancellable(Protocol):
    """What waits in the robot's time: a `drivers.robot_client.RobotClient` or a `drivers.clock.RobotTime`."""

    def cancel(self, reason: str, error: ErrorFactory) -> None: ...


class RobotWatch:
    """Watches `robot`'s liveliness on `session`; `find()` waits for the robot side, `check()` raises once it
    is gone, and so does every wait in robot time of what it `cancels`."""

    def __init__(
        self, session: Any, robot: str, then: str = "", say: Callable[[str], None] = progress.say, where: str = ""
    ):
        """`then` ends the line said when the robot is lost (what the learner does next); `where` names the
        endpoints the robot is looked for at."""
        self.robot, self.then, self.say, self.where = robot, then, say, where
        self.daemon: str | None = None
        self.instance: str | None = None
        self.lost = threading.Event()
        self.message = ""
        self._lock = threading.Lock()  # `lost` and `_waits`: the liveliness callback runs in Zenoh's thread
        self._waits: Cancellable | None = None
        self._session = session
        # This process's own stops (SIGSTOP, a suspended laptop): a peer that heard nothing from it for its lease
        # dropped it, so the robot vanishes from its view although the robot may still be up.
        self._stall: tuple[float, float] | None = None  # (when it ended, how long), monotonic s
        self._beat = (time.monotonic(), time.process_time())
        self._closed = threading.Event()
        threading.Thread(target=self._heartbeat, name=f"{robot}-watch-beat", daemon=True).start()
        self._watcher = LivelinessWatcher(session, robot, self._on_change)

    def _gap(self) -> tuple[float, float | None]:
        """(now, the wall s since the last heartbeat if the process was stopped meanwhile, else None). A stopped
        process uses no CPU; one whose heartbeat thread waited for the GIL (a JIT compile) does."""
        (wall, cpu), now = self._beat, time.monotonic()
        gap = now - wall
        return now, gap if gap > STALLED and time.process_time() - cpu < 0.1 * gap else None

    def _heartbeat(self) -> None:
        while not self._closed.wait(BEAT):
            now, stopped = self._gap()
            if stopped is not None:
                self._stall = (now, stopped)
            self._beat = (now, time.process_time())

    def _stopped_for(self) -> float | None:
        """How long this process was stopped, if it was, just now or lately (seconds)."""
        now, stopped = self._gap()
        if stopped is not None:  # the heartbeat has not run since the stop ended
            return stopped
        if self._stall is not None and now - self._stall[0] < RECENT:
            return self._stall[1]
        return None

    def _up(self) -> str:
        """Which robots are up where this one was looked for (a misspelt name shows here)."""
        up = robots_alive(self._session, ROBOT_SIDES)
        return f"robots up: {', '.join(up)}" if up else "no robot is up there"

    def _tokens(self) -> str:
        return " or ".join(alive_key(self.robot, d) for d in ROBOT_SIDES)

    def find(self, timeout: float | None) -> str | None:
        """Wait for the robot side's token, saying once after `SAY_AFTER` s that it is awaited (and which
        robots are up instead); after `timeout` wall s (None: never) raise RobotLost. Returns the robot's
        instance."""
        daemon = self._watcher.wait_any(ROBOT_SIDES, SAY_AFTER if timeout is None else min(SAY_AFTER, timeout))
        if daemon is None:
            where = f" at {self.where}" if self.where else ""
            self.say(
                f"confsm: waiting for robot {self.robot}: no {self._tokens()}{where} (is its side up?); {self._up()}"
            )
            daemon = self._watcher.wait_any(ROBOT_SIDES, None if timeout is None else max(timeout - SAY_AFTER, 0))
        if daemon is None:
            raise RobotLost(f"confsm: no robot {self.robot}: no {self._tokens()} within {timeout:g} s; {self._up()}")
        self.daemon, self.instance = daemon, self._watcher.instance(daemon)
        return self.instance

    def cancels(self, waits: Cancellable) -> None:
        """Once the robot is lost (or at once, if it is), `waits` is cancelled: each of its waits in robot
        time, which would never end, raises RobotLost (said) instead."""
        with self._lock:
            self._waits = waits
            lost = self.lost.is_set()
        if lost:
            waits.cancel(self.message, self._error)

    def _on_change(self, daemon: str, alive: bool) -> None:
        if alive or daemon != self.daemon or self.lost.is_set():
            return
        key = alive_key(self.robot, daemon)
        stopped = self._stopped_for()
        if stopped is None:
            why = f"{key} vanished"
        else:
            why = (
                f"this learner was stopped for {stopped:.1f} s and the robot's side dropped it ({key} vanished "
                "from its view; the robot may still be up)"
            )
        self.message = f"confsm: robot {self.robot} lost: {why}" + (f"; {self.then}" if self.then else "")
        with self._lock:
            self.lost.set()
            waits = self._waits
        self.say(self.message)
        if waits is not None:
            waits.cancel(self.message, self._error)

    @staticmethod
    def _error(message: str) -> RobotLost:
        """What a wait in the time of a lost robot raises: the watch has said its line."""
        return RobotLost(message, said=True)

    def check(self) -> None:
        """Raise RobotLost if the robot side is gone."""
        if self.lost.is_set():
            raise self._error(self.message)

    def close(self) -> None:
        with self._lock:
            self._waits = None  # what ends after this (an embedded robot side stopping) is not a loss
        self._closed.set()
        self._watcher.close()
