"""Baselines beyond the paper at their authors' settings (issues #16, #26), with a nearest-neighbour model.

The sensorimotor model is a memory of (posture, hand point) pairs in a KD-tree (`scipy.spatial.cKDTree`):
its inverse is the stored posture whose hand point is nearest the goal. It answers with an absolute
posture, so the redundancy of the arm does not average the answer away. The baselines run through the
environment protocol (`confsm/core/env.py`): a posture is reached by the displacement `q* - q` from the
current joint positions, clipped by the environment to the joint limits; the postures come from the
environment's transitions (`Transition.q_next`: the `POSTURE` capability, checked at start).

- `motor_babbling`: postures uniform in the task's joint box (`TaskConfig.joint_low/high`);
- `goal_babbling` (Rolf, Steil & Gienger, "Goal babbling permits direct learning of inverse kinematics",
  IEEE TAMD 2010; explauto's goal babbling with random goals): after `nn_bootstrap` random postures, a goal
  uniform over the state range, the inverse's posture for it plus Gaussian noise of `sigma_explo_ratio` of
  each joint's range (explauto `sensorimotor_model/non_parametric.py`: `sigma_expl = (m_maxs - m_mins) *
  sigma_explo_ratio`; 0.1 is the ratio of explauto's examples, 12 deg on a +-60 deg joint); `nn_noise`
  degrees instead where set;
- `lp_goal_babbling`: the same, with goals from a learning-progress interest model (`DiscretizedProgress`,
  explauto `interest_model/discrete_progress.py`, the `discretized_progress` model at its `default`
  settings: 400 cells over the goal space, a window of 10 competences per cell, competence
  `-max(dist_min, |goal - reached|)` with `dist_min` the cell diagonal, a cell drawn with probability
  proportional to `exp(temp |progress|)`, `temp` = the number of cells; the competence-progress idea of
  SAGG-RIAC, Baranes & Oudeyer, "Active learning of inverse models with intrinsically motivated goal
  exploration in robots", RAS 2013).

Selected by `exploration.mode`; `TaskLearner` delegates to `NNBaseline` for those modes.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from confsm.config import TaskConfig
from confsm.core.env import Environment

BASELINE_MODES = ("motor_babbling", "goal_babbling", "lp_goal_babbling")


class NearestNeighbourModel:
    """(posture, state) pairs; `inverse(goal)` is the stored posture whose state is nearest `goal`."""

    def __init__(self, motor_dim: int, state_dim: int):
        self.motor_dim, self.state_dim = motor_dim, state_dim
        self._q: list[np.ndarray] = []
        self._s: list[np.ndarray] = []
        self._tree = None
        self._built = 0
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._q)

    def add(self, q: np.ndarray, s: np.ndarray) -> None:
        self._q.append(np.asarray(q, float).copy())
        self._s.append(np.asarray(s, float).copy())
        self._arrays = None

    def _index(self):
        from scipy.spatial import cKDTree

        if self._built != len(self._s):  # rebuilt lazily: O(n log n), a few ms at 2,000 pairs
            self._tree, self._built = cKDTree(np.array(self._s)), len(self._s)
        return self._tree

    def nearest(self, goal: np.ndarray, k: int = 1) -> np.ndarray:
        """Indices of the `k` stored pairs whose states are nearest `goal` (at most as many as stored)."""
        _, i = self._index().query(np.asarray(goal, float), k=min(k, len(self._s)))
        return np.atleast_1d(i)

    def inverse(self, goal: np.ndarray) -> np.ndarray | None:
        """The stored posture whose state is nearest `goal` (rows give rows); None while empty."""
        if not self._q:
            return None
        _, i = self._index().query(np.asarray(goal, float))
        return self.arrays()[0][i]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All stored postures and states (rows; built once per new pair)."""
        if self._arrays is None:
            self._arrays = np.array(self._q), np.array(self._s)
        return self._arrays

    def state_dict(self) -> dict:
        """The pairs as tensors (a checkpoint's `weights_only` loading): the store keeps no postures."""
        import torch

        q = np.array(self._q, float).reshape(len(self._q), self.motor_dim)
        s = np.array(self._s, float).reshape(len(self._s), self.state_dim)
        return {"q": torch.from_numpy(q), "s": torch.from_numpy(s)}

    def load_state_dict(self, d: dict) -> None:
        self._q, self._s = list(d["q"].numpy().copy()), list(d["s"].numpy().copy())
        self._tree, self._built, self._arrays = None, 0, None


