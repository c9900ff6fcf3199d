"""Side-by-side benchmark of one experiment and seed: HAL embedded, direct environment, learner alone.

    .venv/bin/python tools/bench_run.py [EXPERIMENT.yaml] [--epochs E] [--steps K] [--iterations L]
                                        [--out DIR] [--set KEY=VALUE ...]

In one invocation, with the same experiment and seed:
(a) `confsm run` embedded through the HAL (emulated cards on virtual CAN, Zenoh cameras, lockstep);
(b) the same through `environment: direct` (the MuJoCo world in process: no bus, no camera transport);
(c) the learner alone: a fresh learner with the same seed trains, epoch by epoch, on the samples (a)
    stored (L iterations on all samples up to that epoch), no robot.
With `--pair`, also as a user runs them, each a fresh process: (e) `confsm run` embedded, and (d) the
README's two daemons, `confsm sim ROBOT --set can.bus.interface=zenoh` started beside
`confsm learn EXPERIMENT --set robot.can.bus.interface=zenoh` (wall time from both starts to the
learner's exit, the simulator's start-up included), with the daemon pair / embedded ratio and whether
the two stored the same samples.
Prints wall seconds per phase (exploration, learning, evaluation: the explore_s / learn_s / eval_s of
each run's metrics.jsonl, summed over epochs), the robot time the exploration commanded (steps x dt)
over its wall time, and the HAL/direct ratios. Default: the README's main job
configs/experiments/james_active.yaml with its paper parameters (E=20, K=30, L=10,000); use the
flags to run it small. Timings depend on what else the machine runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from confsm import cli  # noqa: E402
from confsm.config import load_experiment  # noqa: E402
from confsm.run.folder import STORE, read_metrics  # noqa: E402
from confsm.run.store import comparable_rows  # noqa: E402

PHASES = ("explore_s", "learn_s", "eval_s")


def run_confsm(exp: Path, out: Path, sets: list[str]) -> tuple[dict, float]:
    """`confsm run` in process; (phase seconds summed over epochs, total wall seconds)."""
    argv = ["run", str(exp), "--out", str(out)]
    for s in sets:
        argv += ["--set", s]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    wall = time.perf_counter() - t0
    if rc not in (0, None):
        raise SystemExit(f"bench_run: confsm {' '.join(argv)} exited {rc}")
    lines = read_metrics(out)
    return {p: sum(m[p] for m in lines) for p in PHASES}, wall


def confsm_process(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    with log.open("w") as f:
        return subprocess.Popen([sys.executable, "-m", "confsm.cli", *args], cwd=ROOT, env=env, stdout=f, stderr=f)


def finished(proc: subprocess.Popen, log: Path) -> None:
    if proc.wait() != 0:
        raise SystemExit(f"bench_run: {' '.join(proc.args)} exited {proc.returncode}; see {log}")


def embedded_process(exp: Path, out: Path, sets: list[str]) -> float:
    """`confsm run` as a fresh process (imports and start-up included); its wall seconds."""
    log = out.with_suffix(".log")
    t0 = time.perf_counter()
    finished(confsm_process(["run", str(exp), "--out", str(out), *[f"--set={s}" for s in sets]], log), log)
    return time.perf_counter() - t0


def daemon_pair(exp: Path, robot: Path, out: Path, sets: list[str]) -> float:
    """The README's two daemons, started together, on a channel and port of their own; wall seconds from
    the starts to the learner's exit."""
    from drivers.zenoh_session import free_tcp_endpoint

    own = ["can.bus.interface=zenoh", f"can.bus.channel=bench-{os.getpid()}", f"zenoh.listen=[{free_tcp_endpoint()}]"]
    t0 = time.perf_counter()
    sim = confsm_process(["sim", str(robot), *[f"--set={o}" for o in own]], out.with_suffix(".sim.log"))
    try:
        learn = ["learn", str(exp), "--out", str(out), *[f"--set={s}" for s in sets]]
        log = out.with_suffix(".log")
        finished(confsm_process([*learn, *[f"--set=robot.{o}" for o in own]], log), log)
        wall = time.perf_counter() - t0
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait()
    return wall


def learner_alone(exp_path: Path, sets: list[str], run_dir: Path) -> dict:
    """Train a fresh learner per task on run_dir's stored samples, epoch by epoch; phase seconds."""
    from confsm.core.learner import TaskLearner
    from confsm.run.store import SampleStore

    exp = load_experiment(exp_path, sets)
    seeds = np.random.SeedSequence(exp.seed).spawn(len(exp.tasks))
    learn = 0.0
    with SampleStore(run_dir / "samples.sqlite") as store:
        for (name, task), ss in zip(exp.tasks.items(), seeds, strict=True):
            learner = TaskLearner(name, task, ss)
            records = store.records(name)
            for epoch in range(1, exp.epochs + 1):
                for rec in (r for r in records if r.epoch == epoch):
                    learner.add_sample(rec)
                t0 = time.perf_counter()
                learner.learn(exp.iterations)
                learn += time.perf_counter() - t0
    return {"explore_s": 0.0, "learn_s": learn, "eval_s": 0.0}


