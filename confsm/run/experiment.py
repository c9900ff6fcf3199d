"""The epoch loop (paper Fig. 3, Table III): E x (K exploration steps on line, L learning iterations off line).

`run_experiment` drives one environment per task. In each epoch every task explores its K steps
in its own thread (tasks run concurrently, each environment pacing itself in robot time), then
every task trains Phi and Psi for L iterations on all its samples so far. Epoch 0 is the
untrained state, recorded before any step so that figures can start from it.

Stages (`TaskConfig.after`, the paper's iCub order): a task after another learns in the next E
epochs, so a run has E per stage. While one stage explores, the tasks of earlier stages run as
servos toward their goals and later ones hold or babble, in threads beside it, nothing recorded.
Those threads are `confsm/run/task_loop.py`'s.

The run folder (`out_dir`, written through `confsm/run/writer.py`):
- `config.yaml`: the config used;
- `samples.sqlite`: every step, committed as it is taken (`confsm/run/store.py`);
- `checkpoints/epoch_NNN.pt`: per epoch, each task's weights, confidences, give-up counts, goal pursued and RNG
  states (exploration, minibatches), torch's RNG state, the tasks' home poses and the run's history;
- `checkpoints/epoch_NNN.world`: beside it, the robot side's world state then (`World`: a simulator's);
- `metrics.jsonl`: one JSON object per epoch: `epoch`, `wall_time` (s, cumulative over sessions),
  `explore_s`, `learn_s`, `eval_s`, and `tasks: {name: {...}}` for the tasks of the epoch's stage:
  `task_epoch` (the task's own epoch, 0..E), the counts, confidences, coverages and losses of
  `TaskLearner.metrics()`, `us_per_iteration` (one iteration trains Phi and Psi together), and
  whatever the evaluators returned;
- `confidence.npz`: per task, the control and prediction maps at the end of each of its epochs
  (`<task>.control`, `<task>.prediction`: epochs x grid; `<task>.epochs`, its own epochs);
- the figures (`confsm/run/figures.py`).

Resume (`resume=True`, `confsm/run/resume.py`): the last checkpoint is loaded and the samples up to it added
for learning. Which promise holds depends on the robot side:
- a simulator in lockstep (or `auto`: lockstep while a learner is attached), its world loaded back to its
  state at the checkpoint before the environments connected (`world.loaded`): the same run. The
  interrupted epoch runs again from its start, each step already stored taken again and checked against
  the store (a difference is a RunFolderError naming the task and step), nothing stored twice: samples
  and metrics are those of the uninterrupted run, the robot instance of the steps taken after the
  resume aside;
- a real robot or a free-running world (no world state, or none loaded): nothing lost, nothing
  duplicated. The steps stored after the checkpoint are replayed (their confidence updates re-applied
  from the stored errors, so C is as it was) and the epoch goes on from the number of steps already
  stored, the robot from where it is and the RNGs from the checkpoint: not step for step the same run.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from confsm.config import EpochPlan, ExperimentConfig
from confsm.core.env import Environment, FreeThreads, TaskThreads, World
from confsm.core.learner import TaskLearner
from confsm.core.steps import StepRecord
from confsm.run.folder import RunFolderError, world_file
from confsm.run.progress import Progress
from confsm.run.resume import restore
from confsm.run.robot_watch import RobotWatch
from confsm.run.task_loop import TaskLoop
from confsm.run.writer import RunFolder

Evaluator = Callable[[TaskLearner, Environment, int], Mapping[str, Any]]


@runtime_checkable
class BindsLearners(Protocol):
    """An evaluator that is handed the run's learners before the first epoch (`confsm.evaluation.metrics.Evaluator`
    declares it; a plain function evaluator does not)."""

    def bind(self, learners: Mapping[str, TaskLearner]) -> None: ...


@runtime_checkable
class LaterEvaluator(Protocol):
    """An evaluator whose metrics of an epoch come later, from elsewhere (`confsm.evaluation.beside`: a twin of
    the run's environments in another process, reading the run's checkpoints)."""

    def after_checkpoint(self, plan: EpochPlan) -> None:
        """The checkpoint of epoch `plan.epoch` is written."""

    def results(self, wait: bool) -> list[tuple[int, dict[str, dict]]]:
        """(epoch, {task: metrics}) of what came back; with `wait`, of everything handed out."""

    def close(self) -> None:
        """Let it go: the run ended (what was handed out came back) or failed or was stopped."""


def _plain(v: Any) -> Any:
    """JSON- and weights_only-safe values (numpy scalars and arrays to Python)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return None if math.isnan(float(v)) else float(v)
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    return v


