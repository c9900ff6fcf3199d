"""Daemon liveliness over Zenoh: tokens `<robot>/alive/<daemon>`.

A token lives as long as the session that declared it: a daemon that exits, crashes or is killed
disappears within milliseconds (its TCP link closes); a hung one after the transport lease
(`ZenohConfig.lease_ms`, 10 s by default).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh


def alive_key(robot: str, daemon: str) -> str:
    return f"{robot}/alive/{daemon}"


class LivelinessTimeout(TimeoutError):
    """A daemon did not appear (or disappear) within the timeout."""


def declare_alive(session: zenoh.Session, robot: str, daemon: str) -> zenoh.LivelinessToken:
    """Announce `daemon` of `robot`; `token.undeclare()` (or closing the session) withdraws it."""
    return session.liveliness().declare_token(alive_key(robot, daemon))


def wait_for_alive(session: zenoh.Session, robot: str, daemon: str, timeout: float) -> None:
    """Block until `daemon` of `robot` is alive; raises LivelinessTimeout after `timeout` wall seconds."""
    with LivelinessWatcher(session, robot) as watcher:
        watcher.wait(daemon, True, timeout)


class LivelinessWatcher:
    """Tracks which daemons of `robot` are alive; `on_change(daemon, alive)` runs on a Zenoh thread (keep it short)."""

    def __init__(self, session: zenoh.Session, robot: str, on_change: Callable[[str, bool], None] | None = None):
        self.robot = robot
        self._prefix = alive_key(robot, "")
        self._on_change = on_change
        self._cond = threading.Condition(threading.Lock())
        self._alive: set[str] = set()
        # history=True reports the tokens already there, so nothing alive before this call is missed
        self._sub = session.liveliness().declare_subscriber(f"{self._prefix}**", self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        daemon = str(sample.key_expr).removeprefix(self._prefix)
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if (daemon in self._alive) == alive:
                return
            if alive:
                self._alive.add(daemon)
            else:
                self._alive.discard(daemon)
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(daemon, alive)

    def alive(self) -> frozenset[str]:
        """The daemons alive now."""
        with self._cond:
            return frozenset(self._alive)

    def wait(self, daemon: str, alive: bool = True, timeout: float = 10.0) -> None:
        """Block until `daemon` is alive (or, with `alive=False`, gone); raises LivelinessTimeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: (daemon in self._alive) == alive, timeout):
                state = "alive" if alive else "gone"
                raise LivelinessTimeout(f"{alive_key(self.robot, daemon)} not {state} within {timeout:g} s")

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> LivelinessWatcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
