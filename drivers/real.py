"""The robot side of a real robot: what a simulator publishes, from the wall clock and OpenCV cameras.

    driver: drivers.real:RealRobot        # in a robot YAML; `confsm robot ROBOT.yaml` starts it

A real James or iCub has its joints behind real control cards on the configured python-can bus:
there is nothing to run for them, the learner's `MotionControl` talks to the boards directly. What
a learner also needs, and a simulator would publish, comes from here:

- robot time on `<robot>/clock`: the wall clock (`WallClockPublisher`, free running, never lockstep);
- the liveliness token `<robot>/alive/robot`;
- each camera whose config has a `source`, captured with `cv2.VideoCapture` (a device index, a V4L2
  path, a GStreamer pipeline or a video file) and published by `CameraPublisher`, every frame stamped
  with the wall time it was read. A camera without a `source` is left to whoever publishes it.

It follows the driver contract of `sim_bridge.daemon:SimBridge`: `RealRobot(robot_cfg, session=None)`,
`start()`, `stop()`; a session passed in is used and left open, otherwise one is opened from
`robot_cfg.zenoh` and closed by `stop()`.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import cv2
import numpy as np
import zenoh

from drivers.camera import CameraPublisher
from drivers.camera_config import CameraConfig
from drivers.clock import WallClockPublisher
from drivers.liveliness import declare_alive
from drivers.robot import RobotConfig, close_outlets, start_outlets, unsecured_line
from drivers.teardown import release
from drivers.zenoh_session import open_session

log = logging.getLogger(__name__)

DAEMON = "robot"  # liveliness token <robot>/alive/robot
REOPEN_AFTER = 1.0  # wall s before a camera that stopped delivering frames is opened again


class CameraSourceError(RuntimeError):
    """A camera's `source` could not be opened or delivered no frame."""


def is_file_source(source: int | str) -> bool:
    """A video file (played in a loop at the camera's rate), as opposed to a live device or pipeline."""
    return isinstance(source, str) and os.path.isfile(source) and not source.startswith("/dev/")


def open_capture(source: int | str, cfg: CameraConfig) -> cv2.VideoCapture:
    """`cv2.VideoCapture` on a device index (an int, or a string of digits), a V4L2 path, a GStreamer
    pipeline (a string with `!` in it) or a file; a live device is asked for the configured size and rate."""
    if isinstance(source, str) and source.strip().isdigit():
        source = int(source)
    if isinstance(source, str) and "!" in source:
        cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    else:
        cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise CameraSourceError(f"OpenCV could not open camera source {source!r}")
    if not is_file_source(source):
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        cap.set(cv2.CAP_PROP_FPS, cfg.rate_hz)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not one queued behind others
    return cap


def to_rgb(bgr: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """OpenCV's BGR (or grey) frame as the configured HxWx3 RGB (resized when the device gives another size)."""
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if bgr.shape[:2] != (cfg.height, cfg.width):
        bgr = cv2.resize(bgr, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class CaptureCamera:
    """One camera: a thread reads `source` and publishes each frame stamped with its wall time of capture.

    A live source is read as fast as it delivers (the device paces it); a file is paced at `rate_hz` and
    rewound at its end. A source that fails is opened again every `REOPEN_AFTER` seconds until stopped.
    """

    def __init__(self, session: zenoh.Session, robot: str, name: str, cfg: CameraConfig):
        assert cfg.source is not None
        self.name, self.cfg, self.source = name, cfg, cfg.source
        self.cap = open_capture(cfg.source, cfg)  # fail at start, naming the source, not later in a thread
        self.pub = CameraPublisher(session, robot, name, cfg)
        self.frames = 0
        self.errors = 0
        self._file = is_file_source(cfg.source)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{robot}-cam-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _read(self) -> np.ndarray | None:
        ok, bgr = self.cap.read()
        if not ok and self._file:  # the end of a video file: play it again
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self.cap.read()
        return bgr if ok and bgr is not None else None

    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_at = time.monotonic()
        while not self._stop.is_set():
            if self._file:
                if self._stop.wait(max(0.0, next_at - time.monotonic())):
                    break
                next_at = max(next_at + period, time.monotonic() - period)
            bgr = self._read()
            stamp = time.time()
            if bgr is None:
                self.errors += 1
                log.warning("camera %s: no frame from %r; reopening in %g s", self.name, self.source, REOPEN_AFTER)
                self.cap.release()
                if self._stop.wait(REOPEN_AFTER):
                    break
                try:
                    self.cap = open_capture(self.source, self.cfg)
                except CameraSourceError as e:
                    log.warning("camera %s: %s", self.name, e)
                continue
            if self.pub.subscribed:  # nobody watching: keep draining the device, skip the conversion
                self.pub.publish(to_rgb(bgr, self.cfg), stamp)
                self.frames += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self.cap.release()
        self.pub.close()


class RealRobot:
    """A real robot's side on the Zenoh network: wall-clock time, liveliness, OpenCV cameras. Start it, then
    stop it (or use `with`)."""

    def __init__(self, robot_cfg: RobotConfig, session: zenoh.Session | None = None, clock_period: float = 0.01):
        self.cfg = robot_cfg
        self._own_session = session is None
        self.session = session
        self.clock_period = clock_period
        self.cameras: dict[str, CaptureCamera] = {}
        self.clock: WallClockPublisher | None = None
        self._token = None
        self.outlets: list = []  # ROS 2 and Foxglove, by config (drivers.robot.start_outlets)
        self._started = False
        self._stopped = threading.Event()
        self.error: BaseException | None = None  # nothing here ends on its own: a camera that fails is counted

    def start(self) -> RealRobot:
        if self._started:
            raise RuntimeError("real robot side already started")
        self._started = True
        try:
            if self.session is None:
                self.session = open_session(self.cfg.zenoh)
            for name, cam in self.cfg.cameras.items():
                if cam.source is not None:
                    self.cameras[name] = CaptureCamera(self.session, self.cfg.name, name, cam)
            for cam in self.cameras.values():
                cam.start()
            self.clock = WallClockPublisher(self.session, self.cfg.name, self.clock_period)
            self._token = declare_alive(self.session, self.cfg.name, DAEMON)
            self.outlets = start_outlets(self.cfg, self.session)
        except BaseException:
            self.stop()
            raise
        log.info(
            "%s: wall clock on %s/clock, cameras %s captured, joints on %s",
            self.cfg.name,
            self.cfg.name,
            {n: c.source for n, c in self.cameras.items()},
            self.cfg.can.bus,
        )
        if (unsecured := unsecured_line(self.cfg, own_session=self._own_session)) is not None:
            log.warning("%s", unsecured)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until `stop()` (up to `timeout`); True if stopped."""
        return self._stopped.wait(timeout)

    def stop(self) -> None:
        """Undeclare everything, release the cameras, close an own session. Idempotent."""
        self._stopped.set()
        close_outlets(self.outlets)
        release(self, ("_token", "undeclare"), ("clock", "close"))
        for cam in self.cameras.values():
            cam.close()
        self.cameras.clear()
        if self._own_session:
            release(self, ("session", "close"))

    def __enter__(self) -> RealRobot:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
