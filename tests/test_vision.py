"""The marker detector on synthetic frames with known, sub-pixel marker positions."""

from __future__ import annotations

import numpy as np
import pytest

from confsm.envs.vision import Detection, MarkerConfig, detect_marker
from drivers.config import ConfigError, from_dict

W, H = 320, 240
SS = 8  # supersampling per axis for the coverage of discs
GREEN = (0.1, 0.8, 0.1)  # the simulator's marker colour (configs/robots/*.yaml)


def coverage(cx: float, cy: float, r: float) -> np.ndarray:
    """Fraction of each pixel covered by the disc (pixel centres at integers), from SS x SS samples."""
    offsets = (np.arange(SS) + 0.5) / SS - 0.5
    ys = (np.arange(H)[:, None] + offsets[None, :]).reshape(-1)
    xs = (np.arange(W)[:, None] + offsets[None, :]).reshape(-1)
    inside = ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) <= r * r
    return inside.reshape(H, SS, W, SS).mean(axis=(1, 3))


def visible_centroid(cov: np.ndarray) -> tuple[float, float]:
    """The true centroid of the part of the disc inside the image."""
    ys, xs = np.mgrid[0:H, 0:W]
    return float((cov * xs).sum() / cov.sum()), float((cov * ys).sum() / cov.sum())


def scene(seed: int, markers=(), distractors=True, noise: float = 0.03, specks: int = 200, shade=False) -> np.ndarray:
    """A grey textured background, coloured blobs (red, blue, a bigger yellowish one), green discs, noise."""
    rng = np.random.default_rng(seed)
    img = np.empty((H, W, 3))
    img[:] = 0.45 + 0.1 * np.sin(np.arange(W) / 17.0)[None, :, None]  # soft texture, no colour
    blobs = [((0.9, 0.15, 0.1), 60, 50, 14), ((0.1, 0.2, 0.9), 260, 60, 12), ((0.85, 0.85, 0.2), 230, 180, 26)]
    for colour, cx, cy, r in blobs if distractors else ():
        cov = coverage(cx, cy, r)[..., None]
        img = img * (1 - cov) + np.array(colour) * cov
    for cx, cy, r in markers:
        cov = coverage(cx, cy, r)[..., None]
        colour = np.array(GREEN)
        if shade:  # a lit sphere: Lambertian falloff from the upper left, 0.35 at the far rim
            ys, xs = np.mgrid[0:H, 0:W]
            nx, ny = (xs - cx) / r, (ys - cy) / r
            nz = np.sqrt(np.clip(1 - nx**2 - ny**2, 0, 1))
            lambert = np.clip(-0.5 * nx - 0.5 * ny + 0.7 * nz, 0, 1)
            colour = colour * (0.35 + 0.65 * lambert)[..., None]
        img = img * (1 - cov) + colour * cov
    img += rng.normal(0, noise, img.shape)
    # isolated green specks: the spot noise the opening must remove
    sy, sx = rng.integers(0, H, specks), rng.integers(0, W, specks)
    img[sy, sx] = GREEN
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def near(det: Detection | None, x: float, y: float, tol: float = 1.0) -> bool:
    assert det is not None, "marker not found"
    return bool(np.hypot(det.x - x, det.y - y) < tol)


@pytest.mark.parametrize("seed", range(6))
def test_whole_marker_within_a_pixel(seed):
    rng = np.random.default_rng(100 + seed)
    cx, cy, r = rng.uniform(30, W - 30), rng.uniform(30, H - 30), rng.uniform(5, 14)
    # keep it off the distractors
    while min(np.hypot(cx - bx, cy - by) - br for bx, by, br in [(60, 50, 14), (260, 60, 12), (230, 180, 26)]) < r + 4:
        cx, cy = rng.uniform(30, W - 30), rng.uniform(30, H - 30)
    det = detect_marker(scene(seed, [(cx, cy, r)]))
    assert near(det, cx, cy), (det, cx, cy)
    assert det.area == pytest.approx(np.pi * r * r, rel=0.35)


def test_shaded_sphere_within_a_pixel():
    det = detect_marker(scene(7, [(140.3, 100.7, 12.0)], shade=True))
    assert near(det, 140.3, 100.7)


