"""Baselines beyond the paper (issue #16): motor babbling and goal babbling with a nearest-neighbour model.

The sensorimotor model is a memory of (posture, hand point) pairs in a KD-tree (`scipy.spatial.cKDTree`):
its inverse is the stored posture whose hand point is nearest the goal. It answers with an absolute
posture, so the redundancy of the arm does not average the answer away (Rolf, Steil & Gienger 2010;
Baranes & Oudeyer 2013). Both baselines run through the environment protocol (`confsm/core/env.py`): a
posture is reached by the displacement `q* - q` from the current joint positions, clipped by the
environment to the joint limits; the postures come from the environment's transitions (`Transition.q_next`:
an environment with the `POSTURE` capability, checked at start).

- `motor_babbling`: postures uniform in the task's joint box (`TaskConfig.joint_low/high`);
- `goal_babbling`: after `nn_bootstrap` random postures, a goal uniform over the state range, the
  inverse's posture for it plus Gaussian noise of `nn_noise` degrees per joint.

Selected by `exploration.mode`; `TaskLearner` delegates to `NNBaseline` for those modes.
"""

from __future__ import annotations

import numpy as np

from confsm.config import TaskConfig
from confsm.core.env import Environment

BASELINE_MODES = ("motor_babbling", "goal_babbling")


class NearestNeighbourModel:
    """(posture, state) pairs; `inverse(goal)` is the stored posture whose state is nearest `goal`."""

    def __init__(self, motor_dim: int, state_dim: int):
        self.motor_dim, self.state_dim = motor_dim, state_dim
        self._q: list[np.ndarray] = []
        self._s: list[np.ndarray] = []
        self._tree = None
        self._built = 0

    def __len__(self) -> int:
        return len(self._q)

    def add(self, q: np.ndarray, s: np.ndarray) -> None:
        self._q.append(np.asarray(q, float).copy())
        self._s.append(np.asarray(s, float).copy())

    def _index(self):
        from scipy.spatial import cKDTree

        if self._built != len(self._s):  # rebuilt lazily: O(n log n), a few ms at 2,000 pairs
            self._tree, self._built = cKDTree(np.array(self._s)), len(self._s)
        return self._tree

    def inverse(self, goal: np.ndarray) -> np.ndarray | None:
        """The stored posture whose state is nearest `goal` (rows give rows); None while empty."""
        if not self._q:
            return None
        _, i = self._index().query(np.asarray(goal, float))
        return np.array(self._q)[i]

    def forward(self, q: np.ndarray) -> np.ndarray | None:
        """The stored state of the stored posture nearest `q` (for completeness; not used to reach)."""
        if not self._q:
            return None
        from scipy.spatial import cKDTree

        _, i = cKDTree(np.array(self._q)).query(np.asarray(q, float))
        return np.array(self._s)[i]


class NNBaseline:
    """Command choice and reaching for the two baselines of one task; `rng` is the task's exploration RNG."""

    def __init__(self, cfg: TaskConfig, rng: np.random.Generator):
        if cfg.exploration.mode not in BASELINE_MODES:
            raise ValueError(f"exploration.mode {cfg.exploration.mode!r} is not a baseline {BASELINE_MODES}")
        self.cfg, self.rng = cfg, rng
        self.mode = cfg.exploration.mode
        self.low, self.high = np.asarray(cfg.joint_low, float), np.asarray(cfg.joint_high, float)
        self.state_low, self.state_high = np.asarray(cfg.state_low, float), np.asarray(cfg.state_high, float)
        self.model = NearestNeighbourModel(cfg.motor_dim, cfg.state_dim)

    def target_posture(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The next absolute posture to try, and the goal it was chosen for (None: a random posture)."""
        ex = self.cfg.exploration
        if self.mode == "motor_babbling" or len(self.model) < max(ex.nn_bootstrap, 1):
            return self.rng.uniform(self.low, self.high), None
        goal = self.rng.uniform(self.state_low, self.state_high)
        q = self.model.inverse(goal) + self.rng.normal(0.0, ex.nn_noise, self.cfg.motor_dim)
        return np.clip(q, self.low, self.high), goal

    def command(self, q_now: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The displacement to the next posture from `q_now` (unknown at the first step: no motion)."""
        if q_now is None:
            return np.zeros(self.cfg.motor_dim), None
        q, goal = self.target_posture()
        return q - q_now, goal

    def record(self, q_next: np.ndarray | None, s_next: np.ndarray | None) -> None:
        if q_next is not None and s_next is not None:
            self.model.add(q_next, s_next)

    def reach(self, env: Environment, goal: np.ndarray, steps: int) -> None:
        """Move to the inverse's posture for `goal` (no exploration noise); `steps` is unused (one shot)."""
        q = self.model.inverse(goal)
        if q is not None:
            env.move_to(q)
