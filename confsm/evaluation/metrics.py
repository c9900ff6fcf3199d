"""Held-out metrics: reaching error, prediction error and coverage, on data never used for training
(the held-out sets of `confsm/evaluation/heldout.py`).

Each epoch `HeldOutEvaluator` (made by `make_evaluators`) measures, per task:
- reaching: from each start, `u = clip(Psi(s, s* - s), Du * G)` (the S-space command) in closed
  loop for `steps` steps; final error (pixels, mean over the cameras of a marker state; degrees
  for a joint-angle state), success within `tolerance`, share of trials that lost the state;
- prediction: `|Phi(s, u) - ds|` over the held-out transitions (state units);
- coverage: share of reachable cells (cells of the task's confidence grid holding a held-out
  state) with a training sample; confidence coverage: share of reachable cells with C > 0.5.

A task whose state is joint angles moved by another task with a fixed goal (iCub reaching: the
gaze, moved by fixation) is "settled" by it: after every command, the settling task runs
`settle_steps` closed-loop steps of its learned Psi toward its goal before the state is read.

Evaluators are named per task in `evaluation.kind`, as environments are: a built-in (`heldout`:
`HeldOutEvaluator`, `workspace`: `WorkspaceEvaluator`) or a `package.module:Class` subclassing
`Evaluator`. What an evaluator needs of the environment it declares in `requires` (capabilities,
`confsm.core.env`); one an environment cannot serve is refused at start (`check_evaluators`).
"""

from __future__ import annotations

import io
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from confsm.config import BUILTIN_EVALUATORS
from confsm.core.confidence import ConfidenceMap
from confsm.core.env import CAPABILITIES, WORKSPACE, declared
from confsm.core.state_space import Distance, Model, command_box, s_space_command, state_distance, tolerance
from confsm.evaluation.heldout import HeldOut
from confsm.run.folder import eval_file, read_metrics
from confsm.run.progress import Progress
from drivers.config import ConfigError
from drivers.robot import load_object

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from confsm.config import ExperimentConfig
    from confsm.core.env import Environment, WorkspaceEnvironment
    from confsm.core.learner import TaskLearner
    from confsm.evaluation.beside import BesideEvaluator


def closed_loop(
    env: Environment,
    psi: Model,
    goal: np.ndarray,
    steps: int,
    box: tuple[float, float],
    settle: Callable[[], None] | None = None,
) -> list[np.ndarray | None]:
    """`steps` S-space commands toward `goal` from the state seen now; the states seen (first: the start).

    With `settle`, the settling task runs after every move and the state is read afterwards. Stops
    early when the state is lost or when the model gives a non-finite command (a diverged network:
    nothing is sent); the last entry is then None.
    """
    s = env.observe()
    seen = [s]
    for _ in range(steps):
        if s is None:
            break
        u = s_space_command(psi, s, goal, box)
        if not np.all(np.isfinite(u)):
            seen.append(None)
            break
        if settle is None:
            s = env.step(u).s_next
        else:  # the state counts once the settling task has run (read before it, nothing holds it)
            env.move_to(env.joint_positions() + u)
            settle()
            s = env.observe()
        seen.append(s)
    return seen


@dataclass
class Trials:
    """Closed-loop reaching trials: `paths` (trials x steps + 1 x state, NaN after the state was lost)."""

    targets: np.ndarray
    paths: np.ndarray
    final_error: np.ndarray
    start_error: np.ndarray
    lost: np.ndarray

    def summary(self, tol: float) -> dict[str, float]:
        return {
            "heldout_reach_error": float(self.final_error.mean()),
            "heldout_reach_median": float(np.median(self.final_error)),
            "heldout_reach_success": float(((self.final_error <= tol) & ~self.lost).mean()),
            "heldout_reach_lost": float(self.lost.mean()),
            "heldout_reach_start_error": float(self.start_error.mean()),
        }