class DiscretizedProgress:
    """explauto's `discretized_progress` interest model over a box of goals (`default` settings).

    Each of `cells` (a square grid: `int(cells ** (1 / dim))` per dimension) keeps the last `window`
    normalised competences, initialised at the worst; progress is the covariance of a queue with time. A
    goal's cell gets the competence reached for it and the reached state's cell the best competence."""

    def __init__(self, low: np.ndarray, high: np.ndarray, cells: int = 400, window: int = 10):
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.per_dim = max(int(round(cells ** (1.0 / len(self.low)), 9)), 1)
        self.n = self.per_dim ** len(self.low)
        self.width = (self.high - self.low) / self.per_dim
        self.dist_min = float(np.linalg.norm(self.width))
        self.comp_max = -self.dist_min
        self.comp_min = -max(self.dist_min, float(np.linalg.norm(self.high - self.low)))
        self.window = window
        self.temp = float(self.n)
        self.queues = [deque([0.0] * window, maxlen=window) for _ in range(self.n)]  # normalised comp_min = 0
        self._t = np.arange(window, dtype=float) - (window - 1) / 2

    def index(self, s: np.ndarray) -> int:
        i = np.clip(((np.asarray(s, float) - self.low) / self.width).astype(int), 0, self.per_dim - 1)
        return int(np.ravel_multi_index(tuple(i), (self.per_dim,) * len(self.low)))

    def _normalise(self, comp: float) -> float:
        return (comp - self.comp_min) / (self.comp_max - self.comp_min)

    def progress(self) -> np.ndarray:
        q = np.array([list(d) for d in self.queues])
        return (q - q.mean(1, keepdims=True)) @ self._t / (self.window - 1)  # cov(time, competence)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        w = np.abs(self.progress())
        p = np.exp(self.temp * (w - w.max()))
        cell = int(rng.choice(self.n, p=p / p.sum()))
        corner = np.array(np.unravel_index(cell, (self.per_dim,) * len(self.low)), float)
        return self.low + (corner + rng.random(len(self.low))) * self.width

    def update(self, goal: np.ndarray, reached: np.ndarray) -> None:
        comp = -max(self.dist_min, float(np.linalg.norm(np.asarray(goal) - np.asarray(reached))))
        self.queues[self.index(goal)].append(self._normalise(comp))
        self.queues[self.index(reached)].append(self._normalise(self.comp_max))

    def state_dict(self) -> list[list[float]]:
        return [list(d) for d in self.queues]

    def load_state_dict(self, queues: list[list[float]]) -> None:
        self.queues = [deque(map(float, d), maxlen=self.window) for d in queues]


class NNBaseline:
    """Command choice and reaching for the baselines of one task; `rng` is the task's exploration RNG."""

    def __init__(self, cfg: TaskConfig, rng: np.random.Generator):
        if cfg.exploration.mode not in BASELINE_MODES:
            raise ValueError(f"exploration.mode {cfg.exploration.mode!r} is not a baseline {BASELINE_MODES}")
        self.cfg, self.rng = cfg, rng
        self.mode = cfg.exploration.mode
        self.low, self.high = np.asarray(cfg.joint_low, float), np.asarray(cfg.joint_high, float)
        self.state_low, self.state_high = np.asarray(cfg.state_low, float), np.asarray(cfg.state_high, float)
        self.model = NearestNeighbourModel(cfg.motor_dim, cfg.state_dim)
        self.noise = exploration_noise(cfg)
        ex = cfg.exploration
        self.interest = (
            DiscretizedProgress(self.state_low, self.state_high, ex.interest_cells, ex.progress_window)
            if self.mode == "lp_goal_babbling"
            else None
        )
        self._goal: np.ndarray | None = None  # the goal of the last command, for the interest model

    def target_posture(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The next absolute posture to try, and the goal it was chosen for (None: a random posture)."""
        ex = self.cfg.exploration
        if self.mode == "motor_babbling" or len(self.model) < max(ex.nn_bootstrap, 1):
            return self.rng.uniform(self.low, self.high), None
        if self.interest is not None:
            goal = self.interest.sample(self.rng)
        else:
            goal = self.rng.uniform(self.state_low, self.state_high)
        q = self.model.inverse(goal) + self.rng.normal(0.0, 1.0, self.cfg.motor_dim) * self.noise
        return np.clip(q, self.low, self.high), goal

    def command_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Per joint, the displacements `command` gives: from any posture of the joint box to any other, not
        the U-space box `command_box(cfg.motor)` (what a resume checks the stored commands against)."""
        return self.low - self.high, self.high - self.low

    def command(self, q_now: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, str]:
        """The displacement to the next posture from `q_now` (unknown at the first step: no motion), its goal
        and mode (`S` for a goal-directed step)."""
        if q_now is None:
            self._goal = None
            return np.zeros(self.cfg.motor_dim), None, "U"
        q, self._goal = self.target_posture()
        return q - q_now, self._goal, "U" if self._goal is None else "S"

    def record(self, q_next: np.ndarray | None, s_next: np.ndarray | None) -> None:
        if q_next is not None and s_next is not None:
            self.model.add(q_next, s_next)
            if self.interest is not None and self._goal is not None:
                self.interest.update(self._goal, s_next)

    def learn(self) -> None:
        """Nothing to train: the memory grows with every step."""

    def state_dict(self) -> dict:
        """The memory and the interest model: what a resume cannot rebuild from the store."""
        return {
            "memory": self.model.state_dict(),
            "interest": None if self.interest is None else self.interest.state_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["memory"])
        if self.interest is not None:
            self.interest.load_state_dict(d["interest"])

    def reach(self, env: Environment, goal: np.ndarray, steps: int) -> None:
        """Move to the inverse's posture for `goal` (no exploration noise); `steps` is unused (one shot)."""
        q = self.model.inverse(goal)
        if q is not None:
            env.move_to(q)


def exploration_noise(cfg: TaskConfig) -> np.ndarray:
    """Per-joint sd (degrees) of the goal-babbling jitter: `nn_noise`, or `sigma_explo_ratio` of the joint range."""
    ex = cfg.exploration
    if ex.nn_noise is not None:
        return np.full(cfg.motor_dim, float(ex.nn_noise))
    return ex.sigma_explo_ratio * (np.asarray(cfg.joint_high, float) - np.asarray(cfg.joint_low, float))
