"""Config of one camera stream."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from drivers.config import ConfigError


@dataclass
class CameraConfig:
    """A camera as its driver publishes it: size, pinhole intrinsics, rate and encoding."""

    width: int = 320
    height: int = 240
    fx: float = 220.0
    fy: float = 220.0
    cx: float | None = None  # None: image centre
    cy: float | None = None
    rate_hz: float = 30.0  # in the robot's clock
    encoding: Literal["rgb8", "jpeg"] = "rgb8"
    jpeg_quality: int = 90
    # Where a real robot's driver (drivers/real.py) captures this camera with OpenCV: a device index (0),
    # a V4L2 path (/dev/video0), a GStreamer pipeline (ending in `appsink`) or a video file (played in a
    # loop at rate_hz). None: nothing captures it here (a simulator renders it, or another process publishes).
    source: int | str | None = None
    # Fault injection: the share of frames the publisher loses (each drawn from a stream seeded with
    # `drop_seed`, so a run replays the same losses), as a lossy link or a camera skipping frames would.
    drop: float = 0.0
    drop_seed: int = 0

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.rate_hz <= 0:
            raise ValueError("positive width, height and rate_hz")
        if not 0.0 <= self.drop < 1.0:
            raise ConfigError("", "drop", "a share of frames lost, 0 <= drop < 1", self.drop)
        if isinstance(self.source, str) and not self.source.strip():
            raise ValueError("source: a device index, a device path, a GStreamer pipeline or a file, or null")

    @property
    def principal_point(self) -> tuple[float, float]:
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        return cx, cy
