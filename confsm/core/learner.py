"""One task's learner: Phi and Psi, the control and prediction confidences, and the explorer.

A step is turned into a `StepRecord` by `make_record` (errors of the current models on the step
just executed) and then `apply`-ed (confidence, coverage, training sample). `apply` is also how a
resumed run replays the steps stored after its last checkpoint, so C comes back exactly.

Our choice where the paper is silent: the confidence cell of a step is the cell of the state the
command was issued from (`s[t]`, before the step): it is the cell whose C decided between U- and
S-space, and what the step says is how well the models work from there.

Beyond the paper (issue #16), each a config option off by default: `network.context: posture`
conditions Phi and Psi on the joint positions (`ContextModels`, fed from the transitions' `q` and
`q_next`, which an environment with the `POSTURE` capability gives); `confidence.control_error: outcome`
scores control by the forward model's verdict on Psi's command; `exploration.mode: motor_babbling |
goal_babbling | lp_goal_babbling` hands the task to the nearest-neighbour baselines of `confsm/core/baselines.py`,
`active_goal_babbling` to `confsm/core/goal_learner.py` (issue #26; C of its map still switches U and S). Both
need the postures, which the sample store does not keep: a posture-conditioned run is not resumable (`learn`
raises after a resume); a baseline's checkpoints carry its memory and the posture it commands from."""

from __future__ import annotations

import logging

import numpy as np
import torch
from numpy.typing import ArrayLike

from confsm.config import NetworkConfig, TaskConfig
from confsm.core.baselines import BASELINE_MODES, NearestNeighbourModel, NNBaseline
from confsm.core.confidence import ConfidenceMap, GlobalConfidence, normalised
from confsm.core.env import Environment, Transition
from confsm.core.errors import TrainingDiverged
from confsm.core.exploration import Choice, Explorer
from confsm.core.goal_learner import MODE as ACTIVE_GOAL_BABBLING
from confsm.core.goal_learner import ActiveGoalBabbling
from confsm.core.mlp import Bounds, MLPBank, Scaler, SensorimotorModels, fit_with_retries, model_scalers
from confsm.core.state_space import command_box, s_space_command
from confsm.core.steps import StepRecord

log = logging.getLogger(__name__)
PHI, PSI = 0, 1


