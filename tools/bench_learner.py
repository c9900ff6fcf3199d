"""Benchmark of the learner core: MLP iteration cost and paper-sized runs on the planar arm.

    .venv/bin/python tools/bench_learner.py [--out DIR] [--arms active passive ...] [--mlp-only]

Prints microseconds per training iteration (Phi and Psi together, 600 samples, batch 16) of the
numba kernel and of the torch loop it replaced (kept in tests/test_mlp.py), best and median of 5,
and the kernel's JIT compile time on a cold numba cache (a fresh process) apart from its first call
here; then, for each arm, the wall time of E=20, K=30, L=10,000 on the numpy planar arm, its
learning share, the final control/prediction confidence and coverage; writes each run folder and
an active-vs-passive comparison (Fig. 5) under DIR. Timings depend on what else the machine runs.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confsm.config import load_experiment  # noqa: E402
from confsm.core.mlp import MLPBank  # noqa: E402
from confsm.envs.planar import make_planar_envs  # noqa: E402
from confsm.run.experiment import run_experiment  # noqa: E402
from confsm.run.figures import write_comparison  # noqa: E402
from tests.test_mlp import torch_fit  # noqa: E402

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


def _bench_data(rng: np.random.Generator) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """600 normalised samples for a 2-D state and command: Phi (s, u) -> ds and Psi (s, ds) -> u."""
    s, u, ds = (torch.from_numpy(rng.uniform(-1, 1, (600, 2)).astype(np.float32)) for _ in range(3))
    return [torch.cat([s, u], 1), torch.cat([s, ds], 1)], [ds, u]


def _first_fit_s() -> float:
    """Seconds of a first one-iteration fit in this process: numba compiles, or loads its cache."""
    xs, ts = _bench_data(np.random.default_rng(0))
    t = time.perf_counter()
    MLPBank([4, 4], [2, 2]).fit(xs, ts, 1, 16, 0.05, np.random.default_rng(0))
    return time.perf_counter() - t


def cold_compile_s() -> float:
    """JIT compile time of the kernel: a first fit in a fresh process with an empty numba cache."""
    with tempfile.TemporaryDirectory() as cache:
        code = "from tools.bench_learner import _first_fit_s; print(_first_fit_s())"
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        out = subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True
        )
    return float(out.stdout.split()[-1])


def bench_mlp(repeats: int = 5) -> dict[str, list[float]]:
    """Microseconds per iteration of the numba kernel and of the old torch loop, interleaved on the same data."""
    torch.set_num_threads(1)
    xs, ts = _bench_data(np.random.default_rng(0))
    bank = MLPBank([4, 4], [2, 2], seed=0)
    w1, w2 = bank.w1.data.clone(), bank.w2.data.clone()
    rng = np.random.default_rng(1)
    torch_fit(w1, w2, 1.0, xs, ts, 200, 16, 0.05, rng)  # warm up
    us: dict[str, list[float]] = {"torch loop (before)": [], "numba kernel (now)": []}
    for _ in range(repeats):
        for name, iterations in (("torch loop (before)", 2000), ("numba kernel (now)", 10000)):
            t = time.perf_counter()
            if name.startswith("torch"):
                torch_fit(w1, w2, 1.0, xs, ts, iterations, 16, 0.05, rng)
            else:
                bank.fit(xs, ts, iterations, 16, 0.05, rng)
            us[name].append((time.perf_counter() - t) / iterations * 1e6)
    return us


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the runs (default: a temporary one)")
    ap.add_argument("--arms", nargs="+", default=["active", "passive"], choices=sorted(ARMS))
    ap.add_argument("--mlp-only", action="store_true", help="only the MLP iteration cost")
    args = ap.parse_args()
    cold = cold_compile_s()
    first = _first_fit_s()
    print("MLP, us per iteration (Phi and Psi together, 600 samples, batch 16), best / median of 5:")
    us = bench_mlp()
    for name, v in us.items():
        print(f"  {name:20s} {min(v):6.1f} / {np.median(v):6.1f}")
    ratio = min(us["torch loop (before)"]) / min(us["numba kernel (now)"])
    print(f"  numba is {ratio:.1f}x faster; JIT compile {cold:.1f} s on a cold cache, once per machine and network")
    print(f"  shape (cache=True), not in the figures above; a first call here took {first:.2f} s")
    if args.mlp_only:
        return
    out = args.out or Path(tempfile.mkdtemp(prefix="confsm-bench-"))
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
            f"grid confidence coverage {last['confidence_coverage']:.2f}, "
            f"grid coverage {last['visited_coverage']:.2f}, "
            f"S-space per epoch {s_space}"
        )
        runs[arm] = run
    if "active" in runs and "passive" in runs:
        figs = write_comparison({"active": runs["active"], "passive": runs["passive"]}, out / "comparison")
        print("figures:", ", ".join(str(f) for f in figs))
    print("runs in", out)


if __name__ == "__main__":
    main()