def reach_trials(
    env: Environment,
    psi: Model,
    ho: HeldOut,
    steps: int,
    box: tuple[float, float],
    dist: Distance,
    scene_envs: Mapping[str, Environment] | None = None,
    settle: Callable[[], None] | None = None,
    on_trial: Callable[[int, int], None] | None = None,
) -> Trials:
    """Run every trial of `ho`: place the scene and the start pose, then `steps` S-space commands.

    A lost trial (state not seen, or a non-finite command) has its error measured from the last
    state seen. With `settle`, the settling task runs after every move and the state is read
    afterwards (iCub reaching). `on_trial(i, n)` is called before trial i of n (progress).
    """
    scene_envs = scene_envs or {}
    n, ns = len(ho.targets), ho.targets.shape[1]
    paths = np.full((n, steps + 1, ns), np.nan)
    final, start, lost = np.zeros(n), np.zeros(n), np.zeros(n, bool)
    for i, target in enumerate(ho.targets):
        if on_trial is not None:
            on_trial(i, n)
        for name, e in scene_envs.items():
            e.move_to(ho.scene[name][i])
        env.move_to(ho.start_q[i])
        if settle is not None:
            settle()
        seen = closed_loop(env, psi, target, steps, box, settle)
        got = [x for x in seen if x is not None]
        for k, x in enumerate(seen):
            if x is not None:
                paths[i, k] = x
        ref = ho.start_s[i] if not got else got[0]
        start[i] = float(dist(ref, target))
        final[i] = float(dist(got[-1], target)) if got else start[i]
        lost[i] = seen[-1] is None
    return Trials(ho.targets.copy(), paths, final, start, lost)


def prediction_errors(phi: Model, ho: HeldOut, dist: Distance) -> np.ndarray:
    """`|Phi(s, u) - ds|` per held-out transition (state units)."""
    if len(ho.pred_s) == 0:
        return np.zeros(0)
    return np.asarray(dist(phi(ho.pred_s, ho.pred_u), ho.pred_ds), float)


def reachable_cells(states: np.ndarray, cmap: ConfidenceMap) -> np.ndarray:
    """Boolean mask over `cmap`'s grid: cells holding at least one of `states`."""
    mask = np.zeros(cmap.grid, bool)
    for s in states:
        mask[cmap.cell(s)] = True
    return mask


def coverage(visits: np.ndarray, reachable: np.ndarray) -> float:
    """Share of reachable cells with at least one sample."""
    return float((np.asarray(visits) > 0)[reachable].mean()) if reachable.any() else 0.0


def confidence_coverage(values: np.ndarray, reachable: np.ndarray, threshold: float = 0.5) -> float:
    """Share of reachable cells whose confidence exceeds `threshold`."""
    return float((np.asarray(values) > threshold)[reachable].mean()) if reachable.any() else 0.0


class Evaluator(ABC):
    """An evaluator `evaluation.kind` names. `run_experiment` calls it after each epoch's learning (and at
    epoch 0) as `evaluator(learner, env, epoch) -> {metric: value}` for the tasks naming it, `epoch` being
    the task's own; the values join the task's line of metrics.jsonl and the arm is moved back afterwards.
    A `package.module:Class` is built as `Class(cfg, envs)` (the experiment config, {task: Environment}).

    `requires`: the capabilities (`confsm.core.env`) the environment of each task it evaluates must declare.
    """

    requires: frozenset[str] = frozenset()

    def bind(self, learners: Mapping[str, TaskLearner]) -> None:  # noqa: B027 - an optional hook
        """Every task's learner, given once before the first epoch (nothing to keep by default)."""

    @abstractmethod
    def __call__(self, learner: TaskLearner, env: Environment, epoch: int) -> Mapping[str, Any]:
        """The metrics of `learner`'s task at its epoch `epoch`, measured on `env`."""