class ContextModels:
    """Phi(s, q, u) -> ds and Psi(s, q, ds) -> u: `SensorimotorModels` with the joint positions `q` as
    context (issue #16), normalised from the joint box. `predict` and `control` take `q` as a keyword;
    without it they use `q_now`, the posture the learner last saw (so that the two-argument callers,
    the explorer and the held-out evaluator, keep working)."""

    def __init__(self, state: Bounds, motor: Bounds, joints: Bounds, net: NetworkConfig, seed: int = 0):
        self.s, self.u, self.ds = model_scalers(state, motor, net)
        self.q = Scaler(*joints)
        ns, nm, nq = len(state[0]), len(motor[0]), len(joints[0])
        self.net = net
        self.q_now = (np.asarray(joints[0], float) + np.asarray(joints[1], float)) / 2
        self.bank = MLPBank([ns + nq + nm, ns + nq + ns], [ns, nm], net.hidden, net.tau, net.init_range, seed)

    def _x(self, s: np.ndarray, q: np.ndarray | None, b: np.ndarray, sb: Scaler) -> torch.Tensor:
        s, b = np.atleast_2d(s), np.atleast_2d(b)
        q = np.broadcast_to(self.q_now if q is None else np.atleast_2d(q), (len(s), len(self.q_now)))
        z = np.concatenate([self.s.to_unit(s), self.q.to_unit(q), sb.to_unit(b)], 1)
        return torch.from_numpy(z.astype(np.float32))

    def predict(self, s: np.ndarray, u: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        y = self.ds.from_unit(self.bank(PHI, self._x(s, q, u, self.u)).numpy().astype(float))
        return y[0] if np.ndim(s) == 1 else y

    def control(self, s: np.ndarray, ds: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        y = self.u.from_unit(self.bank(PSI, self._x(s, q, ds, self.ds)).numpy().astype(float))
        return y[0] if np.ndim(s) == 1 else y

    def _data(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, q: np.ndarray) -> tuple[list, list]:
        def t(z: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.asarray(z, np.float32))

        return [self._x(s, q, u, self.u), self._x(s, q, ds, self.ds)], [t(self.ds.to_unit(ds)), t(self.u.to_unit(u))]

    def fit(
        self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, q: np.ndarray, iterations: int, rng: np.random.Generator
    ) -> float:
        """As `SensorimotorModels.fit` (halving eta after a divergence), with the postures `q`."""
        return fit_with_retries(self.bank, self.net, *self._data(s, u, ds, q), iterations, rng)

    def losses(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, q: np.ndarray) -> dict[str, float]:
        phi, psi = self.bank.mse(*self._data(s, u, ds, q))
        return {"phi": phi, "psi": psi}


class LocalLinearModels:
    """Phi and Psi as a local linear model of the samples nearest the posture (`network.kind: local_linear`).

    Around a posture q, the `neighbours` samples nearest in joint space (a KD-tree over the postures)
    give J by ridge least squares on ds = J u; Phi(s, q, u) = J u and Psi(s, q, ds) is the damped
    pseudo-inverse J^T (J J^T + lambda I)^-1 ds, scaled into the command box if it leaves it. The same
    call interface as `ContextModels` (`q_now` when no posture is given); `bank` is None (no weights)."""

    bank = None

    def __init__(
        self,
        motor_low: np.ndarray,
        motor_high: np.ndarray,
        joint_low: ArrayLike,
        joint_high: ArrayLike,
        net: NetworkConfig,
    ):
        self.u_low, self.u_high = np.asarray(motor_low, float), np.asarray(motor_high, float)
        self.net, self.nm = net, len(motor_low)
        self.q_now = (np.asarray(joint_low, float) + np.asarray(joint_high, float)) / 2
        self._w = np.ones(self.nm) if net.posture_weights is None else np.asarray(net.posture_weights, float)
        self._tree, self._q, self._u, self._ds = None, None, None, None
        self._cache: dict[bytes, np.ndarray] = {}

    def jacobian(self, q: np.ndarray) -> np.ndarray | None:
        if self._tree is None:
            return None
        q = np.asarray(q, float)
        key = q.tobytes()
        if key not in self._cache:
            k = min(self.net.neighbours, len(self._q))
            _, i = self._tree.query(q * self._w, k=k)
            u, ds = self._u[np.atleast_1d(i)], self._ds[np.atleast_1d(i)]
            a = u.T @ u + 1e-3 * len(u) * np.eye(self.nm)  # ridge: a few samples still give a J
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[key] = np.linalg.solve(a, u.T @ ds).T  # ns x nm
        return self._cache[key]

    def _rows(self, s: np.ndarray, b: np.ndarray, q: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s2, b2 = np.atleast_2d(s), np.atleast_2d(b)
        q2 = np.broadcast_to(self.q_now if q is None else np.atleast_2d(q), (len(s2), self.nm))
        return s2, b2, q2

    def predict(self, s: np.ndarray, u: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        s2, u2, q2 = self._rows(s, u, q)
        out = np.zeros_like(s2, dtype=float)
        for r, (uu, qq) in enumerate(zip(u2, q2, strict=True)):
            j = self.jacobian(qq)
            if j is not None:
                out[r] = j @ uu
        return out[0] if np.ndim(s) == 1 else out

    def control(self, s: np.ndarray, ds: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        s2, d2, q2 = self._rows(s, ds, q)
        out = np.zeros((len(s2), self.nm))
        for r, (dd, qq) in enumerate(zip(d2, q2, strict=True)):
            j = self.jacobian(qq)
            if j is None:
                continue
            jj = j @ j.T
            lam = self.net.damping * np.trace(jj) / len(jj) + 1e-12
            u = j.T @ np.linalg.solve(jj + lam * np.eye(len(jj)), dd)
            over = np.max(np.maximum(u / self.u_high, u / self.u_low))  # > 1: outside the box
            out[r] = u / over if over > 1 else u
        return out[0] if np.ndim(s) == 1 else out

    def fit(
        self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, q: np.ndarray, iterations: int, rng: np.random.Generator
    ) -> float:
        from scipy.spatial import cKDTree

        self._q, self._u, self._ds = np.asarray(q, float), np.asarray(u, float), np.asarray(ds, float)
        self._tree, self._cache = cKDTree(self._q * self._w), {}
        return 0.0

    def losses(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, q: np.ndarray) -> dict[str, float]:
        if self._tree is None:
            return {"phi": None, "psi": None}
        e = self.predict(np.asarray(s), np.asarray(u), np.asarray(q)) - np.asarray(ds)
        return {"phi": float((e**2).sum(1).mean()), "psi": None}


class TaskLearner:
    """Everything learned and decided for one task; `seed` is a `SeedSequence` (or an int)."""

    def __init__(self, name: str, cfg: TaskConfig, seed: np.random.SeedSequence | int = 0):
        self.name, self.cfg = name, cfg
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        init_ss, explore_ss, train_ss = ss.spawn(3)
        low, high = np.asarray(cfg.state_low, float), np.asarray(cfg.state_high, float)
        u_low, u_high = (np.full(cfg.motor_dim, b) for b in command_box(cfg.motor))
        net_seed = int(init_ss.generate_state(1)[0])
        self.context = cfg.network.context == "posture"
        if self.context and cfg.network.kind == "local_linear":
            self.models = LocalLinearModels(u_low, u_high, cfg.joint_low, cfg.joint_high, cfg.network)
        elif self.context:
            joints = (cfg.joint_low, cfg.joint_high)
            self.models = ContextModels((low, high), (u_low, u_high), joints, cfg.network, net_seed)
        else:
            self.models = SensorimotorModels(low, high, u_low, u_high, cfg.network, net_seed)
        grid = cfg.confidence.grid
        self.control, self.prediction = ConfidenceMap(grid, low, high), ConfidenceMap(grid, low, high)
        self.control_global, self.prediction_global = GlobalConfidence(), GlobalConfidence()
        self.explore_rng = np.random.default_rng(explore_ss)
        self.train_rng = np.random.default_rng(train_ss)
        self.explorer = Explorer(cfg.exploration, cfg.motor, cfg.motor_dim, low, high, self.explore_rng)
        self._s: list[np.ndarray] = []
        self._u: list[np.ndarray] = []
        self._ds: list[np.ndarray] = []
        self._q: list[np.ndarray] = []  # the posture of each sample (context models)
        self.q_now: np.ndarray | None = None  # the posture after the last step (`Transition.q_next`)
        self._pending: tuple | None = None  # (q, q_next) of the step make_record saw last
        self._episode_left, self._episode_goal, self._returning = 0, None, False  # exploration.episode_steps
        self.memory = NearestNeighbourModel(cfg.motor_dim, cfg.state_dim) if cfg.exploration.memory_start else None
        self.baseline: NNBaseline | ActiveGoalBabbling | None = None
        if cfg.exploration.mode in BASELINE_MODES:
            self.baseline = NNBaseline(cfg, self.explore_rng)
        elif cfg.exploration.mode == ACTIVE_GOAL_BABBLING:
            self.baseline = ActiveGoalBabbling(cfg, self.explore_rng, lambda g: self.control[self.control.cell(g)])
        self.total_steps = 0
        self.epoch_stats = self._zero_stats()
        self.last_eta: float | None = None  # the rate the last fit ran at (below eta after a divergence)
        self.diverged_fits = 0  # fits in a row that diverged at every rate

    @staticmethod
    def _zero_stats() -> dict[str, int]:
        return {"steps": 0, "valid": 0, "s_space": 0, "clipped": 0}

    def command_box(self) -> tuple:
        """The box the task's commands lie in: the U-space box, or a baseline's displacements."""
        return command_box(self.cfg.motor) if self.baseline is None else self.baseline.command_box()

    def start_epoch(self) -> None:
        self.epoch_stats = self._zero_stats()

    # --- exploration -------------------------------------------------------------------------
    def p_s_space(self, s: np.ndarray | None) -> float:
        """The probability of an S-space step from `s`: C of its cell, or the global C."""
        if s is None:
            return 0.0
        if self.cfg.confidence.kind == "global":
            return self.control_global.value
        return self.control[self.control.cell(s)]

    def choose(self, s: np.ndarray | None) -> Choice:
        if self.baseline is not None:
            u, goal, mode = self.baseline.command(self.q_now)
            return Choice(u, mode, goal)
        if self.context and self.q_now is not None:
            self.models.q_now = self.q_now
        if self.cfg.exploration.episode_steps > 0:
            return self._episode_choice(s)
        return self.explorer.choose(s, self.p_s_space(s), self.control, self.models.control)

    def _episode_choice(self, s: np.ndarray | None) -> Choice:
        """`exploration.episode_steps`: return home and draw a goal every N steps; S-space toward it with
        probability C, else U-space."""
        ex, rng = self.cfg.exploration, self.explore_rng
        if self.q_now is not None and self._episode_left <= 0:
            home = ex.home or (np.asarray(self.cfg.joint_low, float) + np.asarray(self.cfg.joint_high, float)) / 2
            self._episode_left = ex.episode_steps
            self._episode_goal = rng.uniform(self.cfg.state_low, self.cfg.state_high)
            self._returning = True
            if self.memory is not None and len(self.memory):
                home = self.memory.inverse(self._episode_goal)
            return Choice(np.asarray(home, float) - self.q_now, "U")
        self._episode_left -= 1
        passive = ex.mode == "passive"
        if passive or s is None or self._episode_goal is None or not rng.random() < self.p_s_space(s):
            return Choice(self.explorer.u_space(), "U")
        g = self._episode_goal
        return Choice(s_space_command(self.models.control, s, g, command_box(self.cfg.motor)), "S", g)

    def reach(self, env: Environment, goal: np.ndarray, steps: int) -> None:
        """Reach `goal` from where `env` is: `steps` S-space commands in closed loop (the posture read from
        `env` for a context model), or the baselines' one-shot inverse (workspace evaluation)."""
        if self.baseline is not None:
            self.baseline.reach(env, goal, steps)
            return
        box = command_box(self.cfg.motor)
        if self.memory is not None and len(self.memory):
            env.move_to(self.memory.inverse(goal))
            steps -= 1  # the jump counts as one of the trial's steps
        s = env.observe()
        for _ in range(steps):
            if s is None:
                return
            if self.context:
                self.models.q_now = env.joint_positions()
            u = s_space_command(self.models.control, s, goal, box)
            if not np.all(np.isfinite(u)):
                return
            s = env.step(u).s_next

    def servo_command(self, s: np.ndarray | None) -> np.ndarray:
        """A command toward the fixed goal with the learned Psi, clipped like an S-space step; no
        motion when the state is not seen or the network gives no finite command."""
        if s is None:
            return np.zeros(self.cfg.motor_dim)
        goal = np.asarray(self.cfg.exploration.goal_state, float)
        u = s_space_command(self.models.control, s, goal, command_box(self.cfg.motor))
        return u if np.all(np.isfinite(u)) else np.zeros(self.cfg.motor_dim)

    def make_record(self, tr: Transition, choice: Choice, epoch: int, step: int) -> StepRecord:
        """The stored form of a step, with the current models' errors on it (eq. 8, 9-10)."""
        e_u = e_s = e_p = None
        cell = None
        ds = tr.ds
        if tr.s is not None:
            cell = self.control.index(self.control.cell(tr.s))
        q, q_next = tr.q, tr.q_next
        self._pending = (q, q_next)
        if q_next is not None:
            self.q_now = np.asarray(q_next, float)
        scores = getattr(self.baseline, "prediction_error", None)
        if scores is not None:  # active goal babbling: its forward model's error on the posture reached
            e_u = e_s = scores(q_next, tr.s_next)
            cell = None if tr.s_next is None or e_u is None else self.control.index(self.control.cell(tr.s_next))
            if choice.goal is not None and tr.s_next is not None:
                e_p = float(np.linalg.norm(choice.goal - tr.s_next))
        elif tr.valid:
            kw = {"q": q} if self.context and q is not None else {}
            u_hat = self.models.control(tr.s, ds, **kw)
            if self.cfg.confidence.control_error == "outcome":
                u_cmd = np.clip(u_hat, *command_box(self.cfg.motor))
                e_u = float(np.linalg.norm(self.models.predict(tr.s, u_cmd, **kw) - ds))
            e_s = float(np.linalg.norm(self.models.predict(tr.s, tr.u_executed, **kw) - ds))
            if self.cfg.confidence.control_error == "prediction":
                e_u = e_s
            elif self.cfg.confidence.control_error == "command":
                e_u = float(np.linalg.norm(u_hat - tr.u_executed))
            if choice.goal is not None:
                e_p = float(np.linalg.norm(choice.goal - tr.s_next))
        ex = self.cfg.exploration
        scored = (
            tr.valid and not (ex.score_only_u_space and choice.mode == "S") and not (ex.skip_clipped and tr.clipped)
        )
        return StepRecord(
            task=self.name,
            epoch=epoch,
            step=step,
            time=float(tr.time),
            s=tr.s,
            s_next=tr.s_next,
            u_cmd=np.asarray(tr.u_commanded, float),
            u=np.asarray(tr.u_executed, float),
            ds=ds,
            mode=choice.mode,
            goal=choice.goal,
            goal_cell=None if choice.goal_cell is None else self.control.index(choice.goal_cell),
            clipped=bool(tr.clipped),
            valid=tr.valid,
            e_u=e_u,
            e_s=e_s,
            e_p=e_p,
            cell=cell,
            scored=bool(scored),
            c_control=None,
            c_prediction=None,
        )

    def apply(self, rec: StepRecord) -> None:
        """Take a step into account: confidence (eq. 11-12, if scored), coverage, give-up counts, sample.

        Fills `rec.c_control` / `rec.c_prediction` with the step cell's confidences afterwards.
        """
        c = self.cfg.confidence
        if rec.cell is not None:
            cell = self.control.unravel(rec.cell)
            if rec.scored:
                sigma_c = c.sigma_u if c.control_error == "command" else (c.sigma_outcome or c.sigma_s)
                cu, cs = normalised(rec.e_u, sigma_c), normalised(rec.e_s, c.sigma_s)
                self.control.update(cell, cu, c.alpha)
                self.prediction.update(cell, cs, c.alpha)
                self.control_global.update(cu, c.alpha)
                self.prediction_global.update(cs, c.alpha)
            if rec.valid:
                self.control.visit(cell)
                self.prediction.visit(cell)
            rec.c_control, rec.c_prediction = self.control[cell], self.prediction[cell]
        goal_cell = None if rec.goal_cell is None else self.control.unravel(rec.goal_cell)
        self.explorer.record(rec.mode, goal_cell, rec.clipped)
        self.add_sample(rec)
        st = self.epoch_stats
        st["steps"] += 1
        st["valid"] += int(rec.valid)
        st["s_space"] += int(rec.mode == "S")
        st["clipped"] += int(rec.clipped)

    def add_sample(self, rec: StepRecord) -> None:
        """Count the step and, if both states were seen, keep it as training data."""
        self.total_steps += 1
        q, q_next = self._pending or (None, None)
        self._pending = None
        if self.baseline is not None:
            self.baseline.record(q_next, rec.s_next)
        if self.memory is not None and q_next is not None and rec.s_next is not None:
            self.memory.add(q_next, rec.s_next)
        returning, self._returning = self._returning, False
        if rec.valid and not returning:  # a return home (episode_steps) is counted, not learned from
            self._s.append(rec.s)
            self._u.append(rec.u)
            self._ds.append(rec.ds)
            if q is not None:
                self._q.append(np.asarray(q, float))

    # --- learning ----------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        return len(self._s)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All training samples so far: states, executed commands, state changes (rows)."""
        ns, nm = self.cfg.state_dim, self.cfg.motor_dim
        if not self._s:
            return np.zeros((0, ns)), np.zeros((0, nm)), np.zeros((0, ns))
        return np.array(self._s), np.array(self._u), np.array(self._ds)

    def learn(self, iterations: int) -> None:
        """L iterations of off-line learning of Phi and Psi on all samples so far."""
        if self.baseline is not None:
            self.baseline.learn()  # the memory grows with every step; a forward model is refitted on it
            return
        if self._s and self.context:
            if len(self._q) != len(self._s):
                raise RuntimeError(f"task {self.name}: posture-conditioned runs need every posture (no resume)")
            s, u, ds = self.samples()
            self.last_eta = self.models.fit(s, u, ds, np.array(self._q), iterations, self.train_rng)
        elif self._s:
            self.last_eta = self.models.fit(*self.samples(), iterations, self.train_rng)
        else:
            return
        diverged = self.models.bank is not None and self.last_eta == 0.0  # a local linear model has no rate
        self.diverged_fits = self.diverged_fits + 1 if diverged else 0
        stop = self.cfg.network.diverged_fits_stop
        if stop and self.diverged_fits >= stop:
            raise TrainingDiverged(
                f"confsm: task {self.name}: training diverged at every rate in {self.diverged_fits} fits in a row "
                f"on {self.n_samples} samples (weights unchanged since); the run stops "
                "(network.eta, network.diverged_fits_stop)"
            )

    def metrics(self) -> dict:
        losses = {"phi": None, "psi": None}
        if self._s and self.context and len(self._q) == len(self._s):
            losses = self.models.losses(*self.samples(), np.array(self._q))
        elif self._s and not self.context:
            losses = self.models.losses(*self.samples())
        st = self.epoch_stats
        return {
            "samples": self.total_steps,
            "valid_samples": self.n_samples,
            "epoch_steps": st["steps"],
            "epoch_valid": st["valid"],
            "s_space_steps": st["s_space"],
            "clipped_steps": st["clipped"],
            "control_confidence": self.control.mean(),
            "prediction_confidence": self.prediction.mean(),
            "control_confidence_global": self.control_global.value,
            "prediction_confidence_global": self.prediction_global.value,
            "confidence_coverage": self.control.coverage(),
            "prediction_coverage": self.prediction.coverage(),
            "visited_coverage": self.control.visited(),
            "loss_phi": losses["phi"],
            "loss_psi": losses["psi"],
            "eta": self.last_eta,
            "given_up_cells": len(self.explorer.given_up),
        }

    # --- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Weights, confidences, give-up counts, the goal pursued and RNG states: plain values for `weights_only`
        loading, all a continuation needs to go on as the run would have (with the world as it was)."""
        ex = self.explorer
        pursuit = None
        if ex.pursuit is not None:
            goal, cell, left = ex.pursuit
            pursuit = [goal.tolist(), None if cell is None else self.control.index(cell), left]
        return {
            "models": {}
            if self.models.bank is None
            else {k: v.clone() for k, v in self.models.bank.state_dict().items()},
            "control": torch.from_numpy(self.control.values.copy()),
            "prediction": torch.from_numpy(self.prediction.values.copy()),
            "visits": torch.from_numpy(self.control.visits.copy()),
            "control_global": self.control_global.value,
            "prediction_global": self.prediction_global.value,
            "clipped_tries": [[self.control.index(c), n] for c, n in ex.clipped_tries.items()],
            "given_up": sorted(self.control.index(c) for c in ex.given_up),
            "pursuit": pursuit,
            "last_eta": self.last_eta,
            "diverged_fits": self.diverged_fits,
            "explore_rng": self.explore_rng.bit_generator.state,
            "train_rng": self.train_rng.bit_generator.state,
            "total_steps": self.total_steps,
        } | ({} if self.baseline is None else {"baseline": self._baseline_state()})

    def _baseline_state(self) -> dict:
        """A baseline's memory and the posture it commands from: neither is in the store."""
        return {**self.baseline.state_dict(), "q_now": None if self.q_now is None else self.q_now.tolist()}

    def load_state_dict(self, d: dict) -> None:
        """Restore a checkpoint; training samples are not in it (they come back from the store)."""
        if self.models.bank is not None:
            self.models.bank.load_state_dict(d["models"])
        self.control.values[...] = d["control"].numpy()
        self.prediction.values[...] = d["prediction"].numpy()
        self.control.visits[...] = d["visits"].numpy()
        self.prediction.visits[...] = d["visits"].numpy()
        self.control_global.value = float(d["control_global"])
        self.prediction_global.value = float(d["prediction_global"])
        ex = self.explorer
        ex.clipped_tries = {self.control.unravel(i): int(n) for i, n in d["clipped_tries"]}
        ex.given_up = {self.control.unravel(i) for i in d["given_up"]}
        pursuit = d.get("pursuit")  # absent from checkpoints written before it was kept
        ex.pursuit = None
        if pursuit is not None:
            goal, cell, left = pursuit
            ex.pursuit = (np.asarray(goal, float), None if cell is None else self.control.unravel(cell), int(left))
        self.last_eta = d.get("last_eta")
        self.diverged_fits = int(d.get("diverged_fits", 0))  # absent from checkpoints written before it was kept
        self.explore_rng.bit_generator.state = d["explore_rng"]
        self.train_rng.bit_generator.state = d["train_rng"]
        self.total_steps = 0  # recounted by add_sample/apply while the store is read back
        if self.baseline is not None:
            if "baseline" not in d:
                raise ValueError(f"task {self.name}: the checkpoint has no {self.cfg.exploration.mode} memory")
            self.baseline.load_state_dict(d["baseline"])
            q_now = d["baseline"]["q_now"]
            self.q_now = None if q_now is None else np.asarray(q_now, float)
        self._s, self._u, self._ds, self._q = [], [], [], []
