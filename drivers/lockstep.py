"""Lockstep between a simulated robot and its learner clients, over Zenoh (the simulator's side, and the wire format).

In lockstep the world advances only while every client is blocked waiting in robot time, so the
same seed gives the same run (as Gazebo's lockstep, Webots' synchronous controllers and PX4 SITL).

The protocol, on `<robot>/clock` and `<robot>/sync/<client>`:
- The world publishes a *tick* on `<robot>/clock` each time it stops: robot time, a stop number
  `seq`, the number of CAN frames its cards have sent so far, and the lockstep flag.
- A client (the learner's `drivers.clock.Clock`) answers each tick, once all its threads are blocked,
  with an *announcement* on `<robot>/sync/<client>`: the tick it has seen (`ack`), the CAN frames it
  has sent so far, and what it waits for: a robot-time deadline, camera frames, or `hold` (a reply
  to a query, which the cards give at the current robot time).
- The world services the bus at every moment (queries are answered at the current robot time,
  without advancing it). It advances only when every client has acknowledged the latest tick, it
  has received every frame the clients say they sent, and nobody holds: to the earliest deadline,
  or until it publishes a frame of an awaited camera, whichever comes first; then it ticks again.
- A client that has just seen a tick first waits until its bus has delivered as many frames from
  the cards as the tick counts (the bus and Zenoh are separate channels), so every encoder
  broadcast and reply stamped up to the tick is in the host driver before any task reads it.
- A lossy bus (`drivers.can.bus.ReportsFaults`) loses frames on purpose: both sides count what the wire
  carried, and when the world's bus lost a frame while a client holds, the world answers everything it
  received and then stops again at the same time with the `lost` flag, counting the replies it sent since
  its last stop: the holds give up and ask again (a lost frame costs one retry, never the world).
- Clients announce themselves with a liveliness token `<robot>/alive/client-<id>`; one whose token
  vanishes no longer holds the world. With no client the world holds still.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import msgpack
import zenoh

from drivers.liveliness import LivelinessWatcher

# Robot times within this of each other are the same instant (floats of an absolute epoch carry ~0.2 us).
TIME_TOLERANCE = 1e-6
CLIENT_PREFIX = "client-"  # liveliness name of a lockstep client: <robot>/alive/client-<id>


def sync_key(robot: str, client: str) -> str:
    return f"{robot}/sync/{client}"


def reached(now: float, t: float) -> bool:
    """Whether robot time `now` is at or past `t` (the world and its clients decide alike)."""
    return now >= t - TIME_TOLERANCE


@dataclass(frozen=True)
class Announcement:
    """What one client waits for, as of tick `ack` (-1: none seen yet)."""

    client: str
    number: int  # increases with every announcement of this client
    ack: int
    sent: int  # CAN frames the client has sent so far
    hold: bool  # a thread waits for something at the current robot time (a reply)
    until: float  # earliest robot-time deadline (inf: none)
    cameras: tuple[str, ...]  # cameras a thread waits on for a frame

    def encode(self) -> bytes:
        return msgpack.packb([self.client, self.number, self.ack, self.sent, self.hold, self.until, list(self.cameras)])

    @classmethod
    def decode(cls, data: bytes) -> Announcement:
        client, number, ack, sent, hold, until, cameras = msgpack.unpackb(data)
        return cls(str(client), int(number), int(ack), int(sent), bool(hold), float(until), tuple(cameras))


@dataclass(frozen=True)
class Plan:
    """How far the world may advance now: to robot time `until`, stopping early after a frame of `cameras`."""

    until: float
    cameras: frozenset[str]

    def target_ms(self, epoch: float) -> int | float:
        """The first whole ms (from the epoch) at or past `until`, within the clock's tolerance."""
        if math.isinf(self.until):
            return math.inf
        return math.ceil((self.until - epoch - TIME_TOLERANCE) * 1000.0 - 1e-6)


class LockstepServer:
    """The world's view of its clients: who is connected, what each waits for, and when it may advance."""

    def __init__(self, session: zenoh.Session, robot: str):
        self.robot = robot
        self._cond = threading.Condition(threading.Lock())
        self._clients: dict[str, Announcement] = {}
        self._gone: set[str] = set()
        self._changed = False
        self.malformed = 0
        self._base = 0  # frames the world had received when its clients attached: nobody's to wait for
        self._departed = 0  # CAN frames announced by clients that have left since
        self._sub = session.declare_subscriber(sync_key(robot, "*"), self._on_announcement)
        self._watcher = LivelinessWatcher(session, robot, on_change=self._on_liveliness)

    def _on_announcement(self, sample: zenoh.Sample) -> None:
        try:
            a = Announcement.decode(sample.payload.to_bytes())
        except (ValueError, TypeError, msgpack.UnpackException):
            with self._cond:
                self.malformed += 1
            return
        with self._cond:
            if a.client in self._gone:
                return
            prev = self._clients.get(a.client)
            if prev is None or a.number > prev.number:
                self._clients[a.client] = a
                self._changed = True
                self._cond.notify_all()

    def _on_liveliness(self, name: str, alive: bool) -> None:
        if alive or not name.startswith(CLIENT_PREFIX):
            return
        client = name.removeprefix(CLIENT_PREFIX)
        with self._cond:
            self._gone.add(client)
            if (gone := self._clients.pop(client, None)) is not None:
                self._departed += gone.sent  # its frames arrived (or never will): no longer waited for
                self._changed = True
                self._cond.notify_all()

    def clients(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._clients)

    def stale(self, seq: int) -> bool:
        """Whether a client has not seen tick `seq` (it joined after it, or is still starting): tick again."""
        with self._cond:
            return any(a.ack < seq for a in self._clients.values())

    def holding(self, seq: int) -> bool:
        """Whether every client has seen tick `seq` and one of them waits for a reply at its time."""
        with self._cond:
            clients = self._clients.values()
            return bool(clients) and all(a.ack == seq for a in clients) and any(a.hold for a in clients)

    def rebase(self, frames_received: int) -> None:
        """Clients attach to a world that had none, which has received `frames_received` frames so far."""
        with self._cond:
            self._base, self._departed = frames_received, 0

    def frames_sent(self) -> int:
        """CAN frames the world must have received before it advances: what its clients say they sent (all
        together, those that left included) after what it had received when they attached (`rebase`)."""
        with self._cond:
            return self._base + self._departed + sum(a.sent for a in self._clients.values())

    def plan(self, seq: int, frames_received: int) -> Plan | None:
        """How far to advance after tick `seq`, or None to hold (a client computes, holds, or has frames in flight)."""
        with self._cond:
            self._changed = False
            if not self._clients:
                return None
            if any(a.ack != seq or a.hold for a in self._clients.values()):
                return None
            if self._base + self._departed + sum(a.sent for a in self._clients.values()) > frames_received:
                return None
            until = min(a.until for a in self._clients.values())
            cameras = frozenset(c for a in self._clients.values() for c in a.cameras)
            if math.isinf(until) and not cameras:
                return None
            return Plan(until, cameras)

    def wait(self, timeout: float) -> None:
        """Block until an announcement or a departure changes the plan, or `timeout` wall seconds."""
        with self._cond:
            if not self._changed:
                self._cond.wait(timeout)

    def close(self) -> None:
        self._watcher.close()
        self._sub.undeclare()