class ForTasks(Evaluator):
    """`evaluator` for `tasks` only: the run's other tasks get no metrics from it."""

    def __init__(self, evaluator: Evaluator, tasks: list[str]):
        self.evaluator, self.tasks = evaluator, set(tasks)
        self.requires = evaluator.requires

    def bind(self, learners: Mapping[str, TaskLearner]) -> None:
        self.evaluator.bind(learners)

    def __call__(self, learner: TaskLearner, env: Environment, epoch: int) -> Mapping[str, Any]:
        return self.evaluator(learner, env, epoch) if learner.name in self.tasks else {}


class HeldOutEvaluator(Evaluator):
    """`run_experiment` evaluator: the held-out metrics of each task with a held-out set.

    `envs` are the run's environments (a trial places the other tasks' joints too); tasks are
    evaluated in config order, so a settling task must come before the task it settles.
    With `out_dir`, each evaluation's trials go to `out_dir/eval/<task>_epoch_NNN.npz`
    (reaching paths, prediction trials) for the report's Fig. 6 and 7.
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        heldouts: Mapping[str, HeldOut],
        envs: Mapping[str, Environment],
        out_dir: str | Path | None = None,
        progress: Callable[[str], None] | None = None,
    ):
        self.cfg, self.heldouts, self.envs = cfg, dict(heldouts), dict(envs)
        self.progress = progress  # `progress(line)`: a line when a reaching evaluation starts and ends
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.settled = cfg.settlers()
        order = list(cfg.tasks)
        for t, f in self.settled.items():
            if order.index(f) > order.index(t):
                raise ValueError(f"task {f} settles the state of {t}: list it before {t} in `tasks`")
        self._learners: dict[str, TaskLearner] = {}
        self._reachable: dict[str, np.ndarray] = {}

    def bind(self, learners: Mapping[str, TaskLearner]) -> None:
        """All the run's learners (`run_experiment` calls this): a settling task's Psi is needed even
        in epochs where that task itself is not evaluated (a later stage, or after a resume)."""
        self._learners.update(learners)

    def _settle(self, name: str) -> Callable[[], None] | None:
        f = self.settled.get(name)
        if f is None:
            return None
        if f not in self._learners:
            raise RuntimeError(f"task {f} (which settles {name}) has not been evaluated yet")
        lf, tf = self._learners[f], self.cfg.tasks[f]
        goal, steps = np.asarray(tf.exploration.goal_state, float), self.cfg.tasks[name].evaluation.settle_steps

        def settle() -> None:
            closed_loop(self.envs[f], lf.models.control, goal, steps, command_box(tf.motor))

        return settle

    def __call__(self, learner: TaskLearner, env: Environment, epoch: int) -> dict[str, Any]:
        name, task = learner.name, learner.cfg
        self._learners[name] = learner
        ho = self.heldouts.get(name)
        if ho is None:
            return {}
        dist = state_distance(task)
        if name not in self._reachable:
            self._reachable[name] = reachable_cells(ho.states, learner.control)
        reach = self._reachable[name]
        pe = prediction_errors(learner.models.predict, ho, dist)
        out: dict[str, Any] = {
            "heldout_prediction_error": float(pe.mean()) if len(pe) else None,
            "heldout_prediction_median": float(np.median(pe)) if len(pe) else None,
            "heldout_coverage": coverage(learner.control.visits, reach),
            "heldout_confidence_coverage": confidence_coverage(learner.control.values, reach),
            "heldout_prediction_confidence_coverage": confidence_coverage(learner.prediction.values, reach),
        }
        trials = None
        if self.reaches(name, epoch):
            trials = self.trials(learner, env, epoch)
            out.update(trials.summary(tolerance(task)))
        if self.out_dir is not None:
            self._write(name, epoch, ho, learner, trials)
        return out

    def reaches(self, name: str, epoch: int) -> bool:
        """Whether the run's own evaluation of `name` at its epoch `epoch` runs the reaching trials (`every`)."""
        return self.cfg.tasks[name].evaluation.reaches(epoch, self.cfg.epochs)

    def reaching(self, learner: TaskLearner, env: Environment, epoch: int) -> dict[str, Any]:
        """Only the reaching trials of `learner`'s task at its epoch `epoch` (`confsm.evaluation.beside`'s twin):
        their metrics, the trials written with the prediction arrays as `__call__` writes them."""
        name, ho = learner.name, self.heldouts[learner.name]
        self._learners[name] = learner
        trials = self.trials(learner, env, epoch)
        if self.out_dir is not None:
            self._write(name, epoch, ho, learner, trials)
        return trials.summary(tolerance(learner.cfg))

    def trials(self, learner: TaskLearner, env: Environment, epoch: int) -> Trials:
        """The held-out reaching trials of `learner`'s task from its set's starts (the other tasks' joints placed
        for each and put back afterwards)."""
        name, task, ho = learner.name, learner.cfg, self.heldouts[learner.name]
        ev = task.evaluation
        others = {n: self.envs[n] for n in ho.scene if n in self.envs}
        saved = {n: e.joint_positions() for n, e in others.items()}
        n_trials, t0 = len(ho.targets), time.monotonic()
        bar = Progress(self.progress is not None)
        if self.progress is not None:
            self.progress(
                f"confsm: held-out evaluation of {name}, epoch {epoch}: "
                f"{n_trials} reaching trials, {ev.steps} steps each"
            )
        try:
            trials = reach_trials(
                env,
                learner.models.control,
                ho,
                ev.steps,
                command_box(task.motor),
                state_distance(task),
                others,
                self._settle(name),
                on_trial=lambda i, n: bar.live(f"  held-out {name}: trial {i + 1}/{n}"),
            )
        finally:
            for n, e in others.items():
                e.move_to(saved[n])
        if self.progress is not None:
            bar.line(
                f"confsm: held-out evaluation of {name}, epoch {epoch}: done in {time.monotonic() - t0:.1f} s, "
                f"reach error {float(trials.final_error.mean()):.2f}"
            )
        return trials

    def _write(self, name: str, epoch: int, ho: HeldOut, learner: TaskLearner, trials: Trials | None) -> None:
        from confsm.run.store import atomic_write_bytes

        arrays = {"pred_s": ho.pred_s, "pred_ds": ho.pred_ds, "pred_hat": learner.models.predict(ho.pred_s, ho.pred_u)}
        if trials is not None:
            arrays.update(
                targets=trials.targets,
                paths=trials.paths,
                final_error=trials.final_error,
                start_error=trials.start_error,
                lost=trials.lost,
            )
        path = eval_file(self.out_dir, name, epoch)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())


