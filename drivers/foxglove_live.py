"""Foxglove live: a robot over the Foxglove WebSocket protocol (`foxglove-sdk`), on 127.0.0.1 by default.

    foxglove: {enabled: true, port: 8765}     # in a robot YAML: the simulator or `confsm robot` starts it

Open Foxglove, "Open connection", `ws://127.0.0.1:8765`. Channels, in Foxglove's own schemas (log time =
robot time):

| topic | schema | what |
|---|---|---|
| `/<robot>/cam/<name>/image` | `foxglove.RawImage` (`foxglove.CompressedImage` for a JPEG camera) | frames |
| `/<robot>/cam/<name>/calibration` | `foxglove.CameraCalibration` | the camera's pinhole intrinsics, with each frame |
| `/<robot>/cam/<name>/marker` | `foxglove.ImageAnnotations` | the marker found in each frame (given `annotate`) |
| `/<robot>/joints` | `foxglove.JointStates` | joint angles (rad) from the cards' POSITION broadcasts |
| `/<robot>/clock` | `confsm.Clock` (JSON) | the clock's ticks (Foxglove has no clock schema) |

More images (a learner's confidence maps) go out through `image(topic, rgb, stamp)`. A camera is subscribed
to only while a Foxglove client subscribes to its image channel, so an unwatched server makes a simulator
render nothing. The CAN bus is only read.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import zenoh

from drivers.camera import CameraInfo, CameraSubscriber, Frame
from drivers.can import protocol as p
from drivers.can.bus import make_bus
from drivers.clock import Tick, clock_key
from drivers.outlets import stamp_ns as ns
from drivers.teardown import Closing

log = logging.getLogger(__name__)

CLOCK_SCHEMA = {
    "title": "confsm.Clock",
    "type": "object",
    "properties": {
        "time": {"type": "number"},
        "seq": {"type": "integer"},
        "frames": {"type": "integer"},
        "images": {"type": "integer"},
        "lockstep": {"type": "boolean"},
    },
}
JOINT_PERIOD = 0.02  # robot s between JointStates messages (50 Hz)
MARKER_COLOR = (1.0, 0.2, 0.8, 1.0)  # magenta: visible on the green marker and the grey scene

# What a marker annotation is made of: the centroid (u, v) in pixels and a diameter, or None (not found).
Annotate = Callable[[str, Frame], "tuple[float, float, float] | None"]


def timestamp(t: float) -> Any:
    from foxglove.messages import Timestamp

    n = ns(t)
    return Timestamp(sec=n // 1_000_000_000, nsec=n % 1_000_000_000)


def calibration(name: str, info: CameraInfo, t: float) -> Any:
    """A camera's `foxglove.CameraCalibration`: pinhole, no distortion (`plumb_bob` with zeros)."""
    from foxglove.messages import CameraCalibration

    k = [info.fx, 0.0, info.cx, 0.0, info.fy, info.cy, 0.0, 0.0, 1.0]
    proj = [info.fx, 0.0, info.cx, 0.0, 0.0, info.fy, info.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    return CameraCalibration(
        timestamp=timestamp(t),
        frame_id=name,
        width=info.width,
        height=info.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=k,
        R=r,
        P=proj,
    )


def marker_annotations(t: float, found: tuple[float, float, float] | None) -> Any:
    """`foxglove.ImageAnnotations` of a marker: a circle around its centroid, none when it was not found."""
    from foxglove.messages import CircleAnnotation, Color, ImageAnnotations, Point2

    circles = []
    if found is not None:
        u, v, diameter = found
        circles.append(
            CircleAnnotation(
                timestamp=timestamp(t),
                position=Point2(x=u, y=v),
                diameter=diameter,
                thickness=2.0,
                fill_color=Color(r=0.0, g=0.0, b=0.0, a=0.0),
                outline_color=Color(r=MARKER_COLOR[0], g=MARKER_COLOR[1], b=MARKER_COLOR[2], a=MARKER_COLOR[3]),
            )
        )
    return ImageAnnotations(timestamp=timestamp(t), circles=circles, points=[], texts=[])


class FoxgloveLive(Closing):
    """A Foxglove WebSocket server with a robot's channels (module docstring); `close()` stops it.

    `session` reaches the robot's cameras and clock; the joints come from the robot's CAN bus (a node of
    its own, only read). `annotate(camera, frame)` finds the marker in a frame (a learner knows how).
    """

    def __init__(
        self,
        robot_cfg: Any,  # a drivers.robot.RobotConfig; None: no robot, only `image`
        session: zenoh.Session | None,
        cfg: Any = None,  # a drivers.outlets.FoxgloveConfig (default: robot_cfg.foxglove)
        annotate: Annotate | None = None,
        read_bus: bool = True,
    ):
        import foxglove
        from foxglove.channels import (
            CameraCalibrationChannel,
            CompressedImageChannel,
            ImageAnnotationsChannel,
            JointStatesChannel,
            RawImageChannel,
        )

        self.cfg = cfg or robot_cfg.foxglove
        self.robot, self.session = (robot_cfg.name if robot_cfg is not None else ""), session
        self.annotate = annotate
        self._stop = threading.Event()
        self._lock = threading.Lock()  # channels made on the fly (`image`)
        self._subs: dict[str, CameraSubscriber] = {}
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._clock_sub = None
        self._cams: dict[str, tuple[Any, Any, Any, CameraInfo]] = {}
        self._images: dict[str, Any] = {}
        self._read = False  # whether the joints are read from the bus
        self.context = foxglove.Context()  # channels of this server only, not the process-wide default
        self.server = foxglove.start_server(
            name=f"confsm {self.robot}", host=self.cfg.host, port=self.cfg.port, context=self.context
        )
        self.port = self.server.port
        if robot_cfg is None:  # a server for `image` alone (a learner without a robot)
            return
        try:
            ctx = self.context
            for name, cam in robot_cfg.cameras.items() if self.cfg.cameras else ():
                base = f"/{self.robot}/cam/{name}"
                kind = CompressedImageChannel if cam.encoding == "jpeg" else RawImageChannel
                self._cams[name] = (
                    kind(f"{base}/image", context=ctx),
                    CameraCalibrationChannel(f"{base}/calibration", context=ctx),
                    ImageAnnotationsChannel(f"{base}/marker", context=ctx) if annotate is not None else None,
                    CameraInfo.from_config(cam),
                )
            self._joints_ch = JointStatesChannel(f"/{self.robot}/joints", context=ctx)
            self._clock_ch = foxglove.Channel(
                f"/{self.robot}/clock", schema=CLOCK_SCHEMA, message_encoding="json", context=ctx
            )
            joints = [j for part in robot_cfg.can.parts.values() for j in part.joints]
            self._table = {(j.board, j.channel): (j.name, j.ticks_per_deg) for j in joints}
            self._rad = {j.name: math.nan for j in joints}
            self._next_joints = -math.inf
            self._clock_sub = session.declare_subscriber(clock_key(self.robot), self._on_tick)
            self._read, self._bus_cfg = read_bus and bool(joints), robot_cfg.can.bus
            if self._read:
                make_bus(self._bus_cfg).shutdown()  # a bus that does not open fails the start, not a thread later
            self._thread = threading.Thread(target=self._run, name=f"foxglove-{self.robot}", daemon=True)
            self._thread.start()
        except BaseException:
            self.close()
            raise
        log.info("%s: Foxglove live on ws://%s:%d", self.robot, self.cfg.host, self.port)

    # ------------------------------------------------------------ channels

    def image(self, topic: str, rgb: np.ndarray, t: float, frame_id: str = "") -> None:
        """Log an HxWx3 uint8 RGB image on `topic` (`foxglove.RawImage`; the channel is made on first use)."""
        from foxglove.channels import RawImageChannel
        from foxglove.messages import RawImage

        with self._lock:
            ch = self._images.get(topic)
            if ch is None:
                ch = self._images[topic] = RawImageChannel(topic, context=self.context)
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        msg = RawImage(
            timestamp=timestamp(t),
            frame_id=frame_id,
            width=w,
            height=h,
            encoding="rgb8",
            step=w * 3,
            data=rgb.tobytes(),
        )
        ch.log(msg, log_time=ns(t))

    def _on_tick(self, sample: zenoh.Sample) -> None:
        if not self._clock_ch.has_sinks():
            return
        try:
            tick = Tick.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 (a malformed tick is skipped, never raised into Zenoh)
            return
        msg = {"time": tick.time, "seq": tick.seq, "frames": tick.frames, "images": tick.images}
        self._clock_ch.log(json.dumps(msg | {"lockstep": tick.lockstep}).encode(), log_time=ns(tick.time))

    def _frame_cb(self, name: str) -> Callable[[Frame], None]:
        from foxglove.messages import CompressedImage, RawImage

        image_ch, calib_ch, marker_ch, info = self._cams[name]

        def on_frame(frame: Frame) -> None:
            t, when = frame.stamp, ns(frame.stamp)
            if info.encoding == "jpeg":
                import cv2

                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(frame.image), cv2.COLOR_RGB2BGR))
                msg = CompressedImage(timestamp=timestamp(t), frame_id=name, data=buf.tobytes(), format="jpeg")
            else:
                data = np.ascontiguousarray(frame.image).tobytes()
                msg = RawImage(
                    timestamp=timestamp(t),
                    frame_id=name,
                    width=frame.width,
                    height=frame.height,
                    encoding="rgb8",
                    step=frame.width * 3,
                    data=data,
                )
            image_ch.log(msg, log_time=when)
            calib_ch.log(calibration(name, info, t), log_time=when)
            if marker_ch is not None:
                marker_ch.log(marker_annotations(t, self.annotate(name, frame)), log_time=when)

        return on_frame

    def _joints(self, msg: can.Message) -> None:
        from foxglove.messages import JointState, JointStates

        try:
            board, t0, t1 = p.decode_position(msg)
        except (p.ProtocolError, ValueError, KeyError):
            return
        for ch, ticks in ((0, t0), (1, t1)):
            if (j := self._table.get((board, ch))) is not None:
                self._rad[j[0]] = math.radians(ticks / j[1])
        if msg.timestamp < self._next_joints:
            return
        self._next_joints = max(self._next_joints + JOINT_PERIOD, msg.timestamp)
        joints = [JointState(name=n, position=r) for n, r in self._rad.items() if not math.isnan(r)]
        self._joints_ch.log(JointStates(timestamp=timestamp(msg.timestamp), joints=joints), log_time=ns(msg.timestamp))

    def _run(self) -> None:
        """Read the bus (POSITION broadcasts) while a client subscribes to the joints, on a node of the bus open
        only then, and subscribe to a camera while a client subscribes to it."""
        while not self._stop.is_set():
            self._watch_cameras()
            if not (self._read and self._joints_ch.has_sinks()):
                if self._bus is not None:
                    self._bus.shutdown()
                    self._bus = None
                self._stop.wait(0.1)
                continue
            if self._bus is None:
                self._bus = make_bus(self._bus_cfg)
            for _ in range(50):  # ~0.1 s of broadcasts between looks at the subscribers
                try:
                    msg = self._bus.recv(0.01)
                except can.CanError:
                    if self._stop.is_set():
                        return
                    raise
                if msg is not None and msg.arbitration_id >> 8 == p.MsgClass.PERIODIC_MC:
                    self._joints(msg)

    def _watch_cameras(self) -> None:
        for name, (image_ch, *_rest) in self._cams.items():
            wanted, sub = image_ch.has_sinks(), self._subs.get(name)
            if wanted and sub is None:
                self._subs[name] = CameraSubscriber(self.session, self.robot, name, on_frame=self._frame_cb(name))
            elif not wanted and sub is not None:
                self._subs.pop(name).close()

    def close(self) -> None:
        """Stop the thread, the camera subscriptions and the server. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        for sub in self._subs.values():
            sub.close()
        self._subs.clear()
        if self._clock_sub is not None:
            self._clock_sub.undeclare()
            self._clock_sub = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        if self.server is not None:
            self.server.stop()
            self.server = None
