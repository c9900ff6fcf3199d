"""The paper's hand-marker detector: RGB -> YUV, hue threshold, spot-noise filtering, centre of mass.

Colour space: YUV, as in the paper. Luma (Y) is split from chroma (U, V), so the shading of the
marker sphere in the renderer (or under room lights) mostly changes Y while the direction of the
chroma vector, the hue, stays put. Hue here is that direction, `atan2(V, U)` in degrees [0, 360)
(pure green is at 240.7, yellow 167, red 103.5, blue 347); a minimum chroma length rejects greys,
white highlights and near-black pixels, whose hue is noise. HSV would work as well; YUV keeps the
reproduction faithful and its thresholds stay linear in the camera's RGB.

Spot noise is removed with a morphological opening (3x3 by default); the marker is the largest
remaining 8-connected blob and its position the centroid of the blob's pixels (first image moments,
sub-pixel). Pixel coordinates have pixel centres at integers, (0, 0) at the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class MarkerConfig:
    """Marker colour thresholds (defaults: a green marker) and blob filtering; RGB scaled to [0, 1]."""

    hue_min: float = 215.0  # degrees of atan2(V, U); hue_min > hue_max wraps through 0
    hue_max: float = 265.0
    chroma_min: float = 0.08  # length of (U, V); pure green is 0.59, a shaded (0.1, 0.8, 0.1) sphere 0.1-0.4
    luma_min: float = 0.03
    luma_max: float = 1.0
    opening: int = 3  # side of the square opening kernel (pixels); 1 disables it
    min_area: int = 9  # pixels of the largest blob after opening, below which there is no marker

    def validate(self) -> None:
        if not (0 <= self.hue_min <= 360 and 0 <= self.hue_max <= 360):
            raise ValueError("hue_min and hue_max in [0, 360] degrees")
        if self.chroma_min < 0 or not 0 <= self.luma_min < self.luma_max:
            raise ValueError("chroma_min >= 0 and 0 <= luma_min < luma_max")
        if self.opening < 1 or self.min_area < 1:
            raise ValueError("opening >= 1 and min_area >= 1 pixels")


@dataclass(frozen=True)
class Detection:
    """The marker in one image.

    `x, y`: centroid in pixels (sub-pixel). `u, v`: the same normalised to [-1, 1] from the image
    centre, `u = (2x + 1) / width - 1`, `v = (2y + 1) / height - 1`: the image edges are at -1 and
    +1, u grows to the right and v downwards. `area`: blob pixels after the opening.
    """

    x: float
    y: float
    u: float
    v: float
    area: int


def marker_mask(rgb: np.ndarray, cfg: MarkerConfig) -> np.ndarray:
    """The pixels whose YUV colour passes the thresholds (uint8 0/1), before filtering."""
    yuv = cv2.cvtColor(rgb.astype(np.float32) * np.float32(1 / 255), cv2.COLOR_RGB2YUV)  # U, V offset by 0.5
    chroma, hue = cv2.cartToPolar(yuv[..., 1] - 0.5, yuv[..., 2] - 0.5, angleInDegrees=True)
    if cfg.hue_min <= cfg.hue_max:
        in_hue = (hue >= cfg.hue_min) & (hue <= cfg.hue_max)
    else:
        in_hue = (hue >= cfg.hue_min) | (hue <= cfg.hue_max)
    luma = yuv[..., 0]
    mask = in_hue & (chroma >= cfg.chroma_min) & (luma >= cfg.luma_min) & (luma <= cfg.luma_max)
    return mask.view(np.uint8)


def detect_marker(rgb: np.ndarray, cfg: MarkerConfig | None = None) -> Detection | None:
    """Find the marker in an HxWx3 uint8 RGB image; None when no blob of at least `min_area` pixels remains."""
    cfg = cfg or MarkerConfig()
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
    mask = marker_mask(rgb, cfg)
    h, w = mask.shape
    # The opening and the blobs on the box around the mask's pixels only, as on the whole frame to the bit:
    # a margin past the kernel's reach, an even corner (the labelling's 2x2 blocks, so equal blobs keep
    # their order), the centroid from the blob's exact pixel sums. Half the detection's time on an eye frame.
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0:
        return None
    m = cfg.opening // 2 + 1
    x0, y0 = max(0, bx - m) & ~1, max(0, by - m) & ~1
    box = mask[y0 : min(h, by + bh + m), x0 : min(w, bx + bw + m)]
    if cfg.opening > 1:
        box = cv2.morphologyEx(box, cv2.MORPH_OPEN, np.ones((cfg.opening, cfg.opening), np.uint8))
    n, _, stats, centroids = cv2.connectedComponentsWithStats(box, connectivity=8)
    if n < 2:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[best, cv2.CC_STAT_AREA])
    if area < cfg.min_area:
        return None
    # OpenCV's centroid is (sum of the pixels' x) / area in double: the sums are whole numbers, recovered here.
    x = (round(float(centroids[best, 0]) * area) + area * x0) / area
    y = (round(float(centroids[best, 1]) * area) + area * y0) / area
    return Detection(x, y, (2 * x + 1) / w - 1, (2 * y + 1) / h - 1, area)
