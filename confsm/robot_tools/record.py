"""Record a robot (cameras, calibration, clock, CAN frames, joint states, marker detections) and a run (the
camera frames the learner used, with their detections, and its steps) to MCAP, and replay a recording onto
Zenoh and the CAN bus in robot-time order.

Every message is JSON with a JSON schema, Foxglove's own where one exists, so Foxglove and `mcap` tools read
the file as it is:

| topic | schema | what |
|---|---|---|
| `/<robot>/cam/<name>/image` | `foxglove.RawImage` (`foxglove.CompressedImage` for JPEG) | camera frames |
| `/<robot>/cam/<name>/calibration` | `foxglove.CameraCalibration` | the camera's intrinsics, with each frame |
| `/<robot>/cam/<name>/marker` | `foxglove.ImageAnnotations` | `detect_marker` on each frame: a circle |
| `/<robot>/clock` | `confsm.Clock` | the robot's clock ticks (Foxglove has no clock schema) |
| `/<robot>/can` | `confsm.CanFrame` | every CAN frame on the bus (id, data base64, robot-time stamp) |
| `/<robot>/joints` | `foxglove.JointStates` | joint angles (rad) decoded from the cards' POSITION broadcasts |
| `/learner/<task>/step` | `confsm.LearnerStep` | a run's stored steps: mode U/S, state, command, confidence |

A marker annotation's metadata holds the detection (`found`, `u`, `v` in [-1, 1], `area` in pixels). A run's
recording (`confsm run/learn --record`) subscribes to the cameras as well: a world in lockstep renders only
the frames a learner waits for, so these are the frames the learner used (a free-running robot's are all its
frames). Log times are robot time (ns since 1970); the file's metadata `robot` holds the robot config (JSON)
and `replay` uses it to open the same bus and Zenoh endpoints.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from drivers import config as _config
from drivers.camera import CameraInfo, CameraSubscriber, Frame, encode_frame, image_key
from drivers.can import protocol as p
from drivers.clock import Tick, clock_key
from drivers.outlets import stamp_ns
from drivers.teardown import Closing

if TYPE_CHECKING:
    import zenoh

    from confsm.config import ExperimentConfig
    from confsm.core.steps import StepRecord
    from confsm.envs.vision import Detection, MarkerConfig
    from drivers.robot import RobotConfig

log = logging.getLogger("confsm.robot_tools.record")

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_B64 = {"type": "string", "contentEncoding": "base64"}
_NUM = {"type": "number"}
_VEC = {"type": ["array", "null"], "items": _NUM}


def _object(title: str, properties: dict[str, dict], description: str | None = None) -> dict:
    """The JSON schema of an object; its title is the schema's name."""
    head = {"title": title} | ({"description": description} if description else {})
    return head | {"type": "object", "properties": properties}


_INT, _BOOL, _STR = {"type": "integer"}, {"type": "boolean"}, {"type": "string"}
_COUNT = {"type": "integer", "minimum": 0}
_OPT_NUM = {"type": ["number", "null"]}

_COLOR = _object("foxglove.Color", {c: _NUM for c in "rgba"}) | {"required": list("rgba")}
_POINT2 = _object("foxglove.Point2", {"x": _NUM, "y": _NUM}) | {"required": ["x", "y"]}
_PAIR = _object("foxglove.KeyValuePair", {"key": _STR, "value": _STR}) | {"required": ["key", "value"]}
_PAIRS = {"type": "array", "items": _PAIR}


def _fixed(n: int) -> dict:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _required(schema: dict, *names: str) -> dict:
    return schema | {"required": list(names)}


