"""ROS 2 without ROS 2: the robot on rmw_zenoh's wire, for `ros2 topic echo`, rviz2 and any ROS 2 node.

    ros2: {enabled: true}                 # in a robot YAML: the simulator or `confsm robot` starts the bridge

rmw_zenoh (ROS 2 Jazzy, Kilted, Rolling) maps a topic to the Zenoh key `<domain>/<topic>/<type>/<hash>`
(`0/james/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...`), sends CDR (little endian,
with its 4-byte encapsulation header) with an attachment (sequence number, source timestamp, source GID,
in zenoh-ext's serialization) and announces nodes, publishers and subscriptions with liveliness tokens
`@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`
('/' written '%'). The bridge speaks exactly that on the robot's own Zenoh session, as node
`/<robot>/confsm_bridge` (`docs/ros2.md`):

| topic | type | from |
|---|---|---|
| `/<robot>/joint_states` | `sensor_msgs/JointState` | the cards' POSITION broadcasts (rad), `joint_rate_hz` |
| `/<robot>/<camera>/image_raw` | `sensor_msgs/Image` (rgb8) | each frame, while a ROS 2 subscriber matches |
| `/<robot>/<camera>/camera_info` | `sensor_msgs/CameraInfo` | with each image: the camera's intrinsics |
| `/clock` | `rosgraph_msgs/Clock` | each tick of `<robot>/clock` (robot time, lockstep too) |
| `/<robot>/<part>_controller/commands` | `std_msgs/Float64MultiArray` (in) | the part's joint positions (rad) |

A command goes the learner's way: a host `MotionControl` of the part on its own node of the robot's CAN
bus (position mode, POSITION_MOVE, confirmed by MOTION_DONE and the encoders, in robot time), never into
the simulator. The bridge sends nothing on the bus until the first command, and refuses commands while a
learner holds the world in lockstep (one commander at a time). What nobody subscribes to costs nothing: the
joints are read from the bus, a camera subscribed to and the clock converted only while a ROS 2 subscriber
matches. CDR and the RIHS01 type hashes come from `rosbags` (the `ros2` extra), whose type store carries the
standard messages of each distribution.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import can
import numpy as np
import zenoh
import zenoh.ext

from drivers.camera import CameraInfo, CameraSubscriber, Frame
from drivers.can import protocol as p
from drivers.can.bus import make_bus
from drivers.clock import ClockTimeout, Tick, clock_key
from drivers.lockstep import reached
from drivers.outlets import stamp_ns
from drivers.teardown import Closing
from drivers.turns import Cancelled, Waits

if TYPE_CHECKING:
    from drivers.can.motion_control import MotionControl

log = logging.getLogger(__name__)

ADMIN_SPACE = "@ros2_lv"
# rmw_zenoh's `qos_to_keyexpr` of the default profile (reliable, volatile, keep last 10): every field at its
# default is left empty.
DEFAULT_QOS = "::,:,:,:,,"
JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
CLOCK = "rosgraph_msgs/msg/Clock"
COMMANDS = "std_msgs/msg/Float64MultiArray"
MOVE_TIMEOUT = 30.0  # wall s a commanded move may take before it is reported unconfirmed
MATCH_POLL = 0.25  # wall s between looks at whether a ROS 2 subscriber wants a camera's images


def mangle(name: str) -> str:
    """A ROS name inside a liveliness key: '/' is written '%' (rmw_zenoh's `mangle_name`)."""
    return name.replace("/", "%")


def dds_type(ros_type: str) -> str:
    """`sensor_msgs/msg/JointState` -> `sensor_msgs::msg::dds_::JointState_` (the type inside a key)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(ros_type)}/{type_hash}"


def attachment(seq: int, source_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment of a sample: int64 sequence number, int64 source timestamp (ns), the 16-byte
    source GID, in zenoh-ext's serialization (the GID with its length, 0x10, in front)."""
    return zenoh.ext.z_serialize((zenoh.ext.Int64(seq), zenoh.ext.Int64(source_ns), bytes(gid))).to_bytes()


def typestore(distro: str) -> Any:
    """rosbags' type store of a ROS 2 distribution (its standard messages and their RIHS01 hashes)."""
    from rosbags.typesys import Stores, get_typestore

    try:
        return get_typestore(Stores[f"ROS2_{distro.upper()}"])
    except KeyError:
        known = sorted(s.name.removeprefix("ROS2_").lower() for s in Stores if s.name.startswith("ROS2_"))
        raise ValueError(f"ros2.distro: one of {known}, not {distro!r}") from None


def ros_time(t: float) -> tuple[int, int]:
    """(sec, nanosec) of robot time `t` (s since 1970)."""
    return divmod(stamp_ns(t), 1_000_000_000)


class Node:
    """One ROS 2 node on a Zenoh session: its liveliness token and those of its publishers and subscriptions."""

    def __init__(self, session: zenoh.Session, domain: int, namespace: str, name: str, store: Any):
        self.session, self.domain, self.store = session, domain, store
        self.zid = str(session.info.zid())
        self.namespace, self.name = namespace, name
        self._ids = itertools.count(1)
        self._tokens = [session.liveliness().declare_token(self._token_key(0, "NN"))]

    def _token_key(self, entity: int, kind: str, topic: str = "", ros_type: str = "") -> str:
        key = f"{ADMIN_SPACE}/{self.domain}/{self.zid}/0/{entity}/{kind}/%/{mangle(self.namespace)}/{self.name}"
        if topic:
            key += f"/{mangle(topic)}/{dds_type(ros_type)}/{self.store.hash_rihs01(ros_type)}/{DEFAULT_QOS}"
        return key

    def entity(self, kind: str, topic: str, ros_type: str) -> tuple[str, bytes]:
        """Announce a publisher (MP) or subscription (MS); (its data key, its GID)."""
        token = self._token_key(next(self._ids), kind, topic, ros_type)
        self._tokens.append(self.session.liveliness().declare_token(token))
        # rmw_zenoh hashes the token with XXH3-128; any stable 16 bytes unique per entity serve as its GID
        gid = hashlib.blake2b(token.encode(), digest_size=16).digest()
        return topic_key(self.domain, topic, ros_type, self.store.hash_rihs01(ros_type)), gid

    def publisher(self, topic: str, ros_type: str, drop: bool = False) -> Publisher:
        key, gid = self.entity("MP", topic, ros_type)
        return Publisher(self, key, gid, ros_type, drop)

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()


class Publisher:
    """A ROS 2 publisher: CDR by rosbags, rmw_zenoh's attachment on every sample."""

    def __init__(self, node: Node, key: str, gid: bytes, ros_type: str, drop: bool):
        self.node, self.key, self.gid, self.type = node, key, gid, ros_type
        cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        self._pub = node.session.declare_publisher(key, congestion_control=cc, express=True)
        self._seq = 0
        self.sent = 0

    @property
    def matched(self) -> bool:
        return self._pub.matching_status.matching

    def publish(self, msg: Any, stamp: float) -> None:
        self._seq += 1
        cdr = self.node.store.serialize_cdr(msg, self.type)
        self._pub.put(bytes(cdr), attachment=attachment(self._seq, stamp_ns(stamp), self.gid))
        self.sent += 1

    def close(self) -> None:
        self._pub.undeclare()


class TickTime(Waits, Closing):
    """Robot time as `<robot>/clock` ticks it, followed without taking part: not a lockstep client, so a world
    in lockstep never waits for it. The `RobotTime` the bridge's MotionControl waits in."""

    lockstep = False

    def __init__(self, session: zenoh.Session, robot: str, on_tick: Callable[[Tick], None] | None = None):
        super().__init__()
        self.robot, self._on_tick = robot, on_tick
        self._t: float | None = None
        self.held = False  # the latest tick was a lockstep stop: a learner holds the world
        self._sub = session.declare_subscriber(clock_key(robot), self._tick)

    def _tick(self, sample: zenoh.Sample) -> None:
        try:
            tick = Tick.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 (a malformed tick is skipped, never raised into Zenoh)
            return
        with self._cond:
            self._t = tick.time if self._t is None else max(self._t, tick.time)
            self.held = tick.lockstep and not tick.paced
            self._cond.notify_all()
        if self._on_tick is not None:
            self._on_tick(tick)

    def now(self) -> float:
        with self._cond:
            if self._t is None and not self._cond.wait_for(lambda: self._t is not None, 10.0):
                raise ClockTimeout(f"no time on {clock_key(self.robot)} within 10 s (is the robot up?)")
            return self._t

    def wait_for(
        self, ready: Callable[[], bool], timeout: float, until: float | None = None, cameras: Iterable[str] = ()
    ) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not (ready() or (until is not None and self._t is not None and reached(self._t, until))):
                self._check_cancelled()
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))  # `ready` may turn true between ticks (a CAN reply)
            return True

    def sleep_until(self, t: float, timeout: float | None = None) -> float:
        if not self.wait_for(lambda: False, 10.0 if timeout is None else timeout, until=t):
            raise ClockTimeout(f"robot time did not reach {t:.6f} within {timeout} s")
        return self.now()

    def wait(self, dt: float, timeout: float | None = None) -> float:
        return self.sleep_until(self.now() + dt, timeout)

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def count(self, sent: int = 0, received: Sequence[float] = (), images: Sequence[float] = ()) -> None:
        """Only a lockstep client's frames are counted; a frame may end a wait."""
        self.notify()

    def track(self, can: bool = False, cameras: bool = False) -> None:
        """Only a lockstep client has a tick barrier."""

    def close(self) -> None:
        self._sub.undeclare()