class WorkspaceEvaluator(Evaluator):
    """Beyond the paper (issue #16): reaching over the whole workspace of an arm (the planar arm observed
    at the hand), on environments with the `WORKSPACE` capability (`confsm.core.env.WorkspaceEnvironment`).

    For each task with `evaluation.workspace_targets` > 0: that many targets uniform over the reachable
    workspace (`env.workspace_targets`, seeded by `evaluation.seed`), each reached from the rest posture
    (`env.home`) by `TaskLearner.reach` (`workspace_steps` closed-loop S-space steps, or a baseline's
    one-shot inverse); the error is the distance from the target to the noise-free state reached
    (`env.project`). Measured at epoch 0 and when the task's sample count is one of `evaluation.at_samples`
    (every epoch when empty, and at the last one). Returns `workspace_reach_error` (mean),
    `workspace_reach_median` and `workspace_reach_p90`; on an environment with its own evaluation world
    (`PlanarArm.evaluation`: observation noise from a seeded stream of its own, the training stream and
    pose left as they were) also `workspace_reach_error_noise_free`, the same trials observed without noise.
    """

    requires = frozenset({WORKSPACE})

    def __init__(self, cfg: ExperimentConfig, envs: Mapping[str, Environment]):
        self.cfg, self.envs = cfg, dict(envs)
        self._targets: dict[str, np.ndarray] = {}

    def targets(self, name: str, env: WorkspaceEnvironment) -> np.ndarray:
        if name not in self._targets:
            ev = self.cfg.tasks[name].evaluation
            self._targets[name] = env.workspace_targets(ev.workspace_targets, ev.seed)
        return self._targets[name]

    def __call__(self, learner: TaskLearner, env: WorkspaceEnvironment, epoch: int) -> dict[str, Any]:
        ev = learner.cfg.evaluation
        if ev.workspace_targets <= 0:
            return {}
        if ev.at_samples and epoch not in (0, self.cfg.epochs) and learner.total_steps not in ev.at_samples:
            return {}
        own_world = getattr(env, "evaluation", None)  # the planar arm's: its own noise stream, nothing changed after
        out: dict[str, Any] = {}
        for noisy in (True, False) if own_world else (True,):
            with own_world(ev.seed, noisy) if own_world else nullcontext():
                e = self._errors(learner, env, ev.workspace_steps)
            if noisy:
                out.update(
                    workspace_reach_error=float(e.mean()),
                    workspace_reach_median=float(np.median(e)),
                    workspace_reach_p90=float(np.quantile(e, 0.9)),
                )
            else:
                out["workspace_reach_error_noise_free"] = float(e.mean())
        return out

    def _errors(self, learner: TaskLearner, env: WorkspaceEnvironment, steps: int) -> np.ndarray:
        home, errors = env.home, []
        for target in self.targets(learner.name, env):
            env.move_to(home)
            learner.reach(env, target, steps)
            errors.append(float(np.linalg.norm(env.project(env.joint_positions()) - target)))
        return np.asarray(errors)