# Foxglove's schemas (foxglove-sdk schemas/jsonschema/*.json): the fields we write, with their required ones.
FOXGLOVE = (
    _required(
        _object(
            "foxglove.JointStates",
            {
                "timestamp": _TIME,
                "joints": {
                    "type": "array",
                    "items": _required(
                        _object("foxglove.JointState", {"name": _STR, "position": _NUM, "velocity": _NUM}), "name"
                    ),
                },
            },
            "The state of a set of joints at a given time.",
        ),
        "timestamp",
        "joints",
    ),
    _required(
        _object(
            "foxglove.ImageAnnotations",
            {
                "timestamp": _TIME,
                "circles": {
                    "type": "array",
                    "items": _required(
                        _object(
                            "foxglove.CircleAnnotation",
                            {
                                "timestamp": _TIME,
                                "position": _POINT2,
                                "diameter": _NUM,
                                "thickness": _NUM,
                                "fill_color": _COLOR,
                                "outline_color": _COLOR,
                                "metadata": _PAIRS,
                            },
                        ),
                        "timestamp",
                        "position",
                        "diameter",
                        "thickness",
                        "fill_color",
                        "outline_color",
                    ),
                },
                "points": {"type": "array", "items": {"title": "foxglove.PointsAnnotation", "type": "object"}},
                "texts": {"type": "array", "items": {"title": "foxglove.TextAnnotation", "type": "object"}},
                "metadata": _PAIRS,
            },
            "Array of annotations for a 2D image",
        ),
        "circles",
        "points",
        "texts",
    ),
    _required(
        _object(
            "foxglove.CameraCalibration",
            {
                "timestamp": _TIME,
                "frame_id": _STR,
                "width": _COUNT,
                "height": _COUNT,
                "distortion_model": _STR,
                "D": {"type": "array", "items": _NUM},
                "K": _fixed(9),
                "R": _fixed(9),
                "P": _fixed(12),
            },
            "Camera calibration parameters",
        ),
        "timestamp",
        "frame_id",
        "width",
        "height",
        "distortion_model",
        "D",
        "K",
        "R",
        "P",
    ),
)

SCHEMAS: dict[str, dict] = {
    s["title"]: s
    for s in (
        _object(
            "foxglove.RawImage",
            {
                "timestamp": _TIME,
                "frame_id": _STR,
                "width": _COUNT,
                "height": _COUNT,
                "encoding": _STR,
                "step": _COUNT,
                "data": _B64,
            },
            "A raw image",
        ),
        _object(
            "foxglove.CompressedImage",
            {"timestamp": _TIME, "frame_id": _STR, "data": _B64, "format": _STR},
            "A compressed image",
        ),
        _object("confsm.Clock", {"time": _NUM, "seq": _INT, "frames": _INT, "images": _INT, "lockstep": _BOOL}),
        _object(
            "confsm.CanFrame",
            {"timestamp": _NUM, "id": _INT, "extended": _BOOL, "remote": _BOOL, "dlc": _INT, "data": _B64},
        ),
        _object(
            "confsm.LearnerStep",
            {
                "task": _STR,
                "epoch": _INT,
                "step": _INT,
                "time": _NUM,
                "mode": {"type": "string", "enum": ["U", "S"]},
                **{k: _VEC for k in ("s", "s_next", "u_cmd", "u", "goal")},
                "cell": {"type": ["integer", "null"]},
                **{k: _OPT_NUM for k in ("e_u", "e_s", "c_control", "c_prediction")},
                "clipped": _BOOL,
                "valid": _BOOL,
            },
        ),
        *FOXGLOVE,
    )
}


def _time(t: float) -> dict[str, int]:
    ns = stamp_ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _b64(data: bytes | bytearray | memoryview) -> str:
    return base64.b64encode(bytes(data)).decode("ascii")


class McapLog(Closing):
    """A thread-safe MCAP writer of JSON messages (zstd chunks); `write(topic, schema, t, msg)`."""

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="confsm")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, data)

    def write(self, topic: str, schema: str, t: float, msg: dict, sequence: int = 0) -> None:
        data = json.dumps(msg, separators=(",", ":")).encode()
        ns = stamp_ns(t)
        with self._lock:
            if self._file.closed:
                return
            cid = self._channels.get(topic)
            if cid is None:
                sid = self._schemas.get(schema)
                if sid is None:
                    sid = self._writer.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
                    self._schemas[schema] = sid
                cid = self._channels[topic] = self._writer.register_channel(topic, "json", sid)
            self._writer.add_message(cid, log_time=ns, data=data, publish_time=ns, sequence=sequence)
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._writer.finish()
                self._file.close()