class _Commander:
    """One part's command topic: the newest command waits for the move before it, then goes through a
    MotionControl (opened at the first command, on its own node of the bus)."""

    def __init__(self, bridge: Ros2Bridge, part: str):
        self.bridge, self.part = bridge, part
        self.joints = bridge.cfg.can.parts[part].joints
        self.topic = f"/{bridge.cfg.name}/{part}_controller/commands"
        key, _ = bridge.node.entity("MS", self.topic, COMMANDS)
        self._pending: np.ndarray | None = None
        self._cond = threading.Condition()
        self._stop = False
        self.done = 0  # moves confirmed
        self.refused: list[str] = []  # why commands were not carried out, in order
        self._mc: MotionControl | None = None
        self._bus: can.BusABC | None = None
        self._thread = threading.Thread(target=self._run, name=f"ros2-{part}-commands", daemon=True)
        self._thread.start()
        self._sub = bridge.session.declare_subscriber(key, self._on_sample)

    def _refuse(self, why: str) -> None:
        log.warning("%s: command refused: %s", self.topic, why)
        self.refused.append(why)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = self.bridge.store.deserialize_cdr(sample.payload.to_bytes(), COMMANDS)
        except Exception as e:  # noqa: BLE001 (a malformed sample is refused, never raised into Zenoh)
            self._refuse(f"not a {COMMANDS} in CDR ({e})")
            return
        rad = np.asarray(msg.data, dtype=float)
        if rad.shape != (len(self.joints),) or not np.all(np.isfinite(rad)):
            names = ", ".join(j.name for j in self.joints)
            self._refuse(f"{len(self.joints)} finite positions (rad) for {names}, got {list(rad)}")
            return
        if self.bridge.time.held:
            self._refuse("a learner holds the robot in lockstep (one commander at a time)")
            return
        with self._cond:
            self._pending = np.degrees(rad)
            self._cond.notify()

    def _motion_control(self) -> MotionControl:
        if self._mc is None:
            from drivers.can.motion_control import MotionControl

            self._bus = make_bus(self.bridge.cfg.can.bus)
            self._mc = MotionControl(self.part, self.joints, self._bus, clock=self.bridge.time).open()
            self._mc.set_control_mode("position")
        return self._mc

    def _run(self) -> None:
        from drivers.can.motion_control import MotionControlError

        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._stop or self._pending is not None)
                if self._stop:
                    return
                target, self._pending = self._pending, None
            try:
                mc = self._motion_control()
                mc.position_move(target)
                mc.wait_motion_done(timeout=MOVE_TIMEOUT)
                self.done += 1
            except Cancelled:  # the bridge stops: the move's wait ends at once
                return
            except (MotionControlError, ClockTimeout, ValueError) as e:
                self._refuse(str(e))

    def close(self) -> None:
        self._sub.undeclare()
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(MOVE_TIMEOUT)
        if self._mc is not None:
            self._mc.close()
        if self._bus is not None:
            self._bus.shutdown()


