"""Print a comparison's table for docs/results.md: a metric per arm at several sample counts (mean ± sd over
seeds) with the exact paired sign-flip p against the reference arm, then the samples each arm needs to reach
the reference's final mean, and coverage and prediction error at the last count.

    python tools/results_table.py runs/compare_james_rest james_passive 60,120,180,240,300,420,600
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from confsm.evaluation.stats import samples_to_threshold, sign_flip_test
from confsm.run.folder import read_metrics


def load(root: Path, task: str, key: str) -> dict[str, dict[int, dict[int, dict]]]:
    """{arm: {seed: {samples: the task's metrics at that count}}} for the runs that reached the last epoch."""
    data: dict[str, dict[int, dict[int, dict]]] = {}
    for arm_dir in sorted((root / "runs").iterdir()):
        for seed_dir in sorted(arm_dir.glob("seed_*")):
            lines = read_metrics(seed_dir, missing_ok=True)
            by_n = {int(m["tasks"][task]["samples"]): m["tasks"][task] for m in lines if task in m["tasks"]}
            by_n = {n: t for n, t in by_n.items() if t.get(key) is not None}
            if by_n:
                data.setdefault(arm_dir.name, {})[int(seed_dir.name.split("_")[1])] = by_n
    last = max(max(c) for seeds in data.values() for c in seeds.values())
    return {a: {s: c for s, c in seeds.items() if last in c} for a, seeds in data.items()}


def _n(v: float | None) -> str:
    return "never" if v is None else f"{v:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path, help="the comparison folder (`confsm compare --out`)")
    ap.add_argument("reference", help="the reference arm (a folder under runs/)")
    ap.add_argument("counts", help="comma-separated sample counts, the last the final one")
    ap.add_argument("--task", default="reach")
    ap.add_argument("--metric", default="heldout_reach_error")
    ap.add_argument("--digits", type=int, default=2, help="decimals of the means and sds")
    ap.add_argument(
        "--best-of", help="comma-separated arms: add a row `best_baseline`, their best value per seed and count"
    )
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    key, data = args.metric, load(args.root, args.task, args.metric)
    if args.best_of:
        arms = args.best_of.split(",")
        seeds = set.intersection(*(set(data[a]) for a in arms))
        data["best_baseline"] = {
            s: {n: {key: min(data[a][s][n][key] for a in arms)} for n in counts} for s in sorted(seeds)
        }
    ref = data[args.reference]
    pooled = set(args.best_of.split(",")) if args.reference == "best_baseline" else set()  # not tested against it
    print("| arm | " + " | ".join(map(str, counts)) + " | seeds |")
    print("|---|" + "---|" * (len(counts) + 1))
    for arm, seeds in data.items():
        cells = []
        for n in counts:
            v = np.array([c[n][key] for c in seeds.values() if n in c])
            cell = f"{v.mean():.{args.digits}f} ± {v.std(ddof=1):.{args.digits}f}"
            if arm != args.reference and arm not in pooled:
                d = [ref[s][n][key] - c[n][key] for s, c in seeds.items() if s in ref and n in c and n in ref[s]]
                cell += f" (p {sign_flip_test(d)['p_two_sided']:.3g}, {sum(x > 0 for x in d)}/{len(d)})"
            cells.append(cell)
        print(f"| {arm} | " + " | ".join(cells) + f" | {len(seeds)} |")
    final = float(np.mean([c[counts[-1]][key] for c in ref.values()]))
    xs = sorted(next(iter(ref.values())))
    data = {a: seeds for a, seeds in data.items() if a != "best_baseline"}  # a row, no curve
    print(f"\nreference {args.reference}: final mean {key} {final:.3f}")
    for arm, seeds in data.items():
        mean = samples_to_threshold(xs, [np.mean([c[x][key] for c in seeds.values()]) for x in xs], final)
        median = samples_to_threshold(xs, [np.median([c[x][key] for c in seeds.values()]) for x in xs], final)
        per = [samples_to_threshold(xs, [c[x][key] for x in xs], final) for _, c in sorted(seeds.items())]
        print(
            f"{arm}: samples to it, mean curve {_n(mean)}, median curve {_n(median)}, per seed "
            f"{[None if p is None else round(p) for p in per]}"
        )
        for k in ("heldout_coverage", "heldout_prediction_error", "s_space_share"):
            v = [c[counts[-1]].get(k) for c in seeds.values()]
            v = [x for x in v if x is not None]
            if v:
                print(f"    {k} at {counts[-1]}: {np.mean(v):.2f} ± {np.std(v, ddof=1):.2f}")


if __name__ == "__main__":
    main()
