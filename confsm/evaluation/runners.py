"""Running the arm x seed runs of a comparison, each in a process of its own (`confsm compare`).

A run is a `RunSpec`: `python -m confsm.cli run EXPERIMENT --out DIR/runs/<arm>/seed_<N> --set seed=N
--set ...`. `CliRunner` starts it as that subprocess (the real path, with a log); `InProcessRunner`
runs it in a worker process of a pool that composes the environments as `confsm run` does
(development, tests). `run_one` keeps a finished run, resumes a partial one, and retries a failed
one from its last checkpoint.

The runs go through a `concurrent.futures.Executor`: the runner's own pool by default (`parallel`),
or any executor with the same interface (`open_executor`: `--scheduler ADDRESS` gives a Dask
distributed cluster, `distributed.Client.get_executor()`). Each task is `run_one(runner, spec)`, one
arm x seed writing only its own run folder, so a task whose worker dies is simply run again (Dask
does that itself) and resumes from the run's store and last checkpoint.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

from confsm.compose import open_environments, split_overrides
from confsm.run.folder import CHECKPOINTS, STORE, read_metrics
from drivers.teardown import die_with_parent

if TYPE_CHECKING:
    from confsm.config import ExperimentConfig


@dataclass
class RunSpec:
    """One arm x seed: `confsm run experiment --out out --set seed=N --set ...`."""

    arm: str
    seed: int
    experiment: Path
    overrides: list[str]
    out: Path
    log: Path

    def config(self) -> ExperimentConfig:
        """The experiment as this run sees it (`robot.` overrides go to the robot config)."""
        from confsm.config import load_experiment

        return load_experiment(self.experiment, [f"seed={self.seed}", *split_overrides(list(self.overrides))[0]])

    def state(self) -> str:
        """ "done" (metrics up to the last epoch), "partial" (a checkpoint to resume from) or "new"."""
        from confsm.run.store import latest_checkpoint

        lines = read_metrics(self.out, missing_ok=True)
        if lines and lines[-1]["epoch"] >= self.config().total_epochs:
            return "done"
        started = (self.out / STORE).exists() or latest_checkpoint(self.out / CHECKPOINTS)
        return "partial" if started else "new"


class CliRunner:
    """The real path: each run and each held-out build is a `python -m confsm.cli` subprocess."""

    parallel = ThreadPoolExecutor  # the work is in the subprocesses

    def __init__(self, timeout: float | None = None):
        self.timeout = timeout
        self._live: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self._stopped = False

    def __getstate__(self) -> dict:  # sent to cluster workers: the settings, not the processes
        return {"timeout": self.timeout}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["timeout"])

    def stop(self) -> None:
        """Kill the runs in flight and start no more (the comparison was interrupted); they resume next time."""
        with self._lock:
            self._stopped = True
            for proc in self._live:
                proc.kill()

    def _call(self, args: list[str], log: Path) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "confsm.cli", *args]
        with open(log, "ab") as f:
            f.write(("$ " + " ".join(cmd) + "\n").encode())
            f.flush()
            with self._lock:
                if self._stopped:
                    raise RuntimeError("the comparison was interrupted")
                proc = subprocess.Popen(
                    cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, preexec_fn=die_with_parent()
                )
                self._live.add(proc)
            try:
                rc = proc.wait(self.timeout)
            except subprocess.TimeoutExpired:
                rc = None
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                with self._lock:
                    self._live.discard(proc)
        if rc != 0:
            lines = [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
            why = "timed out" if rc is None else f"exit status {rc}"
            raise RuntimeError(f"confsm {args[0]} {why} ({log}): {lines[-1] if lines else 'no output'}")

    def heldout(self, experiment: Path, overrides: list[str], log: Path) -> None:
        self._call(["heldout", str(experiment), *[a for o in overrides for a in ("--set", o)]], log)

    def run(self, spec: RunSpec) -> None:
        args = ["run", str(spec.experiment), "--out", str(spec.out), "--set", f"seed={spec.seed}"]
        args += [a for o in spec.overrides for a in ("--set", o)]
        if spec.state() == "partial":
            args.append("--resume")
        self._call(args, spec.log)


class InProcessRunner:
    """Without a `confsm` subprocess: each run in a worker process that composes the environments as
    `confsm run` does (`confsm.compose.open_environments`: the planar arm, or the embedded robot) and adds
    the held-out evaluators (development, tests). Runs write no progress and no log."""

    @staticmethod
    def parallel(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(n, mp_context=get_context("spawn"))

    @staticmethod
    def stop() -> None:
        """Nothing to do: the pool's worker processes end with it."""

    @staticmethod
    def heldout(experiment: Path, overrides: list[str], log: Path) -> None:
        from confsm.config import load_experiment
        from confsm.evaluation.heldout import write_heldouts

        exp_over, robot_over = split_overrides(list(overrides))
        cfg = load_experiment(experiment, exp_over)
        with contextlib.ExitStack() as stack:
            envs = open_environments(cfg, experiment, robot_over, True, stack)
            write_heldouts(cfg, experiment, envs)

    @staticmethod
    def run(spec: RunSpec) -> None:
        from confsm.evaluation.heldout import load_heldouts
        from confsm.evaluation.metrics import make_evaluators
        from confsm.run.experiment import run_experiment

        cfg = spec.config()
        with contextlib.ExitStack() as stack:
            envs = open_environments(cfg, spec.experiment, split_overrides(list(spec.overrides))[1], True, stack)
            twin = (spec.experiment, [f"seed={spec.seed}", *spec.overrides])  # as `config()` reads it
            evaluators = make_evaluators(cfg, load_heldouts(cfg, spec.experiment), envs, spec.out, twin=twin)
            resume = spec.state() == "partial"
            run_experiment(
                cfg, envs, spec.out, resume=resume, progress=False, evaluators=evaluators, threads=envs.threads
            )


