"""Daemon liveliness over Zenoh: tokens `<robot>/alive/<daemon>`.

A token lives as long as the session that declared it: a daemon that exits, crashes or is killed
disappears within milliseconds (its TCP link closes); a hung one after the transport lease
(`ZenohConfig.lease_ms`, 10 s by default).

Beside each token a second one, `<robot>/alive/<daemon>/<instance>`, names the instance: the Zenoh id
of the declaring session, new for every start of a daemon. A watcher reports it (`instance(daemon)`)
and never as a daemon of its own, so a learner can tell which robot instance produced a sample.

A daemon of the robot side (any but a client, `client-<id>`) is the hub its clients connect to: it mirrors
their claims of the robot's parts (drivers/claims.py), which one client cannot see of another without it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh


def alive_key(robot: str, daemon: str) -> str:
    return f"{robot}/alive/{daemon}"


MIRROR = "mirror"  # the last chunk of a claim's copy on the robot side


def claim_key(robot: str, part: str) -> str:
    return f"{robot}/claim/{part}"


class ClaimMirror:
    """On the robot side: a copy of every claim of `robot` its session sees, for the clients that see only it."""

    def __init__(self, session: zenoh.Session, robot: str):
        self.session = session
        self._lock = threading.Lock()
        self._copies: dict[str, zenoh.LivelinessToken] = {}
        self._closed = False
        self._sub = session.liveliness().declare_subscriber(claim_key(robot, "*/*"), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if key not in self._copies and not self._closed:
                    self._copies[key] = self.session.liveliness().declare_token(f"{key}/{MIRROR}")
                return
            copy = self._copies.pop(key, None)
        if copy is not None:
            copy.undeclare()

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            copies, self._copies, self._closed = list(self._copies.values()), {}, True
        for copy in copies:
            copy.undeclare()


def robots_alive(session: zenoh.Session, daemons: tuple[str, ...], timeout: float = 1.0) -> list[str]:
    """The robots with one of `daemons` alive on the network `session` reaches (a liveliness query of
    `*/alive/*`, answered within `timeout` wall s), sorted."""
    found = set()
    for reply in session.liveliness().get(alive_key("*", "*"), timeout=timeout):
        if reply.ok is not None:
            robot, _, daemon = str(reply.ok.key_expr).partition("/alive/")
            if daemon in daemons:
                found.add(robot)
    return sorted(found)


class LivelinessTimeout(TimeoutError):
    """A daemon did not appear (or disappear) within the timeout."""


CLIENT_DAEMONS = "client-"  # the liveliness names of the robot's clients begin so (drivers.lockstep.CLIENT_PREFIX)


class AliveToken:
    """The two tokens of one daemon: `<robot>/alive/<daemon>` and its instance's (and, on the robot side, the
    mirror of the clients' claims)."""

    def __init__(self, session: zenoh.Session, robot: str, daemon: str):
        self._mirror = None
        if not daemon.startswith(CLIENT_DAEMONS):
            self._mirror = ClaimMirror(session, robot)
        self.instance = str(session.info.zid())
        # The instance first: a watcher that sees the daemon appear finds its instance already there.
        self._instance = session.liveliness().declare_token(f"{alive_key(robot, daemon)}/{self.instance}")
        self._token = session.liveliness().declare_token(alive_key(robot, daemon))

    def undeclare(self) -> None:
        self._token.undeclare()
        self._instance.undeclare()
        if self._mirror is not None:
            self._mirror.close()


def declare_alive(session: zenoh.Session, robot: str, daemon: str) -> AliveToken:
    """Announce `daemon` of `robot`; `token.undeclare()` (or closing the session) withdraws it."""
    return AliveToken(session, robot, daemon)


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
        self._instances: dict[str, str] = {}  # daemon -> the instance its token names
        # history=True reports the tokens already there, so nothing alive before this call is missed
        self._sub = session.liveliness().declare_subscriber(f"{self._prefix}**", self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        daemon, _, instance = str(sample.key_expr).removeprefix(self._prefix).partition("/")
        alive = sample.kind == zenoh.SampleKind.PUT
        if instance:
            with self._cond:
                if alive:
                    self._instances[daemon] = instance
                elif self._instances.get(daemon) == instance:
                    del self._instances[daemon]
                self._cond.notify_all()
            return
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

    def instance(self, daemon: str, timeout: float = 1.0) -> str | None:
        """The instance of `daemon` (the Zenoh id of its session), waiting up to `timeout` for its token;
        None if it has none (a daemon declared by other code than `declare_alive`)."""
        with self._cond:
            self._cond.wait_for(lambda: daemon in self._instances, timeout)
            return self._instances.get(daemon)

    def wait(self, daemon: str, alive: bool = True, timeout: float = 10.0) -> None:
        """Block until `daemon` is alive (or, with `alive=False`, gone); raises LivelinessTimeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: (daemon in self._alive) == alive, timeout):
                state = "alive" if alive else "gone"
                raise LivelinessTimeout(f"{alive_key(self.robot, daemon)} not {state} within {timeout:g} s")

    def wait_any(self, daemons: tuple[str, ...], timeout: float | None) -> str | None:
        """Block until one of `daemons` is alive (None: as long as it takes); returns it, or None on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: not self._alive.isdisjoint(daemons), timeout)
            return next((d for d in daemons if d in self._alive), None)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> LivelinessWatcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