class Ros2Bridge(Closing):
    """The robot's topics on rmw_zenoh's wire (module docstring), on `session`; `close()` withdraws them."""

    def __init__(self, robot_cfg: Any, session: zenoh.Session, cfg: Any = None):
        # robot_cfg: a drivers.robot.RobotConfig; cfg: a drivers.outlets.Ros2Config (default: robot_cfg.ros2)
        self.cfg, self.session = robot_cfg, session
        self.ros = cfg or robot_cfg.ros2
        self.store = typestore(self.ros.distro)
        self._types = self.store.types
        robot = robot_cfg.name
        joints = [j for part in robot_cfg.can.parts.values() for j in part.joints]
        self._joints = {(j.board, j.channel): (j.name, j.ticks_per_deg) for j in joints}
        self._names = [name for name, _ in self._joints.values()]
        self._deg = dict.fromkeys(self._names, math.nan)
        self._next_joints = -math.inf
        self._last_clock = -math.inf
        self._watched = {"joints": False}  # whether a ROS 2 subscriber matches (`_watch`)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []  # run last first
        self._cams: dict[str, tuple[Publisher, Publisher, CameraInfo]] = {}
        self._subs: dict[str, CameraSubscriber] = {}
        self._bus: can.BusABC | None = None
        self.commanders: list[_Commander] = []
        self.time: TickTime | None = None
        self.node = Node(session, self.ros.domain_id, f"/{robot}", self.ros.node, self.store)
        self._closers.append(self.node.close)
        try:
            self.joints_pub = self._publisher(f"/{robot}/joint_states", JOINT_STATE)
            self.clock_pub = self._publisher("/clock", CLOCK)
            if self.ros.cameras:
                for name, cam in robot_cfg.cameras.items():
                    image = self._publisher(f"/{robot}/{name}/image_raw", IMAGE, drop=True)
                    info = self._publisher(f"/{robot}/{name}/camera_info", CAMERA_INFO)
                    self._cams[name] = (image, info, CameraInfo.from_config(cam))
            self.time = TickTime(session, robot, self._on_tick)
            self._closers.append(self.time.close)
            for part in robot_cfg.can.parts if self.ros.commands else ():
                self.commanders.append(_Commander(self, part))
                self._closers.append(self.commanders[-1].close)
            make_bus(robot_cfg.can.bus).shutdown()  # a bus that does not open fails the start, not a thread later
            self._threads = [
                threading.Thread(target=self._read_bus, name=f"ros2-{robot}-joints", daemon=True),
                threading.Thread(target=self._watch, name=f"ros2-{robot}-watch", daemon=True),
            ]
            for t in self._threads:
                t.start()
        except BaseException:
            self.close()
            raise
        log.info("%s: ROS 2 (rmw_zenoh, domain %d) as node /%s/%s", robot, self.ros.domain_id, robot, self.ros.node)

    # ------------------------------------------------------------ clock and joints

    def _on_tick(self, tick: Tick) -> None:
        if not self.clock_pub.matched:  # nobody subscribes to /clock
            return
        with self._lock:
            if tick.time <= self._last_clock:  # a lockstep stop published again: ROS time never repeats
                return
            self._last_clock = tick.time
            sec, nsec = ros_time(tick.time)
            t = self._types
            self.clock_pub.publish(t[CLOCK](clock=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)), tick.time)

    def _read_bus(self) -> None:
        """The cards' POSITION broadcasts, read as a logger reads them (nothing is sent), on a node of the bus that
        is open only while a ROS 2 subscriber wants the joints (draining 400 frames/s costs a Python thread)."""
        while not self._stop.is_set():
            if not self._watched["joints"]:
                if self._bus is not None:
                    self._bus.shutdown()
                    self._bus = None
                    self._deg = dict.fromkeys(self._names, math.nan)  # stale once the bus opens again
                self._stop.wait(MATCH_POLL)
                continue
            if self._bus is None:
                self._bus = make_bus(self.cfg.can.bus)
            try:
                msg = self._bus.recv(0.1)
            except can.CanError:
                if self._stop.is_set():
                    return
                raise
            if msg is None or msg.arbitration_id >> 8 != p.MsgClass.PERIODIC_MC:
                continue
            try:
                board, t0, t1 = p.decode_position(msg)
            except (p.ProtocolError, ValueError, KeyError):
                continue
            for ch, ticks in ((0, t0), (1, t1)):
                if (j := self._joints.get((board, ch))) is not None:
                    self._deg[j[0]] = ticks / j[1]
            if msg.timestamp >= self._next_joints:
                self._next_joints = max(self._next_joints + 1.0 / self.ros.joint_rate_hz, msg.timestamp)
                self._publish_joints(msg.timestamp)

    def _publish_joints(self, stamp: float) -> None:
        names = [n for n in self._names if not math.isnan(self._deg[n])]
        empty = np.zeros(0, dtype=np.float64)
        position = np.radians([self._deg[n] for n in names]).astype(np.float64)
        msg = self._types[JOINT_STATE](
            header=self._header(stamp, ""), name=names, position=position, velocity=empty, effort=empty
        )
        self.joints_pub.publish(msg, stamp)

    def _header(self, stamp: float, frame_id: str) -> Any:
        sec, nsec = ros_time(stamp)
        time_msg = self._types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return self._types["std_msgs/msg/Header"](stamp=time_msg, frame_id=frame_id)

    # ------------------------------------------------------------ cameras

    def _watch(self) -> None:
        """Look every MATCH_POLL s at who subscribes: the joints are read only while a ROS 2 subscriber matches
        them, and a camera subscribed to only while one wants its images (a simulator renders a camera only for
        matching subscribers), so an unwatched bridge costs little."""
        while not self._stop.wait(MATCH_POLL):
            self._watched = {"joints": self.joints_pub.matched}
            for name, (image, _, _) in self._cams.items():
                wanted, sub = image.matched, self._subs.get(name)
                if wanted and sub is None:
                    on_frame = self._frame_cb(name)
                    self._subs[name] = CameraSubscriber(self.session, self.cfg.name, name, on_frame=on_frame)
                elif not wanted and sub is not None:
                    self._subs.pop(name).close()

    def _frame_cb(self, name: str) -> Callable[[Frame], None]:
        image_pub, info_pub, info = self._cams[name]
        t = self._types
        k = np.array([info.fx, 0.0, info.cx, 0.0, info.fy, info.cy, 0.0, 0.0, 1.0])
        proj = np.array([info.fx, 0.0, info.cx, 0.0, 0.0, info.fy, info.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)

        def on_frame(frame: Frame) -> None:
            header = self._header(frame.stamp, name)
            data = np.ascontiguousarray(frame.image).reshape(-1)
            image_pub.publish(
                t[IMAGE](
                    header=header,
                    height=frame.height,
                    width=frame.width,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=frame.width * 3,
                    data=data,
                ),
                frame.stamp,
            )
            info_pub.publish(
                t[CAMERA_INFO](
                    header=header,
                    height=frame.height,
                    width=frame.width,
                    distortion_model="plumb_bob",
                    d=np.zeros(5),
                    k=k,
                    r=np.eye(3).reshape(-1),
                    p=proj,
                    binning_x=0,
                    binning_y=0,
                    roi=roi,
                ),
                frame.stamp,
            )

        return on_frame

    def _publisher(self, topic: str, ros_type: str, drop: bool = False) -> Publisher:
        pub = self.node.publisher(topic, ros_type, drop)
        self._closers.append(pub.close)
        return pub

    def close(self) -> None:
        """Stop the threads (a move in progress too), withdraw the topics and the node. Idempotent."""
        self._stop.set()
        if self.time is not None:
            self.time.cancel(f"{self.cfg.name}: the ROS 2 bridge stopped")
        for t in self._threads:
            t.join(5.0)
        self._threads = []
        for sub in self._subs.values():
            sub.close()
        self._subs.clear()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        while self._closers:
            self._closers.pop()()