def make_learners(cfg: ExperimentConfig) -> dict[str, TaskLearner]:
    """One learner per task, seeded from the experiment seed and the task's position."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(len(cfg.tasks))
    return {name: TaskLearner(name, t, ss) for (name, t), ss in zip(cfg.tasks.items(), seeds, strict=True)}


class _Run:
    def __init__(
        self,
        cfg: ExperimentConfig,
        envs: Mapping[str, Environment],
        out_dir: str | Path,
        progress: bool,
        evaluators: Iterable[Evaluator],
        threads: TaskThreads,
        robot: RobotWatch | None = None,
        world: World | None = None,
    ):
        missing = set(cfg.tasks) - set(envs)
        if missing:
            raise ValueError(f"no environment for task(s) {sorted(missing)}")
        for name, t in cfg.tasks.items():
            env = envs[name]
            if env.state_dim != t.state_dim or env.motor_dim != t.motor_dim:
                raise ValueError(
                    f"task {name}: environment has state {env.state_dim}-D and motor {env.motor_dim}-D, "
                    f"the config {t.state_dim}-D and {t.motor_dim}-D"
                )
        self.cfg, self.envs, self.robot, self.world = cfg, envs, robot, world
        self.folder = RunFolder(out_dir)
        self.out = self.folder.out
        self.progress = Progress(progress)
        self.later = [ev for ev in evaluators if isinstance(ev, LaterEvaluator)]
        self.evaluators = [ev for ev in evaluators if not isinstance(ev, LaterEvaluator)]
        self.learners = make_learners(cfg)
        for ev in self.evaluators:
            if isinstance(ev, BindsLearners):
                ev.bind(self.learners)
        self.metrics: list[dict] = []
        self.snapshots: dict[str, dict[str, list]] = {
            n: {"epochs": [], "control": [], "prediction": []} for n in cfg.tasks
        }
        self.tasks = TaskLoop(cfg, self.learners, envs, threads, self.progress, robot)

    def open(self, resume: bool) -> tuple[int, dict[str, int], dict[str, list[StepRecord]]]:
        """Returns the first epoch to run and, per task, the steps of it already stored: replayed (their
        number), or to be taken again (the steps: the world is as it was at the checkpoint)."""
        done_epoch = self.folder.open(self.cfg, resume)
        if done_epoch is None:
            return 0, {n: 0 for n in self.learners}, {}
        state, store = self.folder.state, self.folder.store
        torch.set_rng_state(state["torch_rng"])
        self.metrics = list(state["history"]["metrics"])
        self.snapshots = {n: {k: list(v) for k, v in snap.items()} for n, snap in state["history"]["snapshots"].items()}
        if "home" in state:  # not in a checkpoint written before the home poses were kept: the pose found now
            self.tasks.home = {n: q.numpy() for n, q in state["home"].items()}
        why = self.not_the_same_world(done_epoch)
        after = restore(self.learners, store, state, done_epoch, store.path, replay=why is not None)
        self.folder.write_config()
        self.folder.write_metrics(self.metrics)
        counts = {n: len(steps) for n, steps in after.items()}
        how = "taken again" if why is None else "replayed"
        self.progress.line(
            f"resumed {self.out} after epoch {done_epoch}: "
            + ", ".join(f"{n} {k} steps of epoch {done_epoch + 1} {how}" for n, k in counts.items())
            + (
                "; the world as it was then: the same run"
                if why is None
                else f"; {why}: nothing lost, nothing duplicated, not step for step the same run"
            )
        )
        stored = store.robots()
        if self.robot is not None and stored and stored[-1] != self.robot.instance:
            self.progress.line(
                f"resumed onto a new instance of robot {self.robot.robot}: {self.robot.instance} "
                f"(the stored samples came from {', '.join(str(r) for r in stored)})"
            )
        if why is None:
            return done_epoch + 1, {n: 0 for n in counts}, after
        return done_epoch + 1, counts, {}

    def not_the_same_world(self, done_epoch: int) -> str | None:
        """Why the world is not as it was at the checkpoint of `done_epoch` (None: it is)."""
        saved = self.folder.state.get("world_digest")
        if saved is None:
            return "no world state came with the checkpoint"
        if self.world is None or self.world.loaded is None:
            return "the checkpoint's world state was not loaded into the world"
        if not self.folder.saved_with(self.world.loaded):
            raise RunFolderError(f"{world_file(self.out, done_epoch)}: not the world state of its checkpoint (digest)")
        return None

    def evaluate(self, plan: EpochPlan) -> dict[str, dict]:
        """The evaluators' results for the tasks of this epoch's stage, called with each task's own epoch."""
        out: dict[str, dict] = {}
        for name, learner in self.learners.items():
            own = plan.own.get(name)
            if own is None:
                continue
            env, res = self.envs[name], {}
            if self.evaluators:
                q = env.joint_positions()
                for ev in self.evaluators:
                    res.update(ev(learner, env, own))
                env.move_to(q)  # exploration goes on from where it was
            out[name] = res
        return out

    def hand_on(self, plan: EpochPlan) -> None:
        """Epoch `plan.epoch`'s checkpoint to the later evaluators, and what they gave back into the metrics."""
        for ev in self.later:
            ev.after_checkpoint(plan)
        self.take_back(wait=False)

    def take_back(self, wait: bool) -> None:
        """The later evaluators' metrics into their epochs' lines (metrics.jsonl rewritten when any came)."""
        came = [got for ev in self.later for got in ev.results(wait)]
        for epoch, tasks in came:
            line = next(m for m in self.metrics if m["epoch"] == epoch)
            for name, got in tasks.items():
                line["tasks"][name].update(_plain(got))
        if came:
            self.folder.write_metrics(self.metrics)

    def record(self, plan: EpochPlan, explore_s: float, learn_s: dict[str, float], eval_s: float, evals: dict) -> dict:
        epoch = plan.epoch
        prev = self.metrics[-1]["wall_time"] if self.metrics else 0.0
        line = {
            "epoch": epoch,
            "wall_time": prev + explore_s + sum(learn_s.values()) + eval_s,
            "explore_s": explore_s,
            "learn_s": sum(learn_s.values()),
            "eval_s": eval_s,
            "tasks": {},
        }
        for name, learner in self.learners.items():
            own = plan.own.get(name)
            if own is None:
                continue  # not this task's stage: nothing of it changed
            m = {"task_epoch": own, **learner.metrics()}
            it = self.cfg.iterations if name in learn_s and learner.n_samples else 0
            m["us_per_iteration"] = learn_s[name] / it * 1e6 if it else None
            m.update(evals[name])
            line["tasks"][name] = m
            snap = self.snapshots[name]
            snap["epochs"].append(own)
            snap["control"].append(torch.from_numpy(learner.control.values.copy()))
            snap["prediction"].append(torch.from_numpy(learner.prediction.values.copy()))
        line = _plain(line)
        self.metrics.append(line)
        self.folder.save_checkpoint(
            epoch,
            {
                "tasks": {n: lr.state_dict() for n, lr in self.learners.items()},
                "torch_rng": torch.get_rng_state(),
                "home": {n: torch.from_numpy(q.copy()) for n, q in self.tasks.home.items()},
                "history": {"metrics": self.metrics, "snapshots": self.snapshots},
            },
            # every task thread is idle: a lockstep world stands at the stop the next epoch starts from
            None if self.world is None else self.world.fetch(),
        )
        self.folder.write_metrics(self.metrics)
        self.folder.write_confidence(self.snapshots)
        return line

    def report(self, line: dict) -> None:
        for name, m in line["tasks"].items():
            # metrics.jsonl stores NaN as null (e.g. confidence of a task that had no valid sample)
            m = {k: float("nan") if v is None else v for k, v in m.items()}
            us = m["us_per_iteration"]
            own = "" if m["task_epoch"] == line["epoch"] else f" (its epoch {m['task_epoch']})"
            self.progress.line(
                f"epoch {line['epoch']:3d}/{self.cfg.total_epochs} {name}{own}: samples {m['samples']} "
                f"(valid {m['valid_samples']}), S-space steps {m['s_space_steps']}/{m['epoch_steps']}, "
                f"mean control confidence {m['control_confidence']:.3f}, "
                f"mean prediction confidence {m['prediction_confidence']:.3f}, "
                f"grid confidence coverage {m['confidence_coverage']:.2f}, grid coverage {m['visited_coverage']:.2f}"
                + (f", learn {us:.0f} us/it" if us == us and us else "")
                + f"  [{line['wall_time']:.1f} s]"
            )


