"""A planar arm seen by a pinhole camera: a fast, seeded stand-in for James (pure numpy).

The arm moves in a vertical plane facing the camera; the state is the marker (the end of the
last link) in pixels, x right and y down as in an image, or None when it leaves the image.
Motions are instantaneous and exact; robot time advances by `interval` per step.
"""

from __future__ import annotations

import numpy as np

from confsm.config import ExperimentConfig, PlanarConfig
from confsm.env import Transition


class PlanarArm:
    """Implements `confsm.env.Environment` for one task."""

    state_dim = 2

    def __init__(self, cfg: PlanarConfig | None = None, seed: int = 0, interval: float = 1.0):
        self.cfg = cfg or PlanarConfig()
        self.motor_dim = len(self.cfg.links)
        self._links = np.asarray(self.cfg.links, dtype=float)
        self._low = np.asarray(self.cfg.joint_min, dtype=float)
        self._high = np.asarray(self.cfg.joint_max, dtype=float)
        self._q = np.asarray(self.cfg.home, dtype=float).copy()
        self._rng = np.random.default_rng(seed)
        self._interval = interval
        self._time = 0.0
        self._last: np.ndarray | None = None
        self._fresh = False  # whether _last was observed at the current pose

    @property
    def joint_low(self) -> np.ndarray:
        return self._low.copy()

    @property
    def joint_high(self) -> np.ndarray:
        return self._high.copy()

    @property
    def time(self) -> float:
        return self._time

    def project(self, q: np.ndarray) -> np.ndarray:
        """Noise-free marker pixel position at joint angles `q` (may lie outside the image)."""
        c = self.cfg
        theta = np.radians(np.cumsum(np.asarray(q, dtype=float), axis=-1))
        x = c.base[0] + (self._links * np.sin(theta)).sum(axis=-1)
        y = c.base[1] + (self._links * np.cos(theta)).sum(axis=-1)
        px = (c.width - 1) / 2 + c.focal * x / c.distance
        py = (c.height - 1) / 2 - c.focal * y / c.distance
        return np.stack([px, py], -1)

    def visible(self, p: np.ndarray) -> bool:
        return bool(0 <= p[0] < self.cfg.width and 0 <= p[1] < self.cfg.height)

    def observe(self) -> np.ndarray | None:
        p = self.project(self._q)
        if not self.visible(p):
            self._last = None
        else:
            if self.cfg.noise_px > 0:
                p = p + self._rng.normal(0.0, self.cfg.noise_px, 2)
            self._last = p
        self._fresh = True
        return None if self._last is None else self._last.copy()

    def step(self, u: np.ndarray) -> Transition:
        s = self._last if self._fresh else self.observe()
        u = np.asarray(u, dtype=float)
        q0 = self._q
        target = q0 + u
        reached = np.clip(target, self._low, self._high)
        t = self._time
        self._q = reached
        self._time += self._interval
        self._fresh = False
        s_next = self.observe()
        return Transition(
            s=None if s is None else s.copy(),
            s_next=s_next,
            u_commanded=u.copy(),
            u_executed=reached - q0,
            clipped=bool(np.any(np.abs(target - reached) > 1e-9)),
            time=t,
        )

    def joint_positions(self) -> np.ndarray:
        return self._q.copy()

    def move_to(self, q: np.ndarray) -> None:
        self._q = np.clip(np.asarray(q, dtype=float), self._low, self._high)
        self._fresh = False

    def close(self) -> None:
        """Nothing to release: the arm holds no resources."""


def make_planar_envs(cfg: ExperimentConfig) -> dict[str, PlanarArm]:
    """One independent planar arm per task, seeded from the experiment seed and the task's position."""
    seeds = np.random.SeedSequence([cfg.seed, 0x9A1A]).spawn(len(cfg.tasks))
    return {
        name: PlanarArm(cfg.planar, seed=int(ss.generate_state(1)[0]), interval=cfg.interval(name))
        for name, ss in zip(cfg.tasks, seeds, strict=True)
    }
