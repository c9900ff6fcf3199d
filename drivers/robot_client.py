"""A program's connection to one robot, simulated or real, with an explicit life cycle.

    client = RobotClient(robot_cfg, session=session)
    client.connect()      # the Zenoh session, the CAN bus, the robot clock (waits for its first tick)
    client.configure()    # a MotionControl per part, every board of it discovered
    client.activate()     # the parts' joints in position mode: now they move when told
    ...                   # client.motion("right_arm"), client.camera("eye"), client.clock
    client.close()        # everything it opened, in reverse order

The stages follow ros2_control's hardware life cycle (on_configure / on_activate / on_deactivate) and
LeRobot's connect / disconnect: a failure names the stage and the part, nothing moves before
`activate()`, and `close()` is safe at any stage. Each configured part is claimed (drivers/claims.py) as
`holder`: a part another client holds is read-only here, and commanding it raises a one-line refusal.
What is passed in (a session, a bus, a clock) is used and left open; what the client opens it closes.
`cancel()` is for a robot that is gone (the learner's watch on its liveliness says so): every wait in its
time ends, connecting included.

Two Protocols are the seams on either side: `RobotDriver` is what brings a robot side up (a simulator,
`sim_bridge.daemon:SimBridge`, or a real robot's `drivers.real:RealRobot`, named by `driver:` in a robot
YAML), and `drivers.clock.RobotTime` is the clock the client waits in.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from drivers.camera import CameraInfo, CameraSubscriber
from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl, MotionControlError
from drivers.claims import PartClaim, holder_name
from drivers.clock import Clock, RobotTime
from drivers.robot import RobotConfig
from drivers.turns import Cancelled, ErrorFactory
from drivers.zenoh_session import ZenohConfig, open_session

__all__ = ["ClientTimeouts", "RobotClient", "RobotClientError", "RobotDriver", "RobotTime"]


@runtime_checkable
class RobotDriver(Protocol):
    """A robot side: constructed as `Driver(robot_cfg, session=None)`, then started and stopped.

    `start()` returns once the robot side publishes (clock, cameras, liveliness; a simulator's cards on the
    bus); `stop()` undeclares what it declared and is idempotent.
    """

    def start(self) -> Any: ...

    def stop(self) -> None: ...


@dataclass
class ClientTimeouts:
    """Wall-clock bounds on waiting for the robot (our choice; a real robot answers well within them).

    A simulator on a loaded machine can fall behind wall time, hence replies and encoder broadcasts get
    seconds rather than MotionControl's hardware defaults; `connect` bounds the wait for a robot side that
    is still starting (its clock's first tick and every board of a part).
    """

    motion: float = 10.0
    frame: float = 5.0
    clock: float = 30.0
    reply: float = 10.0
    encoders: float = 10.0
    connect: float = 60.0


class RobotClientError(RuntimeError):
    """A life-cycle step called out of order."""


STAGES = ("unconnected", "connected", "configured", "active", "closed")


class RobotClient:
    """The bus, the clock, a MotionControl per part and the camera subscribers of one robot."""

    def __init__(
        self,
        robot: RobotConfig,
        session: Any = None,
        bus: Any = None,
        clock: RobotTime | None = None,
        timeouts: ClientTimeouts | None = None,
        zenoh: ZenohConfig | None = None,
        role: str = "learner",
    ):
        self.robot = robot
        self.holder = holder_name(role)  # the name this client's claims go by
        self.session, self.bus, self.clock = session, bus, clock
        self.timeouts = timeouts or ClientTimeouts()
        self.zenoh = zenoh  # the session to open when none is passed in (default: the robot config's)
        self.parts: dict[str, MotionControl] = {}
        self.claims: dict[str, PartClaim] = {}
        self.active: set[str] = set()
        self.cameras: dict[str, CameraSubscriber] = {}
        self.stage = "unconnected"
        self._owned: list[Any] = []  # (what, how to close it), closed in reverse order
        self._lock = threading.Lock()  # `clock` and `_cancelled`: `cancel` comes from another thread
        self._cancelled: tuple[str, ErrorFactory] | None = None

    def _need(self, *stages: str) -> None:
        if self.stage not in stages:
            raise RobotClientError(
                f"robot {self.robot.name}: client is {self.stage}, needs to be {' or '.join(stages)}"
            )

    # ------------------------------------------------------------ life cycle

    def connect(self) -> RobotClient:
        """Open what was not passed in (session, bus, clock) and wait for the robot's first tick."""
        self._need("unconnected")
        if self.session is None:
            self.session = open_session(self.zenoh or self.robot.zenoh)
            self._owned.append(self.session.close)
        if self.bus is None:
            self.bus = make_bus(self.robot.can.bus)
            self._owned.append(self.bus.shutdown)
        if self.clock is None:
            # The robot side may still be starting: its first tick is awaited up to `connect`.
            clock = Clock(self.session, self.robot.name, first_timeout=self.timeouts.connect)
            self._owned.append(clock.close)
            with self._lock:
                self.clock, cancelled = clock, self._cancelled
            if cancelled is not None:
                clock.cancel(*cancelled)
        self.clock.now()
        self.stage = "connected"
        return self

    def configure(self, parts: Iterable[str] | None = None) -> RobotClient:
        """A MotionControl per part (default: every part of the robot config), each board discovered.

        Boards still booting miss a single discovery frame, so discovery is asked again every half second
        up to `timeouts.connect`. Configuring more parts later is allowed.
        """
        self._need("connected", "configured", "active")
        names = list(self.robot.can.parts) if parts is None else list(parts)
        for name in names:
            if name in self.parts:
                continue
            if name not in self.robot.can.parts:
                raise KeyError(f"robot {self.robot.name} has no part {name!r} (parts: {sorted(self.robot.can.parts)})")
            t = self.timeouts
            mc = MotionControl(
                name,
                self.robot.can.parts[name].joints,
                self.bus,
                clock=self.clock,
                reply_timeout=t.reply,
                stale_after=t.encoders,
            )
            if name not in self.claims:
                self.claims[name] = PartClaim(self.session, self.robot.name, name, self.holder)
                self.claims[name].acquire()
            mc.guard = self.claims[name].check
            mc.open()
            found: dict = {}
            deadline = time.monotonic() + t.connect
            while not set(mc.boards) <= set(found) and time.monotonic() < deadline:
                found |= mc.discover(timeout=0.5)
            missing = sorted(set(mc.boards) - set(found))
            if missing:
                mc.close()
                raise MotionControlError(name, None, f"boards {missing} did not answer discovery within {t.connect} s")
            self.parts[name] = mc
        if self.stage == "connected":
            self.stage = "configured"
        return self

    def activate(self, parts: Iterable[str] | None = None) -> RobotClient:
        """Put the configured parts (default: all of them) in position mode."""
        self._need("configured", "active")
        names = list(self.parts) if parts is None else list(parts)
        for name in names:
            if name not in self.parts:
                raise RobotClientError(f"robot {self.robot.name}: part {name!r} is not configured")
            if name not in self.active:
                self.parts[name].set_control_mode("position")
                self.active.add(name)
        self.stage = "active"
        return self

    def close(self) -> None:
        """Close the parts and cameras, then what `connect()` opened. Safe at any stage, idempotent."""
        for mc in self.parts.values():
            mc.close()
        for cam in self.cameras.values():
            cam.close()
        for claim in self.claims.values():
            claim.close()
        self.parts.clear()
        self.claims.clear()
        self.active.clear()
        self.cameras.clear()
        while self._owned:
            self._owned.pop()()
        self.stage = "closed"

    def cancel(self, reason: str, error: ErrorFactory = Cancelled) -> None:
        """The robot is gone: every wait in its time, now and from then on, raises `error(reason)`
        (`RobotTime.cancel`; a clock the client has yet to open is made cancelled). Safe from any thread."""
        with self._lock:
            self._cancelled = self._cancelled or (reason, error)  # the first cancel stands, as the clock's
            clock = self.clock
        if clock is not None:
            clock.cancel(reason, error)

    def __enter__(self) -> RobotClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ what a program uses

    def motion(self, part: str) -> MotionControl:
        """The MotionControl of an active part."""
        if part not in self.active:
            known = sorted(self.robot.can.parts)
            raise RobotClientError(f"robot {self.robot.name}: part {part!r} is not active (parts: {known})")
        return self.parts[part]

    def camera(self, name: str, on_demand: bool | None = None) -> CameraSubscriber:
        """The subscriber of camera `name`, shared by whoever reads it.

        `on_demand` (default: unless the robot runs in lockstep) subscribes only while waiting for a frame:
        one frame per step is all a learner reads. A lockstep world renders only for a waiting client anyway,
        and a standing subscription cannot miss the first frame after it is declared. Every frame is checked
        against the robot config's camera (size, encoding; a stamp at most one frame period ahead of the
        clock): those that differ are rejected and counted in the subscriber's `rejected`.
        """
        self._need("connected", "configured", "active")
        if name not in self.cameras:
            if name not in self.robot.cameras:
                raise KeyError(
                    f"robot {self.robot.name} has no camera {name!r} (cameras: {sorted(self.robot.cameras)})"
                )
            if on_demand is None:
                on_demand = not self.clock.lockstep
            info = CameraInfo.from_config(self.robot.cameras[name])
            sub = CameraSubscriber(
                self.session, self.robot.name, name, on_demand=on_demand, clock=self.clock, info=info
            )
            if not on_demand:
                # The query's reply comes back on the link the subscription went out on, so the robot side
                # routes the next frame to it (a lockstep world renders a frame once, for the clients waiting).
                try:
                    sub.info(self.timeouts.connect)
                except BaseException:
                    sub.close()
                    raise
            self.cameras[name] = sub
        return self.cameras[name]