def robot_metadata(robot_cfg: RobotConfig) -> dict[str, dict[str, str]]:
    from confsm.compose import robot_dict

    return {"robot": {"name": robot_cfg.name, "config": json.dumps(robot_dict(robot_cfg))}}


def frame_message(name: str, frame: Frame, data: bytes | memoryview | None = None) -> tuple[str, dict]:
    """(schema, message) of a camera frame: RawImage for rgb8, CompressedImage for JPEG (`data`: the JPEG)."""
    if frame.encoding == "rgb8":
        return "foxglove.RawImage", {
            "timestamp": _time(frame.stamp),
            "frame_id": name,
            "width": frame.width,
            "height": frame.height,
            "encoding": "rgb8",
            "step": frame.width * 3,
            "data": _b64(np.ascontiguousarray(frame.image).data),
        }
    import cv2

    if data is None:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(frame.image), cv2.COLOR_RGB2BGR))
        data = buf.tobytes()
    return "foxglove.CompressedImage", {
        "timestamp": _time(frame.stamp),
        "frame_id": name,
        "format": "jpeg",
        "data": _b64(data),
    }


def calibration(name: str, info: CameraInfo, t: float) -> dict:
    """A camera's `foxglove.CameraCalibration`: pinhole, no distortion (`plumb_bob` with zeros)."""
    return {
        "timestamp": _time(t),
        "frame_id": name,
        "width": info.width,
        "height": info.height,
        "distortion_model": "plumb_bob",
        "D": [0.0] * 5,
        "K": [info.fx, 0.0, info.cx, 0.0, info.fy, info.cy, 0.0, 0.0, 1.0],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "P": [info.fx, 0.0, info.cx, 0.0, 0.0, info.fy, info.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }


MARKER_COLOR = {"r": 1.0, "g": 0.2, "b": 0.8, "a": 1.0}  # magenta: seen on the green marker and the grey scene


def marker_message(t: float, d: Detection | None) -> dict:
    """A detection as `foxglove.ImageAnnotations`: a circle of the blob's area around its centroid (none when
    the marker was not found); the detection itself in the metadata."""
    meta = [{"key": "found", "value": str(d is not None).lower()}]
    circles = []
    if d is not None:
        meta += [{"key": k, "value": f"{v:.6g}"} for k, v in (("u", d.u), ("v", d.v), ("area", float(d.area)))]
        circles.append(
            {
                "timestamp": _time(t),
                "position": {"x": d.x + 0.5, "y": d.y + 0.5},  # Foxglove's origin: the top-left pixel's corner
                "diameter": 2.0 * math.sqrt(max(float(d.area), 1.0) / math.pi),
                "thickness": 2.0,
                "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0},
                "outline_color": MARKER_COLOR,
            }
        )
    return {"timestamp": _time(t), "circles": circles, "points": [], "texts": [], "metadata": meta}


def joints_message(t: float, named: Iterable[tuple[str, float]]) -> dict:
    """Joint angles in degrees as `foxglove.JointStates` (radians, as Foxglove and ROS have them)."""
    return {"timestamp": _time(t), "joints": [{"name": n, "position": math.radians(deg)} for n, deg in named]}


def can_message(msg: can.Message) -> dict:
    return {
        "timestamp": msg.timestamp,
        "id": msg.arbitration_id,
        "extended": msg.is_extended_id,
        "remote": msg.is_remote_frame,
        "dlc": msg.dlc,
        "data": _b64(msg.data),
    }


def joint_table(robot_cfg: RobotConfig) -> dict[tuple[int, int], tuple[str, float]]:
    """(board, channel) -> (joint name, ticks per degree) of every joint on the robot's CAN bus."""
    return {
        (j.board, j.channel): (j.name, j.ticks_per_deg) for part in robot_cfg.can.parts.values() for j in part.joints
    }


def joint_angles(msg: can.Message, joints: dict[tuple[int, int], tuple[str, float]]) -> tuple[int, list] | None:
    """(board, [(joint, degrees)]) of a POSITION broadcast, for the joints in `joints`; None for other frames."""
    try:
        board, t0, t1 = p.decode_position(msg)
    except (p.ProtocolError, ValueError, KeyError):
        return None
    return board, [(j[0], ticks / j[1]) for ch, ticks in ((0, t0), (1, t1)) if (j := joints.get((board, ch)))]


class RobotTap(Closing, ABC):
    """A robot's cameras (given a `session`) and CAN bus (given a `bus`, read on a thread), for a recorder or a
    view: a subclass says what to do with each camera frame and each CAN frame; `close()` stops both."""

    def __init__(self, robot_cfg: RobotConfig, session: zenoh.Session | None, bus: can.BusABC | None, thread: str):
        self.robot, self.bus = robot_cfg.name, bus
        self.joints = joint_table(robot_cfg)
        self._stop = threading.Event()
        cameras = robot_cfg.cameras if session is not None else ()
        self._cams = [CameraSubscriber(session, self.robot, n, on_frame=self._frame_cb(n)) for n in cameras]
        self._thread: threading.Thread | None = None
        if bus is not None:
            self._thread = threading.Thread(target=self._read_bus, name=thread, daemon=True)
            self._thread.start()

    @abstractmethod
    def _frame_cb(self, name: str) -> Callable[[Frame], None]:
        """The callback of camera `name`'s frames."""

    @abstractmethod
    def _on_can(self, msg: can.Message) -> None:
        """Called on the bus thread for each CAN frame."""

    def _read_bus(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except can.CanError:
                if self._stop.is_set():
                    return
                raise
            if msg is not None:
                self._on_can(msg)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        for c in self._cams:
            c.close()


class RobotRecorder(RobotTap):
    """Records a robot's traffic into `out` (a McapLog): with a `session`, its cameras (and the marker in
    each frame, with `marker`: one config for every camera, or one per camera name) and clock; with a `bus`,
    every CAN frame and the joint angles in them.

    Nothing is sent: cameras and the clock are plain subscribers, the bus only receives.
    """

    def __init__(
        self,
        out: McapLog,
        robot_cfg: RobotConfig,
        session: zenoh.Session | None = None,
        bus: can.BusABC | None = None,
        marker: MarkerConfig | Mapping[str, MarkerConfig] | None = None,
    ):
        self.out, self.cfg = out, robot_cfg
        self.markers = dict(marker) if isinstance(marker, Mapping) else dict.fromkeys(robot_cfg.cameras, marker)
        super().__init__(robot_cfg, session, bus, "confsm-record-can")
        self._clock_sub = None if session is None else session.declare_subscriber(clock_key(self.robot), self._on_tick)

    def _frame_cb(self, name: str) -> Callable[[Frame], None]:
        topic = f"/{image_key(self.robot, name)}"
        base = f"/{self.robot}/cam/{name}"
        info = CameraInfo.from_config(self.cfg.cameras[name])

        def on_frame(frame: Frame) -> None:
            schema, msg = frame_message(name, frame)
            self.out.write(topic, schema, frame.stamp, msg, sequence=frame.seq)
            self.out.write(
                f"{base}/calibration",
                "foxglove.CameraCalibration",
                frame.stamp,
                calibration(name, info, frame.stamp),
                frame.seq,
            )
            marker = self.markers.get(name)
            if marker is not None:
                from confsm.envs.vision import detect_marker

                d = detect_marker(np.asarray(frame.image), marker)
                self.out.write(
                    f"{base}/marker",
                    "foxglove.ImageAnnotations",
                    frame.stamp,
                    marker_message(frame.stamp, d),
                    frame.seq,
                )

        return on_frame

    def _on_tick(self, sample: zenoh.Sample) -> None:
        try:
            tick = Tick.decode(bytes(sample.payload.to_bytes()))
        except Exception:  # noqa: BLE001 (a malformed tick is skipped, never raised into Zenoh)
            return
        msg = {
            "time": tick.time,
            "seq": tick.seq,
            "frames": tick.frames,
            "images": tick.images,
            "lockstep": tick.lockstep,
        }
        self.out.write(f"/{self.robot}/clock", "confsm.Clock", tick.time, msg, sequence=tick.seq)

    def _on_can(self, msg: can.Message) -> None:
        self.out.write(f"/{self.robot}/can", "confsm.CanFrame", msg.timestamp, can_message(msg))
        angles = joint_angles(msg, self.joints)
        if angles and angles[1]:
            m = joints_message(msg.timestamp, angles[1])
            self.out.write(f"/{self.robot}/joints", "foxglove.JointStates", msg.timestamp, m)

    def close(self) -> None:
        super().close()
        if self._clock_sub is not None:
            self._clock_sub.undeclare()


def run_markers(exp: ExperimentConfig) -> dict[str, MarkerConfig]:
    """camera -> the marker config an experiment's marker tasks detect in it (what a run's recording annotates)."""
    from confsm.envs.vision import MarkerConfig

    out = {}
    for name, task in exp.tasks.items():
        if task.state.kind == "marker":
            marker = _config.from_dict(MarkerConfig, task.state.marker_params, path=f"tasks.{name}.state.marker_params")
            out.update(dict.fromkeys(task.state.cameras, marker))
    return out


def _vec(v: np.ndarray | None) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def step_message(rec: StepRecord) -> dict:
    """A stored step (`confsm.run.store.StepRecord`) as a `confsm.LearnerStep` message."""
    return {
        "task": rec.task,
        "epoch": rec.epoch,
        "step": rec.step,
        "time": rec.time,
        "mode": rec.mode,
        "s": _vec(rec.s),
        "s_next": _vec(rec.s_next),
        "u_cmd": _vec(rec.u_cmd),
        "u": _vec(rec.u),
        "goal": _vec(rec.goal),
        "cell": rec.cell,
        "e_u": rec.e_u,
        "e_s": rec.e_s,
        "c_control": rec.c_control,
        "c_prediction": rec.c_prediction,
        "clipped": bool(rec.clipped),
        "valid": bool(rec.valid),
    }


def write_steps(out: McapLog, records: Iterable) -> int:
    n = 0
    for rec in records:
        out.write(f"/learner/{rec.task}/step", "confsm.LearnerStep", rec.time, step_message(rec), sequence=rec.step)
        n += 1
    return n


FIRST_WITHIN = 10.0  # wall s a recording waits for its first message before it gives up: nothing is up


class NothingReceived(RuntimeError):
    """A recording got no message within `within` wall s: no robot side is up where it listens."""

    def __init__(self, within: float):
        super().__init__(f"nothing received within {within:g} s")
        self.within = within


def record_robot(
    robot_cfg: RobotConfig,
    path: str | Path,
    duration: float | None,
    session: zenoh.Session,
    bus: can.BusABC,
    marker: MarkerConfig | None = None,
    stop: threading.Event | None = None,
    first_within: float = FIRST_WITHIN,
) -> dict[str, int]:
    """Record `robot_cfg`'s robot through `session` and `bus` for `duration` wall seconds (None: until
    `stop` is set; a set `stop` also ends a recording with a duration); returns the message count per topic.

    A recording that receives nothing within `first_within` wall s (or its duration, if shorter) and was
    not stopped removes its file and raises NothingReceived."""
    stop = stop if stop is not None else threading.Event()
    end = math.inf if duration is None else time.monotonic() + duration
    with McapLog(path, robot_metadata(robot_cfg)) as out, RobotRecorder(out, robot_cfg, session, bus, marker):
        first = min(time.monotonic() + first_within, end)
        while not out.counts and time.monotonic() < first and not stop.wait(0.05):
            pass
        if out.counts:
            stop.wait(None if duration is None else max(end - time.monotonic(), 0.0))
    if not out.counts and not stop.is_set():
        Path(path).unlink(missing_ok=True)
        raise NothingReceived(min(first_within, duration if duration is not None else math.inf))
    # Counted once the file is closed: a camera callback still running as the recorder closes may write
    # one more message, and the counts must be the file's.
    return dict(out.counts)


# ------------------------------------------------------------------ replay


def read_robot_config(path: str | Path):
    """The robot config stored in a recording's metadata (None if it has none)."""
    from mcap.reader import make_reader

    from drivers.robot import RobotConfig

    with open(path, "rb") as f:
        for md in make_reader(f).iter_metadata():
            if md.name == "robot":
                return _config.from_dict(RobotConfig, json.loads(md.metadata["config"]), source=str(path))
    return None


def replay(
    path: str | Path,
    session: zenoh.Session | None = None,
    bus: can.BusABC | None = None,
    robot: str | None = None,
    speed: float | None = 1.0,
    stop: threading.Event | None = None,
    robot_cfg: RobotConfig | None = None,
) -> dict[str, int]:
    """Publish a recording's camera frames and clock (on `session`) and CAN frames (on `bus`) in log-time
    order, paced at `speed` x robot time (None: as fast as possible), under robot name `robot` (default:
    the recorded one). Camera frames keep their capture stamps and sequence numbers, CAN frames their
    timestamps; the cameras of `robot_cfg` (default: the recorded robot config) answer their `info`
    queries as the robot's do. Returns the count sent per kind."""
    from dataclasses import asdict

    import zenoh
    from mcap.reader import make_reader

    from drivers.camera import CameraInfo, info_key
    from drivers.clock import ClockPublisher

    if robot_cfg is None and session is not None:
        robot_cfg = read_robot_config(path)
    cams: dict[str, Any] = {}
    infos: list[Any] = []
    clock_pub = None
    sent = {"image": 0, "clock": 0, "can": 0}
    t0_wall = t0_log = None
    try:
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if stop is not None and stop.is_set():
                    break
                kind = _kind(channel.topic, schema.name if schema else "")
                if kind is None or (kind == "can" and bus is None) or (kind != "can" and session is None):
                    continue
                if speed is not None:
                    if t0_wall is None:
                        t0_wall, t0_log = time.monotonic(), message.log_time
                    delay = t0_wall + (message.log_time - t0_log) / 1e9 / speed - time.monotonic()
                    if delay > 0:
                        if stop is None:
                            time.sleep(delay)
                        elif stop.wait(delay):
                            break  # stopped in a gap of the recording: at once, not after it
                m = json.loads(message.data)
                name = robot or channel.topic.strip("/").split("/", 1)[0]
                if kind == "image":
                    cam = channel.topic.strip("/").split("/")[2]
                    data = base64.b64decode(m["data"])
                    if schema.name == "foxglove.RawImage":
                        rgb = np.frombuffer(data, np.uint8).reshape(m["height"], m["width"], 3)
                    else:
                        import cv2

                        rgb = cv2.cvtColor(
                            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
                        )
                    key = image_key(name, cam)
                    if key not in cams:  # as the robot's CameraPublisher: drop, never block
                        cams[key] = session.declare_publisher(
                            key, congestion_control=zenoh.CongestionControl.DROP, express=True
                        )
                        cam_cfg = robot_cfg.cameras.get(cam) if robot_cfg is not None else None
                        if cam_cfg is not None:
                            ikey, answer = info_key(name, cam), json.dumps(asdict(CameraInfo.from_config(cam_cfg)))
                            infos.append(session.declare_queryable(ikey, lambda q, k=ikey, a=answer: q.reply(k, a)))
                    stamp = m["timestamp"]["sec"] + m["timestamp"]["nsec"] / 1e9
                    # the recorded sequence number and capture stamp in the robot's frame header
                    cams[key].put(encode_frame(message.sequence, stamp, np.ascontiguousarray(rgb)))
                    sent["image"] += 1
                elif kind == "clock":
                    if clock_pub is None:
                        clock_pub = ClockPublisher(session, name)
                    clock_pub.publish(m["time"], m["seq"], m["frames"], m["images"], m["lockstep"])
                    sent["clock"] += 1
                else:
                    msg = can.Message(
                        timestamp=m["timestamp"],
                        arbitration_id=m["id"],
                        is_extended_id=m["extended"],
                        is_remote_frame=m["remote"],
                        dlc=m["dlc"],
                        data=base64.b64decode(m["data"]),
                    )
                    bus.send(msg)
                    sent["can"] += 1
    finally:
        for pub in [*cams.values(), *infos]:
            pub.undeclare()
        if clock_pub is not None:
            clock_pub.close()
    return sent


def _kind(topic: str, schema: str) -> str | None:
    if schema in ("foxglove.RawImage", "foxglove.CompressedImage"):
        return "image"
    if schema == "confsm.Clock":
        return "clock"
    if schema == "confsm.CanFrame":
        return "can"
    return None