def run_experiment(
    cfg: ExperimentConfig,
    envs: Mapping[str, Environment],
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    evaluators: Iterable[Evaluator] = (),
    threads: TaskThreads | None = None,
    robot: RobotWatch | None = None,
    world: World | None = None,
    while_running: Callable[[], contextlib.AbstractContextManager[object]] = contextlib.nullcontext,
) -> list[dict]:
    """Run (or resume) the experiment; returns the per-epoch metrics (as in metrics.jsonl).

    `envs` maps each task name to its environment (the caller opens and closes them).
    `evaluators` are called after each epoch's learning (and at epoch 0) as
    `evaluator(task_learner, env, epoch) -> dict` for the tasks of the epoch's stage, `epoch` being
    the task's own; the result is merged into that task's metrics and the arm is moved back to where
    it was afterwards. An evaluator with a `bind(learners)` method is first given every task's
    learner. `threads` coordinates the tasks' threads with the robot (a lockstep robot's clock runs
    them one at a time; default: no coordination). While Phi and Psi train off line, a lockstep world
    stands still by itself (the learner is busy); a real robot simply holds its pose. `robot` watches
    the robot side: each stored step names its instance, and once it is gone the run raises RobotLost.
    `world` is the robot side's world state (`confsm.core.env.World`), saved with each checkpoint; a resume
    whose world was loaded with the last checkpoint's before the environments connected is the same run.
    `while_running()` is entered once the run is set up and left when it ends: where the process makes its
    choices for the run (the `confsm` command freezes the collector there, `confsm.cli.frozen_gc`).
    """
    run = _Run(cfg, envs, out_dir, progress, evaluators, threads or FreeThreads(), robot, world)
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: threading costs more than it gives
    running = contextlib.ExitStack()
    try:
        first, started, again = run.open(resume)
        for epoch in range(first):  # a resumed run's later evaluators go through its epochs from the first again
            run.hand_on(cfg.plan(epoch))
        running.enter_context(while_running())
        for epoch in range(first, cfg.total_epochs + 1):
            if not (epoch == first and any(started.values())):
                for learner in run.learners.values():
                    learner.start_epoch()
            plan = cfg.plan(epoch)
            t0 = time.perf_counter()
            run.tasks.explore(plan, started, run.folder.store, again)
            started, again = {n: 0 for n in started}, {}
            t1 = time.perf_counter()
            learn_s = {}
            for name in plan.learning:
                t = time.perf_counter()
                run.learners[name].learn(cfg.iterations)
                learn_s[name] = time.perf_counter() - t
            t2 = time.perf_counter()
            evals = run.evaluate(plan)
            line = run.record(plan, t1 - t0, learn_s, time.perf_counter() - t2, evals)
            run.report(line)
            run.hand_on(plan)
        run.take_back(wait=True)
        if cfg.figures:
            from confsm.run.figures import write_run_figures  # matplotlib only when figures are written

            write_run_figures(run.out)
        return run.metrics
    except Exception:
        if robot is not None:
            robot.check()  # what failed after the robot vanished (a wait timing out): the robot is gone
        raise
    finally:
        for ev in run.later:
            ev.close()
        running.close()
        torch.set_num_threads(torch_threads)
        run.folder.close()
