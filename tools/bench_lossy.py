"""Lockstep on a lossy bus: the main job's wall time lossless and at a loss rate, and whether a fault seed gives
one run (issue 25 point 1).

    .venv/bin/python tools/bench_lossy.py [EXPERIMENT.yaml] [--epochs E] [--drop 0.02] [--seeds 1 2]
                                          [--runs N] [--set KEY=VALUE ...]

Runs `confsm run` embedded in lockstep, each a fresh process (start-up included): `--runs` times on the robot's
own bus (lossless), then `--runs` times per fault seed with the robot bus `faulty` wrapping it
(`apply_to: send`, every frame either side sends lost at `--drop`: the cards' broadcasts and replies, the host's
commands and queries). Prints each run's wall seconds and the sha256 of its stored samples
(`confsm.run.store.comparable_rows`), then the median lossy / lossless ratio and whether each seed stored the
same samples every time. Timings depend on what else the machine runs: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confsm.compose import resolve_robot  # noqa: E402
from confsm.config import load_experiment  # noqa: E402
from confsm.run.folder import STORE  # noqa: E402
from confsm.run.store import comparable_rows  # noqa: E402


def run(exp: Path, out: Path, sets: list[str]) -> tuple[float, str, int]:
    """One `confsm run` process: (wall s, sha256 prefix of its samples, sample count)."""
    env = {**os.environ, "MUJOCO_GL": "egl"}
    argv = [sys.executable, "-m", "confsm.cli", "run", str(exp), "--out", str(out), *[f"--set={s}" for s in sets]]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:]
        raise SystemExit(f"bench_lossy: {' '.join(argv[2:])} exited {proc.returncode}: {' '.join(tail)}")
    rows = comparable_rows(out / STORE)
    return wall, hashlib.sha256(repr(rows).encode()).hexdigest()[:16], len(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", nargs="?", default=str(ROOT / "configs/experiments/james_active.yaml"))
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--drop", type=float, default=0.02)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--runs", type=int, default=2, help="runs per configuration (the same seed each time)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    exp = Path(args.experiment).resolve()
    wrapped = dict(resolve_robot(load_experiment(exp), exp, [], embedded=True).can.bus)  # the robot's own bus
    sets = [f"epochs={args.epochs}", "robot.sim.sync=lockstep", *args.set]
    walls: dict[str, list[float]] = {}
    hashes: dict[str, set[str]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_lossy-") as tmp:
        configs = [("lossless", sets)]
        for seed in args.seeds:
            faulty = (
                f"robot.can.bus={{interface: faulty, wrapped: {wrapped}, drop: {args.drop}, "
                f"apply_to: send, seed: {seed}}}"
            )
            configs.append((f"{args.drop:.0%} loss, seed {seed}", [*sets, faulty]))
        for i in range(args.runs):
            for name, run_sets in configs:
                wall, digest, n = run(exp, Path(tmp) / f"{len(walls.get(name, []))}-{name.replace(' ', '_')}", run_sets)
                walls.setdefault(name, []).append(wall)
                hashes.setdefault(name, set()).add(digest)
                print(f"run {i + 1}: {name:>20}: {wall:6.1f} s, {n} samples, sha256 {digest}", flush=True)
    base = statistics.median(walls["lossless"])
    print(f"\nlossless: median {base:.1f} s over {len(walls['lossless'])} runs")
    for name, w in walls.items():
        if name == "lossless":
            continue
        same = "same samples every run" if len(hashes[name]) == 1 else f"{len(hashes[name])} different sample sets"
        print(f"{name}: median {statistics.median(w):.1f} s = {statistics.median(w) / base:.2f}x lossless; {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
