"""Active goal babbling (issue #26): goal babbling with a learned forward model, the paper's confidence as the switch.

A step draws a goal (uniform over the state range, or where competence progresses:
`exploration.interest: progress`, the `DiscretizedProgress` interest model of `confsm/core/baselines.py`).
With probability C, the control confidence of the goal's cell (eq. 11-12; `TaskLearner.apply` keeps it), the
step is S-space: the forward model's inverse posture for the goal. Otherwise it is U-space: the posture
stored nearest the goal plus a jump of `sigma_explo_ratio` of each joint's range (goal babbling's
exploration). C is scored by the forward model's error on the posture reached, before it learns from it
(`confidence.control_error: prediction`, `sigma_outcome`), so it is high where the model already knows
the arm.

The forward model (`LocalForwardModel`, explauto's LWLR forward model in spirit) is a locally weighted
linear regression of the state on the posture over the `network.neighbours` stored postures nearest it:
it averages the observation noise over its neighbours, which a nearest-neighbour memory cannot. Its
inverse starts from the postures whose states are nearest the goal and takes damped Gauss-Newton steps
on the model. The posture distance weighs each joint by how much it moves the state: by default learned
from the data (the mean norm of the local Jacobians' columns, `network.learn_weights`), not given.

Reaching (workspace evaluation): one jump to the model's inverse posture, then closed-loop corrections
from the observed state with the local Jacobian; the trial ends at the posture whose observed state was
nearest the goal (a stopping rule: a noisy correction may make things worse).
"""

from __future__ import annotations

import numpy as np

from confsm.config import TaskConfig
from confsm.core.baselines import DiscretizedProgress, NearestNeighbourModel, exploration_noise
from confsm.core.env import Environment
from confsm.core.state_space import command_box

MODE = "active_goal_babbling"
_WEIGHT_POSTURES = 64  # postures whose local Jacobians give the learned joint weights
_MAX_STEP = 10.0  # degrees per joint per Gauss-Newton step on the model (the model is local)
# The closed loop's share of each observed error it corrects: a low gain averages the observation noise
# over the trial's steps instead of chasing it (measured on the 7-joint arm: 0.3 against 1.0, issue #26).
_GAIN = 0.3  # closed-loop corrections in a row that saw no better state end a reaching trial


