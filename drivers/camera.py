"""Camera frames over Zenoh: a publisher for camera drivers (or the simulator) and a newest-frame subscriber.

Wire format of `<robot>/cam/<name>/image`: a 32-byte little-endian header then the pixel bytes.

    offset size  field
    0      4     magic b"CFRM"
    4      1     version (FRAME_VERSION)
    5      1     encoding (0 rgb8, 1 jpeg)
    6      2     reserved, 0
    8      8     seq (uint64, from 1, per publisher)
    16     8     capture stamp (float64 seconds, in the robot's clock)
    24     2     width
    26     2     height
    28     4     number of pixel bytes that follow (rgb8: width * height * 3)

`<robot>/cam/<name>/info` is a queryable answering JSON: width, height, fx, fy, cx, cy, encoding, rate_hz.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import random
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import zenoh

from drivers.camera_config import CameraConfig
from drivers.clock import RobotTime
from drivers.teardown import Closing

log = logging.getLogger(__name__)

FRAME_MAGIC = b"CFRM"
FRAME_VERSION = 1
_HEADER = struct.Struct("<4sBBHQdHHI")
HEADER_SIZE = _HEADER.size  # 32
# Robot s the client's latest tick may trail the robot side's time beyond a frame period: robot sides publish
# their time every 10 ms when free (sim `clock_period_ms`, `WallClockPublisher`), and a lockstep world stops at
# a frame up to its 1 ms step after the frame's due time, one frame period at most after the stop the client has.
TICK_LAG = 0.01
ENCODINGS = ("rgb8", "jpeg")  # index = wire code


def image_key(robot: str, name: str) -> str:
    return f"{robot}/cam/{name}/image"


def info_key(robot: str, name: str) -> str:
    return f"{robot}/cam/{name}/info"


class CameraTimeout(TimeoutError):
    """No answer from a camera within the wall-time timeout."""


class FrameTimeout(CameraTimeout):
    """No frame captured after the requested time arrived in time."""


@dataclass(frozen=True, eq=False)  # eq would compare the arrays elementwise and fail
class Frame:
    """One decoded frame. `image` is HxWx3 uint8 RGB and read-only for raw frames (a view of the payload)."""

    seq: int
    stamp: float
    width: int
    height: int
    encoding: str
    image: np.ndarray


@dataclass(frozen=True)
class CameraInfo:
    """What the `info` queryable answers: size, pinhole intrinsics (pixels), encoding, rate (robot clock)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    encoding: str
    rate_hz: float

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> CameraInfo:
        cx, cy = cfg.principal_point
        return cls(cfg.width, cfg.height, cfg.fx, cfg.fy, cx, cy, cfg.encoding, cfg.rate_hz)


def _check_rgb(rgb: np.ndarray, width: int | None = None, height: int | None = None) -> None:
    shape_ok = rgb.ndim == 3 and rgb.shape[2] == 3 and (width is None or rgb.shape[:2] == (height, width))
    if not shape_ok or rgb.dtype != np.uint8:
        want = f"{height}x{width}x3" if width is not None else "HxWx3"
        raise ValueError(f"expected a {want} uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")


def encode_frame(seq: int, stamp: float, rgb: np.ndarray, encoding: str = "rgb8", jpeg_quality: int = 90) -> bytes:
    """Header + pixels as one `bytes` (one copy of the pixels for rgb8)."""
    _check_rgb(rgb)
    h, w = rgb.shape[:2]
    if encoding == "rgb8":
        pixels = memoryview(np.ascontiguousarray(rgb))  # no copy when already contiguous
    elif encoding == "jpeg":
        import cv2  # only JPEG needs OpenCV, which is slow to import

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        pixels = memoryview(buf)
    else:
        raise ValueError(f"encoding must be one of {ENCODINGS}, not {encoding!r}")
    header = _HEADER.pack(FRAME_MAGIC, FRAME_VERSION, ENCODINGS.index(encoding), 0, seq, stamp, w, h, pixels.nbytes)
    return b"".join((header, pixels))


