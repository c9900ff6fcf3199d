"""Benchmark of the learner core: MLP iteration cost and paper-sized runs on the planar arm.

    .venv/bin/python tools/bench_learner.py [--out DIR] [--arms active passive ...]

Prints microseconds per training iteration (Phi and Psi together, 600 samples, batch 16) and,
for each arm, the wall time of E=20, K=30, L=10,000 on the numpy planar arm, its learning share,
the final control/prediction confidence and coverage; writes each run folder and an
active-vs-passive comparison (Fig. 5) under DIR. Timings depend on what else the machine runs.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from confsm.config import NetworkConfig, load_experiment
from confsm.experiment import run_experiment
from confsm.figures import write_comparison
from confsm.mlp import SensorimotorModels
from confsm.planar import make_planar_envs

ROOT = Path(__file__).resolve().parents[1]
ARMS = {
    "active": [],
    "passive": ["tasks.reach.exploration.mode=passive"],
    "least": ["tasks.reach.exploration.goal=least_confident_neighbour"],
    "least_fixed": [
        "tasks.reach.exploration.goal=least_confident_neighbour",
        "tasks.reach.exploration.score_only_u_space=true",
        "tasks.reach.exploration.skip_clipped=true",
        "tasks.reach.exploration.give_up_after_clipped=2",
    ],
}


def bench_mlp(iterations: int = 10000) -> float:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    s, u = rng.uniform([0, 0], [320, 240], (600, 2)), rng.uniform(-5, 5, (600, 2))
    m = SensorimotorModels([0, 0], [320, 240], [-5, -5], [5, 5], NetworkConfig(), seed=0)
    m.fit(s, u, u * 3, 200, rng)  # warm up
    t = time.perf_counter()
    m.fit(s, u, u * 3, iterations, rng)
    return (time.perf_counter() - t) / iterations * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the runs (default: a temporary one)")
    ap.add_argument("--arms", nargs="+", default=["active", "passive"], choices=sorted(ARMS))
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="confsm-bench-"))
    print(f"MLP: {bench_mlp():.1f} us per iteration (Phi and Psi together, batch 16)")
    runs = {}
    for arm in args.arms:
        run = out / arm
        shutil.rmtree(run, ignore_errors=True)
        cfg = load_experiment(ROOT / "configs/experiments/planar_active.yaml", ARMS[arm])
        t = time.perf_counter()
        metrics = run_experiment(cfg, make_planar_envs(cfg), run, progress=False)
        wall = time.perf_counter() - t
        last = metrics[-1]["tasks"]["reach"]
        learn = sum(m["learn_s"] for m in metrics)
        s_space = [m["tasks"]["reach"]["s_space_steps"] for m in metrics[1:]]
        us = np.mean([m["tasks"]["reach"]["us_per_iteration"] for m in metrics[1:]])
        print(
            f"{arm:12s} wall {wall:5.1f} s (learning {learn:4.1f} s, {us:.1f} us/it), "
            f"C control {last['control_confidence']:.3f} prediction {last['prediction_confidence']:.3f}, "
            f"coverage C>0.5 {last['confidence_coverage']:.2f}, visited {last['visited_coverage']:.2f}, "
            f"S-space per epoch {s_space}"
        )
        runs[arm] = run
    if "active" in runs and "passive" in runs:
        figs = write_comparison({"active": runs["active"], "passive": runs["passive"]}, out / "comparison")
        print("figures:", ", ".join(str(f) for f in figs))
    print("runs in", out)


if __name__ == "__main__":
    main()