class LocalForwardModel:
    """s = f(q) by locally weighted linear regression over the `k` stored postures nearest `q`."""

    def __init__(self, low: np.ndarray, high: np.ndarray, k: int, weights: np.ndarray | None, learn_weights: bool):
        self.low, self.high, self.k = np.asarray(low, float), np.asarray(high, float), k
        self.w = np.ones(len(self.low)) if weights is None else np.asarray(weights, float)
        self.learn_weights = learn_weights
        self._q = self._s = self._qtree = None

    @property
    def ready(self) -> bool:
        return self._qtree is not None

    def fit(self, q: np.ndarray, s: np.ndarray, rng: np.random.Generator) -> None:
        from scipy.spatial import cKDTree

        self._q, self._s = np.asarray(q, float), np.asarray(s, float)
        if self.learn_weights and len(self._q) > self.k:
            self._qtree = cKDTree(self._q * self.w)
            pick = rng.choice(len(self._q), min(_WEIGHT_POSTURES, len(self._q)), replace=False)
            norms = np.mean([np.linalg.norm(self.local(self._q[i])[1], axis=0) for i in pick], axis=0)
            self.w = np.maximum(norms / norms.max(), 1e-3)
        self._qtree = cKDTree(self._q * self.w)

    def local(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's state at `q` and its Jacobian (state x joints) there."""
        k = min(self.k, len(self._q))
        d, i = self._qtree.query(q * self.w, k=k)
        d, i = np.atleast_1d(d), np.atleast_1d(i)
        h = d[k // 2] + 1e-9  # the median distance (the distances come sorted)
        sw = np.exp(-0.25 * (d / h) ** 2)[:, None]  # sqrt of Gaussian weights, bandwidth the median distance
        a = np.hstack([np.ones((k, 1)), self._q[i] - q]) * sw
        ridge = 1e-3 * float((sw**2).sum()) * np.diag([0.0] + [1.0] * len(q))
        beta = np.linalg.solve(a.T @ a + ridge, a.T @ (self._s[i] * sw))
        return beta[0], beta[1:].T

    def predict(self, q: np.ndarray) -> np.ndarray:
        return self.local(np.asarray(q, float))[0]

    def inverse(self, goal: np.ndarray, starts: np.ndarray, iterations: int) -> np.ndarray:
        """From each posture of `starts`, `iterations` damped Gauss-Newton steps toward `goal` on the model;
        the end posture whose model state is nearest `goal`."""
        best, best_q = np.inf, starts[0]
        for q in starts:
            q = np.asarray(q, float).copy()
            for _ in range(iterations):
                f, j = self.local(q)
                q = np.clip(q + _limited(damped_pinv(j) @ (goal - f), _MAX_STEP), self.low, self.high)
            r = float(np.linalg.norm(self.predict(q) - goal))
            if r < best:
                best, best_q = r, q
        return best_q


def damped_pinv(j: np.ndarray) -> np.ndarray:
    """J^T (J J^T + lambda I)^-1, lambda a small share of J J^T's mean eigenvalue (near-singular postures)."""
    jj = j @ j.T
    return j.T @ np.linalg.inv(jj + (1e-4 * np.trace(jj) / len(jj) + 1e-12) * np.eye(len(jj)))


def _limited(dq: np.ndarray, limit: float) -> np.ndarray:
    """`dq` scaled so that no joint moves more than `limit`."""
    m = float(np.max(np.abs(dq)))
    return dq * (limit / m) if m > limit else dq


class ActiveGoalBabbling:
    """Command choice, confidence scoring and reaching for `exploration.mode: active_goal_babbling`.

    `confidence(goal)` is the control confidence of the goal's cell (the task learner's map)."""

    def __init__(self, cfg: TaskConfig, rng: np.random.Generator, confidence):
        self.cfg, self.rng, self.confidence = cfg, rng, confidence
        ex, net = cfg.exploration, cfg.network
        self.low, self.high = np.asarray(cfg.joint_low, float), np.asarray(cfg.joint_high, float)
        self.state_low, self.state_high = np.asarray(cfg.state_low, float), np.asarray(cfg.state_high, float)
        self.memory = NearestNeighbourModel(cfg.motor_dim, cfg.state_dim)
        self.model = LocalForwardModel(self.low, self.high, net.neighbours, net.posture_weights, net.learn_weights)
        self.noise = exploration_noise(cfg)
        self.interest = (
            DiscretizedProgress(self.state_low, self.state_high, ex.interest_cells, ex.progress_window)
            if ex.interest == "progress"
            else None
        )
        self._goal: np.ndarray | None = None

    def command_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Per joint, the displacements `command` gives: from any posture of the joint box to any other."""
        return self.low - self.high, self.high - self.low

    def state_dict(self) -> dict:
        """The memory, the interest model and the learned joint weights: what a resume cannot rebuild from
        the store (the forward model is the memory as of the last fit, with those weights)."""
        return {
            "memory": self.memory.state_dict(),
            "interest": None if self.interest is None else self.interest.state_dict(),
            "weights": self.model.w.tolist(),
            "fitted": self.model.ready,
        }

    def load_state_dict(self, d: dict) -> None:
        from scipy.spatial import cKDTree

        self.memory.load_state_dict(d["memory"])
        if self.interest is not None:
            self.interest.load_state_dict(d["interest"])
        m = self.model
        m.w = np.asarray(d["weights"], float)
        if d["fitted"]:  # the fit's result without refitting (a refit would draw from the exploration RNG)
            m._q, m._s = self.memory.arrays()
            m._qtree = cKDTree(m._q * m.w)

    def _goal_draw(self) -> np.ndarray:
        if self.interest is not None:
            return self.interest.sample(self.rng)
        return self.rng.uniform(self.state_low, self.state_high)

    def inverse(self, goal: np.ndarray) -> np.ndarray:
        ex = self.cfg.exploration
        q, _ = self.memory.arrays()
        starts = q[self.memory.nearest(goal, ex.inverse_candidates)]
        return self.model.inverse(goal, starts, ex.inverse_iterations) if self.model.ready else starts[0]

    def command(self, q_now: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, str]:
        """The displacement to the next posture from `q_now`, its goal and mode (U or S)."""
        ex = self.cfg.exploration
        if q_now is None:
            self._goal = None
            return np.zeros(self.cfg.motor_dim), None, "U"
        if len(self.memory) < max(ex.nn_bootstrap, 1):
            self._goal = None
            return self.rng.uniform(self.low, self.high) - q_now, None, "U"
        self._goal = goal = self._goal_draw()
        if ex.s_space and self.model.ready and self.rng.random() < self.confidence(goal):
            return self.inverse(goal) - q_now, goal, "S"
        q = self.memory.inverse(goal) + self.rng.normal(0.0, 1.0, self.cfg.motor_dim) * self.noise
        return np.clip(q, self.low, self.high) - q_now, goal, "U"

    def prediction_error(self, q_next: np.ndarray | None, s_next: np.ndarray | None) -> float | None:
        """|f(q_next) - s_next| of the model as it is (before learning the step); None before its first fit."""
        if q_next is None or s_next is None or not self.model.ready:
            return None
        return float(np.linalg.norm(self.model.predict(np.asarray(q_next, float)) - s_next))

    def record(self, q_next: np.ndarray | None, s_next: np.ndarray | None) -> None:
        if q_next is not None and s_next is not None:
            self.memory.add(q_next, s_next)
            if self.interest is not None and self._goal is not None:
                self.interest.update(self._goal, s_next)

    def learn(self) -> None:
        if len(self.memory):
            self.model.fit(*self.memory.arrays(), self.rng)

    def reach(self, env: Environment, goal: np.ndarray, steps: int) -> None:
        """Jump to the model's inverse posture, correct in closed loop for `steps - 1` commands (each within the
        command box, `_GAIN` of the observed error with the model's Jacobian at the jump's posture), and end at the
        posture whose observed state was nearest `goal`."""
        if not len(self.memory):
            return
        env.move_to(self.inverse(goal))
        limit = command_box(self.cfg.motor)[1]
        best, best_q = np.inf, env.joint_positions()
        pinv = damped_pinv(self.model.local(best_q)[1]) if self.model.ready else None
        for _ in range(steps - 1):
            s, q = env.observe(), env.joint_positions()
            if s is None:
                break
            e = float(np.linalg.norm(goal - s))
            if e < best:
                best, best_q = e, q
            if pinv is None:
                break
            env.step(_limited(_GAIN * (pinv @ (goal - s)), limit))
        s = env.observe()
        if s is not None and float(np.linalg.norm(goal - s)) < best:
            best_q = env.joint_positions()
        env.move_to(best_q)