def evaluator_class(name: str, source: str = "", field: str = "evaluation.kind") -> type[Evaluator]:
    """The class `name` stands for: a built-in (`BUILTIN_EVALUATORS`) or `package.module:Class`; one that does
    not import or is no `Evaluator` is a ConfigError naming `source` and `field`."""
    try:
        cls = load_object(BUILTIN_EVALUATORS.get(name, name))
    except ConfigError as e:
        cause = e.__cause__
        expected = f"an evaluator: an importable 'package.module:Class' ({cause})"
        raise ConfigError(source, field, expected, name) from cause
    if not (isinstance(cls, type) and issubclass(cls, Evaluator)):
        raise ConfigError(source, field, "a subclass of confsm.evaluation.metrics.Evaluator", name)
    return cls


def check_evaluators(
    cfg: ExperimentConfig, declared_by: Callable[[str], tuple[str, frozenset[str]]], source: str = ""
) -> dict[str, type[Evaluator]]:
    """{name: class} of every evaluator the tasks name, in order of first use; an evaluator whose `requires`
    the task's environment (`declared_by(task)`: its class name and capabilities, `confsm.core.env.declared`) does
    not declare is a ConfigError naming `source`, the task's `evaluation.kind` and the capability it lacks."""
    out: dict[str, type[Evaluator]] = {}
    for task, t in cfg.tasks.items():
        field = f"tasks.{task}.evaluation.kind"
        for name in t.evaluation.kinds():
            cls = out[name] = out.get(name) or evaluator_class(name, source, field)
            if not cls.requires:
                continue
            what, capabilities = declared_by(task)
            missing = sorted(cls.requires - capabilities)
            if missing:
                lacks = "; ".join(f"{c!r} ({CAPABILITIES.get(c, 'declared by the environment')})" for c in missing)
                raise ConfigError(
                    source,
                    field,
                    f"an environment declaring {lacks} for evaluator {name}: task {task}'s {what} declares "
                    f"{sorted(capabilities)}",
                    name,
                )
    return out


