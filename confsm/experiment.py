"""The epoch loop (paper Fig. 3, Table III): E x (K exploration steps on line, L learning iterations off line).

`run_experiment` drives one environment per task. In each epoch every task explores its K steps
in its own thread (tasks run concurrently, each environment pacing itself in robot time), then
every task trains Phi and Psi for L iterations on all its samples so far. Epoch 0 is the
untrained state, recorded before any step so that figures can start from it.

Stages (`TaskConfig.after`, the paper's iCub order): a task after another learns in the next E
epochs, so a run has E per stage. While one stage explores, the tasks of earlier stages run as
servos toward their goals and later ones hold or babble, in threads beside it, nothing recorded.

The run folder (`out_dir`):
- `config.yaml`: the config used;
- `samples.sqlite`: every step, committed as it is taken (`confsm/store.py`);
- `checkpoints/epoch_NNN.pt`: weights, confidences, RNG states and the run's history, per epoch;
- `metrics.jsonl`: one JSON object per epoch: `epoch`, `wall_time` (s, cumulative over sessions),
  `explore_s`, `learn_s`, `eval_s`, and `tasks: {name: {...}}` for the tasks of the epoch's stage:
  `task_epoch` (the task's own epoch, 0..E), the counts, confidences, coverages and losses of
  `TaskLearner.metrics()`, `us_per_iteration` (one iteration trains Phi and Psi together), and
  whatever the evaluators returned;
- `confidence.npz`: per task, the control and prediction maps at the end of each of its epochs
  (`<task>.control`, `<task>.prediction`: epochs x grid; `<task>.epochs`, its own epochs);
- the figures (`confsm/figures.py`).

Resume (`resume=True`): the last checkpoint is loaded, the samples stored after it are replayed
(their confidence updates are re-applied from the stored errors, so C is as it was) and the
interrupted epoch goes on from the number of steps already stored. The exploration RNG continues
from the checkpoint, so a resumed run is not step-for-step identical to an uninterrupted one.
"""

from __future__ import annotations