def warm_up(exp_path: Path, sets: list[str]) -> None:
    """Compile the training kernel (numba JIT) before timing, so that no run pays for it."""
    from confsm.core.learner import TaskLearner

    exp = load_experiment(exp_path, sets)
    name, task = next(iter(exp.tasks.items()))
    learner = TaskLearner(name, task, 0)
    rng = np.random.default_rng(0)
    n, ns, nm = 32, task.state_dim, task.motor_dim
    lo, hi = np.asarray(task.state_low), np.asarray(task.state_high)
    s = lo + (hi - lo) * rng.random((n, ns))
    learner.models.fit(s, rng.uniform(-5, 5, (n, nm)), rng.normal(0, 3, (n, ns)), 20, rng)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", nargs="?", default=str(ROOT / "configs/experiments/james_active.yaml"))
    ap.add_argument("--epochs", type=int, help="E (default: the experiment's)")
    ap.add_argument("--steps", type=int, help="K, steps per epoch (default: the experiment's)")
    ap.add_argument("--iterations", type=int, help="L (default: the experiment's)")
    ap.add_argument("--out", help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more experiment overrides")
    ap.add_argument("--pair", action="store_true", help="also (e) confsm run and (d) the daemon pair, as processes")
    args = ap.parse_args(argv)
    exp_path = Path(args.experiment)
    sets = list(args.set)
    for key, v in (("epochs", args.epochs), ("steps_per_epoch", args.steps), ("iterations", args.iterations)):
        if v is not None:
            sets.append(f"{key}={v}")
    exp = load_experiment(exp_path, sets)
    if exp.environment != "robot":
        raise SystemExit(f"bench_run: {exp_path} runs on environment {exp.environment!r}, not a robot")
    # The held-out set is named after the robot: keep the same one for the direct run.
    robot = Path(exp.robot).stem
    heldout = [f"tasks.{n}.evaluation.heldout=heldout/{robot}_{n}.npz" for n, t in exp.tasks.items()]
    heldout = [h for h, t in zip(heldout, exp.tasks.values(), strict=True) if t.evaluation.heldout is None]
    robot_s = sum(exp.steps(n) * exp.interval(n) for n in exp.tasks) * exp.epochs  # commanded, per task summed
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_run-"))
    base.mkdir(parents=True, exist_ok=True)
    print(
        f"bench_run: {exp.name} seed {exp.seed}, E={exp.epochs} K={exp.steps_per_epoch} L={exp.iterations}, "
        f"dt={exp.dt}; run folders under {base}",
        flush=True,
    )
    warm_up(exp_path, sets)
    rows = {}
    rows["hal"], wall_hal = run_confsm(exp_path, base / "hal", sets)
    rows["direct"], wall_direct = run_confsm(exp_path, base / "direct", [*sets, "environment=direct", *heldout])
    t0 = time.perf_counter()
    rows["learner"] = learner_alone(exp_path, sets, base / "hal")
    wall_learner = time.perf_counter() - t0
    walls = {"hal": wall_hal, "direct": wall_direct, "learner": wall_learner}
    names = {"hal": "(a) HAL embedded", "direct": "(b) direct", "learner": "(c) learner alone"}
    print(f"{'':20s} {'explore s':>10s} {'learn s':>10s} {'eval s':>10s} {'total s':>10s} {'robot/wall':>11s}")
    for k, r in rows.items():
        rt = f"{robot_s / r['explore_s']:11.1f}" if r["explore_s"] > 0 else f"{'-':>11s}"
        print(f"{names[k]:20s} {r['explore_s']:10.2f} {r['learn_s']:10.2f} {r['eval_s']:10.2f} {walls[k]:10.2f} {rt}")
    print(f"robot time commanded in exploration: {robot_s:.0f} s (steps x dt)")
    ratio = {p: rows["hal"][p] / rows["direct"][p] if rows["direct"][p] > 0 else float("nan") for p in PHASES}
    print(
        f"HAL/direct: exploration {ratio['explore_s']:.2f}x, learning {ratio['learn_s']:.2f}x, "
        f"evaluation {ratio['eval_s']:.2f}x, total {wall_hal / wall_direct:.2f}x"
    )
    lr = rows["learner"]["learn_s"]
    print(f"learning, HAL run / learner alone: {rows['hal']['learn_s'] / lr:.2f}x" if lr > 0 else "")
    if args.pair:
        wall_emb = embedded_process(exp_path, base / "embedded", sets)
        wall_pair = daemon_pair(exp_path, (exp_path.parent / exp.robot).resolve(), base / "pair", sets)
        same = comparable_rows(base / "pair" / STORE) == comparable_rows(base / "embedded" / STORE)
        print(f"(e) confsm run, a process: {wall_emb:.2f} s; (d) confsm sim + confsm learn: {wall_pair:.2f} s")
        print(f"daemon pair / embedded: {wall_pair / wall_emb:.2f}x; the same samples: {'yes' if same else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
