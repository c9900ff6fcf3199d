"""The learner's watch on the robot side: its liveliness token (`<robot>/alive/sim` for a simulator,
`<robot>/alive/robot` for `confsm robot`) and the instance that token names.

When the token vanishes the robot's time stops, so nothing waiting in robot time would notice for
tens of seconds: the watch says so at once, in one line, from the liveliness callback, and interrupts
the learner's main thread (SIGUSR1, whose handler raises `RobotLost`). What follows is the
experiment's `on_robot_lost`: `exit` (the run stops, `--resume` continues it) or `wait` (the learner
reconnects when a robot side is back and resumes from its store).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

from confsm.run import progress
from drivers.liveliness import LivelinessWatcher, alive_key, robots_alive

ROBOT_SIDES = ("sim", "robot")  # the daemons that are the robot: the simulator, a real robot's side
SAY_AFTER = 2.0  # wall s before a learner started without a robot says it is waiting for one
EXIT_ROBOT_LOST = 3  # `confsm run|learn`'s exit status when the robot is gone (`--resume` continues)


class RobotLost(RuntimeError):
    """The robot side's token vanished (`said`: the watch has said so) or none appeared."""

    def __init__(self, message: str, said: bool = False):
        super().__init__(message)
        self.said = said


class RobotWatch:
    """Watches `robot`'s liveliness on `session`; `find()` waits for the robot side, `check()` raises once it
    is gone. Made in the main thread, it also interrupts that thread when the robot is lost."""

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
        self._main: int | None = None
        self._old_handler: Any = None
        self._kill_lock = threading.Lock()  # no interrupt once close() gave SIGUSR1 its old handler back
        if threading.current_thread() is threading.main_thread():
            self._main = threading.get_ident()
            self._old_handler = signal.signal(signal.SIGUSR1, self._interrupted)
        self._session = session
        self._watcher = LivelinessWatcher(session, robot, self._on_change)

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

    def _on_change(self, daemon: str, alive: bool) -> None:
        if alive or daemon != self.daemon or self.lost.is_set():
            return
        self.message = f"confsm: robot {self.robot} lost: {alive_key(self.robot, daemon)} vanished" + (
            f"; {self.then}" if self.then else ""
        )
        self.lost.set()
        self.say(self.message)
        with self._kill_lock:
            if self._main is not None:
                signal.pthread_kill(self._main, signal.SIGUSR1)  # wakes a wait in robot time that would never end

    def _interrupted(self, signum: int, frame: FrameType | None) -> None:
        self.check()

    def check(self) -> None:
        """Raise RobotLost if the robot side is gone."""
        if self.lost.is_set():
            raise RobotLost(self.message, said=True)

    def close(self) -> None:
        with self._kill_lock:
            main, self._main = self._main, None
        self._watcher.close()
        if main is not None:
            signal.signal(signal.SIGUSR1, self._old_handler)