def parse_header(data: bytes) -> tuple[int, float, int, int, str]:
    """Check a payload and return (seq, stamp, width, height, encoding); ValueError says what is wrong."""
    if len(data) < HEADER_SIZE:
        raise ValueError(f"short payload: {len(data)} bytes, header alone is {HEADER_SIZE}")
    magic, version, enc, _, seq, stamp, w, h, n = _HEADER.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise ValueError(f"bad magic {magic!r}")
    if version != FRAME_VERSION:
        raise ValueError(f"frame version {version}, this reader knows {FRAME_VERSION}")
    if enc >= len(ENCODINGS):
        raise ValueError(f"unknown encoding code {enc}")
    if len(data) - HEADER_SIZE != n:
        raise ValueError(f"size mismatch: header says {n} pixel bytes, payload has {len(data) - HEADER_SIZE}")
    if enc == 0 and n != w * h * 3:
        raise ValueError(f"size mismatch: {w}x{h} rgb8 needs {w * h * 3} bytes, header says {n}")
    if n == 0:  # OpenCV raises its own error type on an empty JPEG
        raise ValueError("no pixel bytes")
    return seq, stamp, w, h, ENCODINGS[enc]


def decode_image(data: bytes, width: int, height: int, encoding: str) -> np.ndarray:
    """Pixels of a checked payload: a zero-copy view for rgb8, a decoded array for JPEG."""
    if encoding == "rgb8":  # read-only, as `data` is bytes
        return np.ndarray((height, width, 3), np.uint8, data, HEADER_SIZE)
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8, offset=HEADER_SIZE), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != (height, width, 3):
        got = None if bgr is None else bgr.shape
        raise ValueError(f"JPEG does not decode to {width}x{height} RGB (got {got})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_frame(data: bytes) -> Frame:
    """Check and decode one payload; ValueError says what is wrong. Raw pixels are a view of `data`."""
    seq, stamp, w, h, enc = parse_header(data)
    return Frame(seq, stamp, w, h, enc, decode_image(data, w, h, enc))


class CameraPublisher(Closing):
    """Publishes one camera's frames on `<robot>/cam/<name>/image` and answers `<robot>/cam/<name>/info`.

    Congestion control is DROP: a slow subscriber loses frames, it never blocks the camera. A frame a lockstep
    learner waits for (`publish(..., awaited=True)`) goes out with BLOCK instead: the world stands still until it
    arrives, so dropping it saves nothing and costs the learner's barrier (`drivers.clock.BARRIER_TIMEOUT`) and
    the run's determinism (Zenoh drops a frame its queue cannot take within a few ms, as on a loaded machine).
    With `cfg.drop` > 0 (fault injection) that share of frames is lost here, seeded by `cfg.drop_seed`:
    a lost frame takes its sequence number (subscribers see the gap) and is counted in `dropped`.
    The session belongs to the caller; `close()` undeclares what this object declared.
    """

    def __init__(self, session: zenoh.Session, robot: str, name: str, cfg: CameraConfig):
        if not (0 < cfg.width < 65536 and 0 < cfg.height < 65536):
            raise ValueError(f"{robot}/{name}: width and height must fit the frame header (1..65535)")
        self.robot, self.name, self.cfg = robot, name, cfg
        self.info = CameraInfo.from_config(cfg)
        self._seq = 0
        self._lock = threading.Lock()
        self._drops = random.Random(cfg.drop_seed)
        self.dropped = 0
        # One reused buffer for raw frames: Zenoh copies a bytearray when it is put, and that copy is
        # much cheaper than putting a fresh `bytes` per frame (a new large allocation each time).
        self._buf = bytearray(HEADER_SIZE + cfg.width * cfg.height * 3)
        self._pixels = np.frombuffer(self._buf, np.uint8, offset=HEADER_SIZE).reshape(cfg.height, cfg.width, 3)
        self._pub = session.declare_publisher(
            image_key(robot, name), congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        # Zenoh sets congestion control per publisher, not per put: the awaited frames have their own.
        self._awaited = session.declare_publisher(
            image_key(robot, name), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        self._info_json = json.dumps(asdict(self.info))
        self._queryable = session.declare_queryable(info_key(robot, name), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(info_key(self.robot, self.name), self._info_json)

    @property
    def buffer(self) -> np.ndarray:
        """The outgoing frame's HxWx3 pixels: render into it (e.g. MuJoCo `render(out=...)`) and pass it to
        `publish` to save a copy. Write to it only from the thread that publishes."""
        return self._pixels

    @property
    def subscribed(self) -> bool:
        """Whether any subscriber matches now (a simulator may skip rendering while nobody watches)."""
        return self._pub.matching_status.matching

    def publish(self, rgb: np.ndarray, stamp: float, awaited: bool = False) -> int:
        """Send one HxWx3 uint8 RGB frame captured at `stamp` (robot clock); returns its sequence number (a
        dropped frame has one too). `awaited`: a lockstep learner waits for it, Zenoh must not drop it."""
        cfg = self.cfg
        rendered_in_place = rgb is self._pixels  # our own buffer: shape and dtype are right, skip the check
        if not rendered_in_place:
            _check_rgb(rgb, cfg.width, cfg.height)
        with self._lock:
            self._seq += 1
            if cfg.drop and self._drops.random() < cfg.drop:
                self.dropped += 1
                return self._seq
            pub = self._awaited if awaited else self._pub
            if cfg.encoding == "rgb8":
                n = self._pixels.nbytes
                _HEADER.pack_into(
                    self._buf, 0, FRAME_MAGIC, FRAME_VERSION, 0, 0, self._seq, stamp, cfg.width, cfg.height, n
                )
                if not rendered_in_place:
                    self._pixels[...] = rgb
                pub.put(self._buf)
            else:
                pub.put(encode_frame(self._seq, stamp, rgb, cfg.encoding, cfg.jpeg_quality))
            return self._seq

    def get_state(self) -> dict:
        """What decides the next frames' fate (the drop stream), as plain values: a simulator's snapshot."""
        version, internal, gauss = self._drops.getstate()
        return {"drops": [version, list(internal), gauss]}

    def set_state(self, state: dict) -> None:
        version, internal, gauss = state["drops"]
        self._drops.setstate((version, tuple(internal), gauss))

    def close(self) -> None:
        if self.cfg.drop:
            log.info(
                "%s: %d of %d frames dropped (drop %g)",
                image_key(self.robot, self.name),
                self.dropped,
                self._seq,
                self.cfg.drop,
            )
        self._queryable.undeclare()
        self._awaited.undeclare()
        self._pub.undeclare()


class CameraSubscriber(Closing):
    """Keeps the newest frame of `<robot>/cam/<name>/image`, and optionally hands each frame to a callback.

    Without `on_frame`, the Zenoh callback only keeps a reference to the newest payload, so it stays
    short whatever the frame size; the payload is copied out, checked and decoded when a frame is
    asked for (`latest`, `frame_after`), in the caller's thread, and a payload replaced by a newer one
    before anyone asked is never decoded.

    With `on_frame`, every payload is decoded in Zenoh's callback thread and the `Frame` is passed to
    `on_frame(frame)` there (like a ROS subscriber callback): no thread hand-off, the lowest latency.
    It runs once per frame, in order, and delays the frames behind it: keep it short or hand the
    frame to your own thread. An exception from it is logged and counted in `callback_errors`; the
    subscription goes on. `latest` and `frame_after` work as well.

    Malformed payloads are counted in `malformed`, logged and skipped (never raised into Zenoh's
    thread); `received` counts every arrival. Well-formed frames that disagree with the camera's
    `info` (size, encoding: given, or taken from the first `info()` answer) or carry a stamp that
    is not finite are rejected, counted by kind in `rejected` and never become the newest frame;
    the first rejection of each kind is logged (one warning line naming the camera), the rest only
    counted, so a forged stream cannot flood the log.

    With a `clock` (which needs `info`: its rate bounds the stamps), every arrival's header is checked
    in Zenoh's thread, and a frame stamped more than one frame period (plus TICK_LAG) after the
    clock's robot time is rejected as `future`: it can neither displace the real newest frame nor
    count in a lockstep tick's barrier. `frame_after` waits through the clock (`RobotTime.wait_for`),
    so that a lockstep simulator knows the learner waits for this camera and renders it.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        name: str,
        on_demand: bool = False,
        on_frame: Callable[[Frame], object] | None = None,
        clock: RobotTime | None = None,
        info: CameraInfo | None = None,
    ):
        if on_demand and on_frame is not None:
            raise ValueError("on_frame needs a standing subscription, not on_demand")
        self.robot, self.name = robot, name
        self._session = session
        # on_demand: subscribe only while `frame_after` waits. A learner that needs one frame per
        # step then leaves the camera unmatched in between, and a driver that renders or encodes
        # only for matching subscribers (the simulator does) does no work for frames nobody reads.
        self.on_demand = on_demand
        self._on_frame = on_frame
        self._clock = clock
        if clock is not None:
            if info is None:
                raise ValueError(f"{image_key(robot, name)}: a subscriber with a clock needs the camera's info")
            clock.now()  # it has time before any arrival asks it (arrivals must not wait for a first tick)
            clock.track(cameras=True)
        self._cond = threading.Condition(threading.Lock())
        self._pending: zenoh.ZBytes | bytes | None = None  # newest payload, not decoded yet
        self._frame: Frame | None = None  # newest decoded frame
        self._waiting = 0  # threads in `frame_after`'s wait: notify only then (notify_all is not free)
        self._demand = threading.Lock()  # on_demand: guards `_users` and declaring/undeclaring `_sub`
        self._users = 0  # on_demand: threads inside `frame_after`
        self.received = 0
        self.malformed = 0
        self.callback_errors = 0
        self.expected = info  # what every frame must match (None: not known yet)
        self.rejected: collections.Counter[str] = collections.Counter()  # by kind: size, encoding, stamp, future
        self._sub = None if on_demand else self._declare()

    def _declare(self) -> zenoh.Subscriber:
        on_sample = self._on_sample if self._on_frame is None else self._on_sample_decode
        return self._session.declare_subscriber(image_key(self.robot, self.name), on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._clock is None:
            payload = sample.payload
            if len(payload) < HEADER_SIZE:
                self._arrived(error=f"short payload: {len(payload)} bytes, header alone is {HEADER_SIZE}")
            else:
                self._arrived(pending=payload)
            return
        # With a clock the header is checked on arrival (a forged frame must not displace the real newest one)
        # and the stamp counted (the lockstep barrier): copy the payload here, once (ZBytes has no buffer
        # view), so that the header can be read and the decode copies nothing more.
        payload = sample.payload.to_bytes()
        now = self._clock.now()  # before our lock: the clock holds its own while it asks `newest_after`
        try:
            _, stamp, w, h, enc = parse_header(payload)
        except ValueError as e:
            self._arrived(error=e)
        else:
            self._arrived(pending=payload, header=(stamp, w, h, enc, now))

    def _on_sample_decode(self, sample: zenoh.Sample) -> None:
        now = None if self._clock is None else self._clock.now()
        try:
            frame, error = decode_frame(sample.payload.to_bytes()), None
        except ValueError as e:
            frame, error = None, e
        if not self._arrived(frame=frame, error=error, now=now):
            return
        try:
            self._on_frame(frame)
        except Exception:
            with self._cond:
                self.callback_errors += 1
            log.exception("%s: on_frame raised on frame %d", image_key(self.robot, self.name), frame.seq)

    def _arrived(
        self,
        pending: zenoh.ZBytes | bytes | None = None,
        frame: Frame | None = None,
        error: object = None,
        header: tuple[float, int, int, str, float] | None = None,
        now: float | None = None,
    ) -> bool:
        """Count a payload that arrived: skip it if malformed (`error`), reject a decoded `frame` (or the
        `header` of a `pending` one: stamp, width, height, encoding, robot time) that fails the checks, else
        keep it as the newest (the undecoded `pending`, or `frame`), wake `frame_after`'s waiters and count
        the image on the clock. True if it was kept."""
        if frame is not None:
            header = (frame.stamp, frame.width, frame.height, frame.encoding, now)
        with self._cond:
            self.received += 1
            if error is not None:
                self._skip(error)
                return False
            if header is not None and (why := self._check(*header)) is not None:
                self._reject(*why)
                return False
            if frame is None:
                self._pending = pending
            else:
                self._frame = frame
            if self._waiting:
                self._cond.notify_all()
        if self._clock is not None:  # the lockstep barrier counts frames by their capture stamp
            self._clock.count(images=(header[0],))
        return True

    def _skip(self, why: object) -> None:
        self.malformed += 1
        log.warning("%s: skipped malformed frame (%s)", image_key(self.robot, self.name), why)

    def _check(
        self, stamp: float, width: int, height: int, encoding: str, now: float | None = None
    ) -> tuple[str, str] | None:
        """(kind, why) if a frame of this header cannot be trusted (with `now`, the robot time), else None."""
        if not math.isfinite(stamp):
            return "stamp", f"stamp {stamp} is not finite"
        info = self.expected
        if info is not None:
            if (width, height) != (info.width, info.height):
                return "size", f"{width}x{height}, the camera's info says {info.width}x{info.height}"
            if encoding != info.encoding:
                return "encoding", f"encoding {encoding}, the camera's info says {info.encoding}"
            if now is not None and stamp > now + 1.0 / info.rate_hz + TICK_LAG:
                return "future", (
                    f"stamp {stamp:.6f} is {stamp - now:.3f} s after robot time {now:.6f}, more than one frame "
                    f"period ({1.0 / info.rate_hz:.3f} s at {info.rate_hz:g} Hz)"
                )
        return None

    def _reject(self, kind: str, why: str) -> None:
        """Count a rejected frame; log only the first of each kind (a forged stream must not flood the log)."""
        self.rejected[kind] += 1
        if self.rejected[kind] == 1:
            log.warning(
                "%s: rejected frame (%s); further %s rejections are counted in `rejected`, not logged",
                image_key(self.robot, self.name),
                why,
                kind,
            )

    def _newest(self) -> Frame | None:
        """Decode the pending payload if any; called with the condition held."""
        if self._pending is not None:
            data = self._pending  # the one copy on this side (ZBytes has no buffer view); pixels view it
            data = data if isinstance(data, bytes) else data.to_bytes()
            self._pending = None
            try:
                frame = decode_frame(data)
            except ValueError as e:
                self._skip(e)
            else:
                # With a clock the header was checked on arrival, against the robot time then.
                why = None
                if self._clock is None:
                    why = self._check(frame.stamp, frame.width, frame.height, frame.encoding)
                if why is not None:
                    self._reject(*why)
                else:
                    self._frame = frame
        return self._frame

    def latest(self) -> Frame | None:
        """The newest frame received so far, or None."""
        with self._cond:
            return self._newest()

    def frame_after(self, t: float, timeout: float) -> Frame:
        """The newest frame whose capture stamp is later than `t` (robot clock), waiting up to `timeout` wall s.

        Never returns a frame captured at or before `t`; raises FrameTimeout otherwise.
        """
        if self._clock is not None:
            return frames_after([self], t, timeout)[0]
        with self.subscribed():
            return self._wait_after(t, timeout)

    @contextlib.contextmanager
    def subscribed(self) -> Iterator[None]:
        """On demand, hold the subscription inside the block (threads share it; the last one out ends it)."""
        if not self.on_demand:
            yield
            return
        with self._demand:
            self._users += 1
            if self._sub is None:
                self._sub = self._declare()
        try:
            yield
        finally:
            with self._demand:
                self._users -= 1
                if not self._users:
                    self._sub.undeclare()
                    self._sub = None

    def newest_after(self, t: float) -> Frame | None:
        """The newest frame received if it was captured after `t`, else None (no waiting)."""
        with self._cond:
            frame = self._newest()
            return frame if frame is not None and frame.stamp > t else None

    def _timeout(self, t: float, timeout: float, frame: Frame | None) -> FrameTimeout:
        newest = "none" if frame is None else f"{frame.stamp:.6f}"
        return FrameTimeout(
            f"{self.robot}/cam/{self.name}: no frame captured after t={t:.6f} within {timeout:g} s "
            f"(newest stamp seen: {newest}, {self.received} received, {self.malformed} malformed"
            + "".join(f", {n} rejected ({kind})" for kind, n in sorted(self.rejected.items()))
            + ")"
        )

    def _wait_after(self, t: float, timeout: float) -> Frame:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                frame = self._newest()
                if frame is not None and frame.stamp > t:
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._timeout(t, timeout, frame)
                self._waiting += 1
                try:
                    self._cond.wait(remaining)
                finally:
                    self._waiting -= 1

    def info(self, timeout: float = 5.0) -> CameraInfo:
        """Ask the camera's `info` queryable; raises CameraTimeout without an answer in `timeout` s.

        A query that no queryable matches yet (the camera is starting, or its declaration is still
        being routed) ends at once with no reply: it is asked again until the timeout."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            for reply in self._session.get(info_key(self.robot, self.name), timeout=left):
                if reply.ok is not None:
                    info = CameraInfo(**json.loads(reply.ok.payload.to_string()))
                    if self.expected is None:
                        self.expected = info  # frames are checked against it from now on
                    return info
            time.sleep(min(0.05, max(deadline - time.monotonic(), 0)))
        raise CameraTimeout(f"{info_key(self.robot, self.name)}: no info reply within {timeout:g} s")

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def frames_after(cameras: Sequence[CameraSubscriber], t: float, timeout: float) -> list[Frame]:
    """Each camera's newest frame captured after `t`, waited for together through the cameras' clock
    (they share one), so a lockstep simulator renders them in the same step; raises FrameTimeout."""
    clock = cameras[0]._clock
    if clock is None or any(c._clock is not clock for c in cameras):
        raise ValueError("frames_after needs cameras that share one clock")
    with contextlib.ExitStack() as stack:
        for cam in cameras:
            stack.enter_context(cam.subscribed())
        found: dict[str, Frame] = {}

        def ready() -> bool:
            for cam in cameras:
                if cam.name not in found and (frame := cam.newest_after(t)) is not None:
                    found[cam.name] = frame
            return len(found) == len(cameras)

        deadline = time.monotonic() + timeout
        while len(found) < len(cameras):
            left = deadline - time.monotonic()
            waiting = [c.name for c in cameras if c.name not in found]
            if left <= 0 or not clock.wait_for(ready, left, cameras=waiting):
                raise next(c._timeout(t, timeout, c.latest()) for c in cameras if c.name not in found)
        return [found[c.name] for c in cameras]
