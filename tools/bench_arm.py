"""The cost of a run against the cost of its algorithm (issue #26 point 5), on a planar-arm experiment.

    .venv/bin/python tools/bench_arm.py [EXPERIMENT.yaml] [--seed N] [--set KEY=VALUE ...]

(a) `confsm run EXPERIMENT` as a user runs it, a fresh process with the evaluation off
    (`evaluation.kind=[]`: the evaluation is a measurement, not the algorithm): its CPU seconds (user + sys,
    interpreter start and imports included) and wall seconds;
(b) the algorithm alone, in this process after the imports: the same epochs of exploration (choose, step,
    make_record, apply) and learning on the same environment and seed, no store, checkpoints or figures;
then the ratio (a) / (b); (a') is (a) with `figures=false` (no end-of-run figures, matplotlib not imported).
Default: configs/experiments/arm7_confsm_goal.yaml. Timings depend on what else the machine runs; CPU seconds
less than wall seconds.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confsm.config import load_experiment  # noqa: E402
from confsm.envs.planar import make_planar_envs  # noqa: E402
from confsm.run.experiment import make_learners  # noqa: E402

OFF = ["tasks.{task}.evaluation.kind=[]"]


def run_cpu(exp: Path, sets: list[str]) -> tuple[float, float]:
    """(CPU, wall) seconds of `confsm run` in a child process."""
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "confsm.cli", "run", str(exp), "--out", str(Path(tmp) / "run")]
        for s in sets:
            argv += ["--set", s]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime, wall


def algorithm_cpu(exp: Path, sets: list[str]) -> float:
    """CPU seconds of the exploration and learning alone (every task, every epoch), in process."""
    cfg = load_experiment(exp, sets)
    envs, learners = make_planar_envs(cfg), make_learners(cfg)
    t0 = time.process_time()
    for epoch in range(1, cfg.epochs + 1):
        for name, lr in learners.items():
            env, s = envs[name], envs[name].observe()
            lr.start_epoch()
            for step in range(cfg.tasks[name].steps_per_epoch or cfg.steps_per_epoch):
                ch = lr.choose(s)
                tr = env.step(ch.u)
                lr.apply(lr.make_record(tr, ch, epoch, step))
                s = tr.s_next
            lr.learn(cfg.iterations)
    return time.process_time() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", nargs="?", default=str(ROOT / "configs/experiments/arm7_confsm_goal.yaml"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args()
    exp = Path(a.experiment)
    tasks = list(load_experiment(exp).tasks)
    sets = [f"seed={a.seed}", *(o.format(task=t) for t in tasks for o in OFF), *a.set]
    alone = algorithm_cpu(exp, sets)
    cpu, wall = run_cpu(exp, sets)
    bare, bare_wall = run_cpu(exp, [*sets, "figures=false"])
    print(f"bench_arm: {exp.name} seed {a.seed}")
    print(f"  (a) confsm run, evaluation off: {cpu:.2f} s CPU, {wall:.2f} s wall")
    print(f"  (a') the same, figures=false: {bare:.2f} s CPU, {bare_wall:.2f} s wall")
    print(f"  (b) exploration and learning alone: {alone:.2f} s CPU")
    print(f"  ratio (a) / (b): {cpu / alone:.2f}, (a') / (b): {bare / alone:.2f}")


if __name__ == "__main__":
    main()