import fcntl
import io
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from confsm.config import ExperimentConfig
from confsm.env import Environment, FreeThreads, TaskThreads
from confsm.learner import TaskLearner
from confsm.progress import Progress
from confsm.robot_watch import RobotWatch
from confsm.run_folder import (
    CHECKPOINTS,
    CONFIDENCE,
    CONFIG,
    LOCK,
    METRICS,
    RESUMABLE,
    STORE,
    RunFolderError,
    same_run,
)
from confsm.store import (
    SampleStore,
    atomic_write_bytes,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from drivers import config as _config

Evaluator = Callable[[TaskLearner, Environment, int], Mapping[str, Any]]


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
        self.cfg, self.envs, self.out, self.threads, self.robot = cfg, envs, Path(out_dir), threads, robot
        self.progress = Progress(progress)
        self.evaluators = list(evaluators)
        self.learners = make_learners(cfg)
        for ev in self.evaluators:
            if hasattr(ev, "bind"):
                ev.bind(self.learners)
        self.metrics: list[dict] = []
        self.snapshots: dict[str, dict[str, list]] = {
            n: {"epochs": [], "control": [], "prediction": []} for n in cfg.tasks
        }
        self.store: SampleStore | None = None
        self.lock = None  # the open run-folder lock file
        self.home = {n: env.joint_positions() for n, env in envs.items()}  # the pose the run started from

    # --- start or resume ---------------------------------------------------------------------
    def open(self, resume: bool) -> tuple[int, dict[str, int]]:
        """Returns the first epoch to run and, per task, the steps of it already stored."""
        (self.out / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
        # One writer per run folder: a second process resuming the same run would interleave its steps.
        self.lock = open(self.out / LOCK, "w")  # noqa: SIM115 (held for the run's life)
        try:
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{self.out} is in use by another process") from None
        cfg_file = self.out / CONFIG
        ckpt = latest_checkpoint(self.out / CHECKPOINTS) if resume else None
        store_exists = (self.out / STORE).exists()
        if not resume and (store_exists or latest_checkpoint(self.out / CHECKPOINTS)):
            raise FileExistsError(f"{self.out} already holds a run: resume it or choose another folder")
        mine = _config.to_dict(self.cfg)
        if ckpt is not None and cfg_file.exists():
            saved = yaml.safe_load(cfg_file.read_text())
            if same_run(saved) != same_run(mine):
                raise RunFolderError(f"{cfg_file} differs from this config (only {RESUMABLE} may change on resume)")
        # Nothing is written before the checkpoint and the store are known to be this run's.
        state = load_checkpoint(ckpt) if ckpt is not None else None
        self.store = SampleStore(self.out / STORE)
        if state is None:
            atomic_write_bytes(cfg_file, yaml.safe_dump(mine, sort_keys=False).encode())
            self.store.delete_after(-1)  # a run killed before its first checkpoint took no steps
            return 0, {n: 0 for n in self.learners}
        done_epoch = self._check_checkpoint(ckpt, state)
        torch.set_rng_state(state["torch_rng"])
        self.metrics = list(state["history"]["metrics"])
        self.snapshots = {n: {k: list(v) for k, v in snap.items()} for n, snap in state["history"]["snapshots"].items()}
        started = {}
        for name, learner in self.learners.items():
            learner.load_state_dict(state["tasks"][name])
            learner.start_epoch()
            for rec in self.store.records(name):
                if rec.epoch <= done_epoch:
                    learner.add_sample(rec)
                else:
                    learner.apply(rec)  # replay: confidence, coverage, give-up counts, epoch counters
            kept = self.store.count(name) - learner.epoch_stats["steps"]
            if kept != state["tasks"][name]["total_steps"]:
                raise RunFolderError(
                    f"{self.out / STORE}: task {name} has {kept} steps up to epoch {done_epoch}, "
                    f"its checkpoint counted {state['tasks'][name]['total_steps']}"
                )
            started[name] = learner.epoch_stats["steps"]
        atomic_write_bytes(cfg_file, yaml.safe_dump(mine, sort_keys=False).encode())
        self._write_metrics()
        self.progress.line(
            f"resumed {self.out} after epoch {done_epoch}: "
            + ", ".join(f"{n} {k} steps of epoch {done_epoch + 1} replayed" for n, k in started.items())
        )
        stored = self.store.robots()
        if self.robot is not None and stored and stored[-1] != self.robot.instance:
            self.progress.line(
                f"resumed onto a new instance of robot {self.robot.robot}: {self.robot.instance} "
                f"(the stored samples came from {', '.join(str(r) for r in stored)})"
            )
        return done_epoch + 1, started

    def _check_checkpoint(self, path: Path, state: dict) -> int:
        """The checkpoint's epoch, once it is the one its file name says and was saved with the samples
        the store holds up to it (a checkpoint without a digest predates them: its epoch alone is checked)."""
        epoch = int(path.stem.rsplit("_", 1)[1])
        if int(state["epoch"]) != epoch:
            raise RunFolderError(f"{path}: holds epoch {state['epoch']}, its name says epoch {epoch}")
        digest = state.get("store_digest")
        if digest is not None and digest != self.store.digest(epoch):
            raise RunFolderError(
                f"{path}: saved with other samples than {self.out / STORE} holds up to epoch {epoch} (store digest)"
            )
        return epoch

    # --- one epoch ---------------------------------------------------------------------------
    def learning(self, epoch: int) -> list[str]:
        """The tasks that explore and learn in run epoch `epoch` (those of its stage; none at epoch 0)."""
        return [n for n in self.learners if self.cfg.task_epoch(n, epoch) not in (None, 0)]

    def side_tasks(self, epoch: int) -> dict[str, str]:
        """{task: "servo" | "babble"}: what the tasks outside this epoch's stage do while it explores."""
        learning = self.learning(epoch)
        if not learning:
            return {}
        stage, out = self.cfg.stage(learning[0]), {}
        for name, t in self.cfg.tasks.items():
            if self.cfg.stage(name) < stage:
                out[name] = "servo"
            elif self.cfg.stage(name) > stage and t.waiting == "babble":
                out[name] = "babble"
        return out

    def homing(self, name: str) -> Callable[[np.ndarray | None], np.ndarray | None]:
        """`seen(s)` for one task's loop: after `home_after_lost` unseen states in a row it moves the
        task's joints home and returns the state observed there, else it returns `s`."""
        n, env, lost = self.cfg.tasks[name].home_after_lost, self.envs[name], [0]

        def seen(s: np.ndarray | None) -> np.ndarray | None:
            lost[0] = 0 if s is not None else lost[0] + 1
            if not n or lost[0] < n:
                return s
            lost[0] = 0
            env.move_to(self.home[name])
            return env.observe()

        return seen

    def explore(self, epoch: int, started: dict[str, int]) -> None:
        def run(name: str) -> None:
            learner, env, seen = self.learners[name], self.envs[name], self.homing(name)
            k_total = self.cfg.steps(name)
            s = env.observe()
            for step in range(started[name], k_total):
                choice = learner.choose(s)
                tr = env.step(choice.u)
                rec = learner.make_record(tr, choice, epoch, step)
                if self.robot is not None:
                    self.robot.check()  # a step of a robot that vanished is not stored
                    rec.robot = self.robot.instance
                learner.apply(rec)
                self.store.add(rec)
                s = seen(tr.s_next)
                st = learner.epoch_stats
                self.progress.live(
                    f"epoch {epoch}/{self.cfg.total_epochs} {name} step {step + 1}/{k_total} "
                    f"S-space {st['s_space'] / st['steps']:.0%} C {learner.control.mean():.3f}"
                )

        done = threading.Event()

        def side(name: str, how: str) -> None:
            """Servo toward the goal, or babble, unrecorded, until the learning tasks are done."""
            learner, env = self.learners[name], self.envs[name]
            seen = self.homing(name) if how == "servo" else (lambda s: s)  # babbling is free to roam
            s = env.observe()
            while not done.is_set():
                s = seen(env.step(learner.servo_command(s) if how == "servo" else learner.explorer.u_space()).s_next)

        names = [n for n in self.learning(epoch) if started[n] < self.cfg.steps(n)]
        sides = self.side_tasks(epoch) if names else {}
        if len(names) == 1 and not sides:
            run(names[0])
            return
        if not names:
            return
        order = {n: f"{i:03d}" for i, n in enumerate(self.cfg.tasks)}  # the turn order of a lockstep robot
        left, lock = [len(names)], threading.Lock()

        def learning(name: str) -> None:
            with self.threads.participant(order[name]):
                try:
                    run(name)
                except BaseException:
                    done.set()
                    raise
                with lock:  # the last one ends the side tasks while it still has its turn: a fixed step
                    left[0] -= 1
                    if not left[0]:
                        done.set()

        def serving(name: str, how: str) -> None:
            with self.threads.participant(order[name]):
                side(name, how)

        workers = len(names) + len(sides)
        with self.threads.fork(workers), ThreadPoolExecutor(workers, thread_name_prefix="confsm-task") as pool:
            futures = [pool.submit(serving, n, how) for n, how in sides.items()]
            futures += [pool.submit(learning, n) for n in names]
            for f in futures:
                f.result()  # re-raises a task's error

    def evaluate(self, epoch: int) -> dict[str, dict]:
        """The evaluators' results for the tasks of this epoch's stage, called with each task's own epoch."""
        out: dict[str, dict] = {}
        for name, learner in self.learners.items():
            own = self.cfg.task_epoch(name, epoch)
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

    def record(self, epoch: int, explore_s: float, learn_s: dict[str, float], eval_s: float, evals: dict) -> dict:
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
            own = self.cfg.task_epoch(name, epoch)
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
        save_checkpoint(
            checkpoint_path(self.out / CHECKPOINTS, epoch),
            {
                "epoch": epoch,
                "tasks": {n: lr.state_dict() for n, lr in self.learners.items()},
                "torch_rng": torch.get_rng_state(),
                "history": {"metrics": self.metrics, "snapshots": self.snapshots},
                "store_digest": self.store.digest(epoch),
            },
        )
        self._write_metrics()
        self._write_confidence()
        return line

    def _write_metrics(self) -> None:
        text = "".join(json.dumps(m) + "\n" for m in self.metrics)
        atomic_write_bytes(self.out / METRICS, text.encode())

    def _write_confidence(self) -> None:
        arrays = {}
        for name, snap in self.snapshots.items():
            if not snap["epochs"]:
                continue  # a later stage's task, not started yet
            arrays[f"{name}.epochs"] = np.asarray(snap["epochs"])
            arrays[f"{name}.control"] = np.stack([t.numpy() for t in snap["control"]])
            arrays[f"{name}.prediction"] = np.stack([t.numpy() for t in snap["prediction"]])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(self.out / CONFIDENCE, buf.getvalue())

    def report(self, line: dict) -> None:
        for name, m in line["tasks"].items():
            # metrics.jsonl stores NaN as null (e.g. confidence of a task that had no valid sample)
            m = {k: float("nan") if v is None else v for k, v in m.items()}
            us = m["us_per_iteration"]
            own = "" if m["task_epoch"] == line["epoch"] else f" (its epoch {m['task_epoch']})"
            self.progress.line(
                f"epoch {line['epoch']:3d}/{self.cfg.total_epochs} {name}{own}: samples {m['samples']} "
                f"(valid {m['valid_samples']}), S-space {m['s_space_steps']}/{m['epoch_steps']}, "
                f"C control {m['control_confidence']:.3f} prediction {m['prediction_confidence']:.3f}, "
                f"coverage {m['confidence_coverage']:.2f}, visited {m['visited_coverage']:.2f}"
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
    """
    from confsm.figures import write_run_figures  # matplotlib only when a run is written

    run = _Run(cfg, envs, out_dir, progress, evaluators, threads or FreeThreads(), robot)
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: threading costs more than it gives
    try:
        first, started = run.open(resume)
        for epoch in range(first, cfg.total_epochs + 1):
            if not (epoch == first and any(started.values())):
                for learner in run.learners.values():
                    learner.start_epoch()
            t0 = time.perf_counter()
            run.explore(epoch, started)
            started = {n: 0 for n in started}
            t1 = time.perf_counter()
            learn_s = {}
            for name in run.learning(epoch):
                t = time.perf_counter()
                run.learners[name].learn(cfg.iterations)
                learn_s[name] = time.perf_counter() - t
            t2 = time.perf_counter()
            evals = run.evaluate(epoch)
            line = run.record(epoch, t1 - t0, learn_s, time.perf_counter() - t2, evals)
            run.report(line)
        write_run_figures(run.out)
        return run.metrics
    except Exception:
        if robot is not None:
            robot.check()  # what failed after the robot vanished (a wait timing out): the robot is gone
        raise
    finally:
        torch.set_num_threads(torch_threads)
        if run.store is not None:
            run.store.close()
        if run.lock is not None:
            run.lock.close()