@pytest.mark.parametrize(("cx", "cy"), [(-4.2, 120.4), (200.6, 243.1), (323.5, -2.7)])
def test_marker_cut_by_the_border_gives_the_visible_centroid(cx, cy):
    r = 12.0
    det = detect_marker(scene(3, [(cx, cy, r)]))
    assert near(det, *visible_centroid(coverage(cx, cy, r)))


def test_no_marker():
    img = scene(11)  # distractors, noise and green specks, no marker
    assert detect_marker(img) is None
    assert detect_marker(img, MarkerConfig(opening=1, min_area=1)) is not None  # the specks, unfiltered
    assert detect_marker(np.zeros((H, W, 3), np.uint8)) is None
    assert detect_marker(np.full((H, W, 3), 255, np.uint8)) is None


def test_marker_just_outside_the_image_is_absent():
    assert detect_marker(scene(5, [(-13.0, 100.0, 12.0)])) is None


def test_largest_green_blob_wins():
    det = detect_marker(scene(2, [(100.25, 80.5, 6.0), (180.75, 140.25, 11.0)], distractors=False))
    assert near(det, 180.75, 140.25)


def test_normalised_coordinates():
    det = detect_marker(scene(4, [((W - 1) / 2, (H - 1) / 2, 10.0)], distractors=False, specks=0))
    assert abs(det.u) < 0.01 and abs(det.v) < 0.01
    det = detect_marker(scene(4, [(40.0, 200.0, 10.0)], distractors=False, specks=0))
    assert det.u == pytest.approx((2 * det.x + 1) / W - 1) and det.u < -0.7
    assert det.v == pytest.approx((2 * det.y + 1) / H - 1) and det.v > 0.6


def test_thresholds_are_config():
    img = scene(6, [(150.0, 120.0, 10.0)], distractors=False)
    assert detect_marker(img, MarkerConfig(hue_min=150, hue_max=180)) is None  # a yellow marker setting
    yellow = detect_marker(scene(6), MarkerConfig(hue_min=150, hue_max=180))
    assert near(yellow, 230, 180)  # the yellowish distractor, found when it is what we look for
    with pytest.raises(ConfigError, match="hue_min"):
        from_dict(MarkerConfig, {"hue_min": 400.0})
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        detect_marker(np.zeros((H, W), np.uint8))


def whole_frame_detection(rgb: np.ndarray, cfg: MarkerConfig) -> Detection | None:
    """The detector as it was before it worked on the box around the mask: the opening and the blobs on the
    whole frame (the reference that the box must equal to the bit)."""
    import cv2

    from confsm.envs.vision import marker_mask

    mask = marker_mask(rgb, cfg)
    if cfg.opening > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((cfg.opening, cfg.opening), np.uint8))
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[best, cv2.CC_STAT_AREA])
    if area < cfg.min_area:
        return None
    x, y = (float(c) for c in centroids[best])
    h, w = mask.shape
    return Detection(x, y, (2 * x + 1) / w - 1, (2 * y + 1) / h - 1, area)


@pytest.mark.parametrize("opening", [1, 3, 5])
def test_the_detection_equals_the_whole_frame_one_to_the_bit(opening):
    """Squares of the marker's colour anywhere (on the edges and corners, equal in size, touching), specks,
    odd and tiny frame sizes: the box around the mask gives the whole frame's detection exactly."""
    cfg = MarkerConfig(opening=opening, min_area=4)
    rng = np.random.default_rng(opening)
    green = (np.array(GREEN) * 255).astype(np.uint8)
    found = 0
    for k in range(600):
        h, w = [(240, 320), (17, 23), (9, 9), (241, 321), (2, 3)][k % 5]
        img = np.full((h, w, 3), rng.integers(0, 256, 3), np.uint8)
        side = int(rng.integers(1, 9))
        for _ in range(rng.integers(0, 5)):
            y, x = int(rng.integers(-3, h)), int(rng.integers(-3, w))
            img[max(0, y) : y + side, max(0, x) : x + side] = green  # often equal areas: the first one wins
        if k % 3 == 0:
            img[rng.random((h, w)) < 0.02] = green
        got = detect_marker(img, cfg)
        assert got == whole_frame_detection(img, cfg), (k, img.shape)
        found += got is not None
    assert found > 200  # the frames did hold markers
