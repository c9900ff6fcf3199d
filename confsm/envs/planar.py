"""A planar arm seen by a pinhole camera: a fast, seeded stand-in for James (pure numpy).

The arm moves in a vertical plane facing the camera; the state is the marker (the end of the
last link) in pixels, x right and y down as in an image, or None when it leaves the image.
Motions are instantaneous and exact; robot time advances by `interval` per step.

Beyond the paper (issue #16): with `observe: hand` the state is the hand point itself (metres, no
camera), the redundant-arm benchmark of the exploration literature: `redundant_arm_config` (7 joints
limited to +-60 deg, link lengths in a geometric ratio summing to 1, observation noise), and
`workspace_targets`, goals uniform over the reachable workspace. Its transitions carry the joint
positions (`Transition.q`, `q_next`: the `POSTURE` capability) for the posture-conditioned models and the
nearest-neighbour baselines; observed at the hand it also serves the workspace evaluation (`WORKSPACE`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from confsm.config import ExperimentConfig, PlanarConfig
from confsm.core.env import POSTURE, WORKSPACE, Environment, Transition

# The name the planar arm's transitions had before `Transition` declared the joint positions (kept for callers).
PostureTransition = Transition


def geometric_links(n: int, ratio: float = 3.0) -> list[float]:
    """`n` link lengths, each `ratio` times shorter than the one before, summing to 1."""
    lengths = ratio ** -np.arange(n, dtype=float)
    return [float(v) for v in lengths / lengths.sum()]


def redundant_arm_config(n: int = 7, limit: float = 60.0, ratio: float = 3.0, noise: float = 0.02) -> PlanarConfig:
    """The redundant-arm benchmark: `n` joints in +-`limit` degrees, hand point observed with `noise`."""
    return PlanarConfig(
        links=geometric_links(n, ratio),
        joint_min=[-limit] * n,
        joint_max=[limit] * n,
        home=[0.0] * n,
        base=[0.0, 0.0],
        observe="hand",
        hand_noise=noise,
    )


class PlanarArm(Environment):
    """Implements `confsm.core.env.Environment` for one task (and `WorkspaceEnvironment` observed at the hand)."""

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
        self._noise_on = True  # off inside a noise-free `evaluation`

    @property
    def capabilities(self) -> frozenset[str]:
        # Workspace targets are hand points: a camera's pixels are not comparable with them.
        return frozenset({POSTURE, WORKSPACE}) if self.cfg.observe == "hand" else frozenset({POSTURE})

    @property
    def home(self) -> np.ndarray:
        """The rest posture `planar.home` (degrees)."""
        return np.asarray(self.cfg.home, dtype=float)

    @property
    def joint_low(self) -> np.ndarray:
        return self._low.copy()

    @property
    def joint_high(self) -> np.ndarray:
        return self._high.copy()

    @property
    def time(self) -> float:
        return self._time

    def hand(self, q: np.ndarray) -> np.ndarray:
        """Noise-free hand point (metres in the plane; angles from the x axis) at joint angles `q` (rows)."""
        theta = np.radians(np.cumsum(np.asarray(q, dtype=float), axis=-1))
        x = self.cfg.base[0] + (self._links * np.cos(theta)).sum(axis=-1)
        y = self.cfg.base[1] + (self._links * np.sin(theta)).sum(axis=-1)
        return np.stack([x, y], -1)

    def project(self, q: np.ndarray) -> np.ndarray:
        """Noise-free state at joint angles `q`: the marker pixel position (may lie outside the image),
        or with `observe: hand` the hand point."""
        c = self.cfg
        if c.observe == "hand":
            return self.hand(q)
        theta = np.radians(np.cumsum(np.asarray(q, dtype=float), axis=-1))
        x = c.base[0] + (self._links * np.sin(theta)).sum(axis=-1)
        y = c.base[1] + (self._links * np.cos(theta)).sum(axis=-1)
        px = (c.width - 1) / 2 + c.focal * x / c.distance
        py = (c.height - 1) / 2 - c.focal * y / c.distance
        return np.stack([px, py], -1)

    def visible(self, p: np.ndarray) -> bool:
        if self.cfg.observe == "hand":
            return True
        return bool(0 <= p[0] < self.cfg.width and 0 <= p[1] < self.cfg.height)

    def observe(self) -> np.ndarray | None:
        p = self.project(self._q)
        if not self.visible(p):
            self._last = None
        else:
            noise = self.cfg.hand_noise if self.cfg.observe == "hand" else self.cfg.noise_px
            if noise > 0 and self._noise_on:
                p = p + self._rng.normal(0.0, noise, 2)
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
            q=q0.copy(),
            q_next=reached.copy(),
        )

    def workspace_targets(self, n: int, seed: int, postures: int = 200_000, within: float = 0.01) -> np.ndarray:
        """`n` points uniform over the reachable workspace (rows): uniform in the bounding box of the hand
        points of `postures` random postures, kept when within `within` of one of them (rejection)."""
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(seed)
        reach = self.hand(rng.uniform(self._low, self._high, (postures, self.motor_dim)))
        tree, lo, hi = cKDTree(reach), reach.min(0) - within, reach.max(0) + within
        out: list[np.ndarray] = []
        while sum(len(o) for o in out) < n:
            p = rng.uniform(lo, hi, (4 * n, 2))
            out.append(p[tree.query(p)[0] <= within])
        return np.concatenate(out)[:n]

    def joint_positions(self) -> np.ndarray:
        return self._q.copy()

    @contextmanager
    def evaluation(self, seed: int, noisy: bool = True) -> Iterator[None]:
        """An evaluation's own world (issue #26): observation noise from a stream seeded by `seed` (none with
        `noisy=False`); afterwards the pose, time and training noise stream are as they were, so evaluating
        changes neither the training samples nor where the next step starts."""
        kept = self._rng, self._q.copy(), self._time, self._last, self._fresh, self._noise_on
        self._rng, self._noise_on = np.random.default_rng([seed, 0xE7A1]), noisy
        try:
            yield
        finally:
            self._rng, self._q, self._time, self._last, self._fresh, self._noise_on = kept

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