def make_evaluators(
    cfg: ExperimentConfig,
    heldouts: Mapping[str, HeldOut],
    envs: Mapping[str, Environment],
    out_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    twin: tuple[Path, list[str]] | None = None,
) -> list[Evaluator | BesideEvaluator]:
    """The evaluators for `run_experiment(..., evaluators=...)`: one per name the tasks' `evaluation.kind`
    give (checked by `check_evaluators`), each for the tasks naming it; `heldout` for those with a held-out
    set in `heldouts` (none without), and for those with `evaluation.beside` its twin in another process
    (`confsm.evaluation.beside.BesideEvaluator`), composed from `twin` (the experiment file and the `--set` items
    the run was composed from), which reads the checkpoints in `out_dir`. `progress(line)` is told when each
    held-out reaching evaluation starts and ends."""
    from confsm.evaluation import beside

    out: list[Evaluator | beside.BesideEvaluator] = []
    for name, cls in check_evaluators(cfg, lambda task: declared(envs[task])).items():
        tasks = [task for task, t in cfg.tasks.items() if name in t.evaluation.kinds()]
        if issubclass(cls, HeldOutEvaluator):
            sets = {task: heldouts[task] for task in tasks if task in heldouts}
            if sets:
                out.append(cls(cfg, sets, envs, out_dir, progress))
            if not beside.wanted(cfg, set(sets)):
                continue
            if out_dir is None or twin is None:
                raise ValueError("evaluation.beside: a twin needs the run folder and the experiment it comes from")
            if beside.has_twin(cfg, getattr(envs, "world", None)):
                out.append(beside.BesideEvaluator(cfg, set(sets), out_dir, twin, progress))
            else:
                (progress or log.warning)(
                    "confsm: evaluation.beside: a real robot has no twin to reach on; held-out reaching only at the "
                    "run's own evaluations (evaluation.every)"
                )
            continue
        ev = cls(cfg, envs)
        out.append(ev if len(tasks) == len(cfg.tasks) else ForTasks(ev, tasks))
    return out


def summary_lines(cfg: ExperimentConfig, run_dir: str | Path) -> list[str]:
    """What a finished run shows last (issue #16): per task, the last held-out (or workspace) reaching error
    and at how many samples, the coverage of the reachable cells and the S-space share of all steps; then
    where the figures are. Read back from the run folder, so a resumed run sums its whole history."""
    from confsm.config import ROBOT_ENVIRONMENTS

    rows, run = read_metrics(run_dir, missing_ok=True), Path(run_dir)
    out = []
    for name, task in cfg.tasks.items():
        mine = [r["tasks"][name] for r in rows if name in r.get("tasks", {})]
        if not mine:
            continue
        key = "workspace_reach_error" if any(m.get("workspace_reach_error") is not None for m in mine) else None
        key = key or "heldout_reach_error"
        unit = {"marker": " px", "joints": " deg"}[task.state.kind] if cfg.environment in ROBOT_ENVIRONMENTS else ""
        parts = []
        reached = [m for m in mine if m.get(key) is not None]
        if reached:
            what = "workspace" if key.startswith("workspace") else "held-out"
            parts.append(f"{what} reaching error {reached[-1][key]:.2f}{unit} at {reached[-1]['samples']} samples")
        if mine[-1].get("heldout_coverage") is not None:
            parts.append(f"reachable coverage {mine[-1]['heldout_coverage']:.2f}")
        steps = sum(m["epoch_steps"] for m in mine)
        share = sum(m["s_space_steps"] for m in mine) / steps if steps else 0.0
        parts.append(f"S-space share of the run {share:.2f} ({steps} steps)")
        out.append(f"confsm: {name}: " + ", ".join(parts))
    figures = sorted(p.name for p in run.glob("*.png"))
    if figures:
        out.append(f"confsm: figures in {run}: " + ", ".join(figures))
    return out