Runner = CliRunner | InProcessRunner


def run_one(runner: Runner, spec: RunSpec, retries: int) -> tuple[str, int, str]:
    """Run `spec` unless it is done; a failed attempt is resumed from its last checkpoint up to
    `retries` times. Returns (arm, seed, what happened); a failure is reported, not raised (the
    message is plain text: a worker's exception need not survive pickling)."""
    if spec.state() == "done":
        return spec.arm, spec.seed, "kept"
    errors = []
    for _ in range(retries + 1):
        try:
            runner.run(spec)
            return spec.arm, spec.seed, "ran" + (f" (after {len(errors)} failed attempt(s))" if errors else "")
        except Exception as e:  # noqa: BLE001 - any failure of one run must not stop the others
            errors.append(f"{type(e).__name__}: {e}")
    return spec.arm, spec.seed, "failed: " + " | ".join(errors)


@contextlib.contextmanager
def open_executor(runner: Runner, jobs: int, scheduler: str | Any | None = None) -> Iterator[Executor]:
    """Where the runs go: the runner's pool of `jobs` (no `scheduler`); a Dask distributed cluster
    (`scheduler`: its address, `tcp://HOST:8786`, or a `distributed.Client`/`LocalCluster`), through
    `Client.get_executor()`, a `concurrent.futures.Executor` whose futures `as_completed` takes; or
    any `concurrent.futures.Executor` given as `scheduler`. Closed (the pool, the client) on exit."""
    if scheduler is None:
        with runner.parallel(jobs) as pool:
            yield pool
        return
    if isinstance(scheduler, Executor):
        yield scheduler
        return
    from distributed import Client  # without the [cluster] extra the command says which one to install

    if isinstance(scheduler, Client):
        yield scheduler.get_executor(pure=False)
        return
    # every run is a task of its own (pure=False: a rerun of the comparison is not a cached result)
    with Client(scheduler, set_as_default=False) as client:
        yield client.get_executor(pure=False)
