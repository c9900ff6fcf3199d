"""`confsm compare EXPERIMENT.yaml --arms passive,literal,... --seeds N --out DIR`: arms x seeds, then the evidence.

An arm is a named variant of the experiment: a set of exploration overrides applied to every task
(`ARMS`), or another experiment file. Each arm x seed is a separate process,
`python -m confsm.cli run EXPERIMENT --out DIR/runs/<arm>/seed_<N> --set seed=N --set ...`, run `jobs`
at a time (default 2: both cores; `confsm/evaluation/runners.py`), or on a Dask distributed cluster
(`--scheduler ADDRESS`: each run a task, its folder under `--out` on a path every worker shares;
docs/deployment.md); a finished run is kept, a partial one resumed.
Arms that share a seed share the network initialisation and the environment's seed, so seeds pair the arms.

Then, per task, into DIR:
- `curves_<task>_<metric>.png`: learning curves, mean and spread (min-max band and +-1 sd) over
  seeds against the number of samples (exploration steps), for each held-out metric;
- samples to threshold: the samples each arm's mean curve needs to reach the reference arm's
  (passive's) final mean reaching error, linearly interpolated between evaluations, and the
  ratio reference / arm; also per seed, and the same on the median curves (one bad seed can
  drag a mean curve);
- a paired test at a fixed budget (the last epoch, or `--budget-epoch`): over seeds, the
  difference reference - arm of the final reaching error (and prediction error, coverage),
  with an exact sign-flip permutation test on the differences and on their signed ranks (the
  exact Wilcoxon signed-rank test; `confsm/evaluation/stats.py`); all 2^n sign patterns, so with n seeds the
  smallest two-sided p is 2 / 2^n: 0.0625 for 5 seeds;
- `compare.md` and `compare.json`, and a side-by-side report of each arm's first seed (`report/`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from confsm.compose import split_overrides
from confsm.core.state_space import state_unit
from confsm.evaluation.runners import CliRunner, InProcessRunner, Runner, RunSpec, open_executor, run_one
from confsm.evaluation.stats import aggregate, curve, samples_to_threshold, sign_flip_test
from confsm.run.folder import CONFIG, read_config, read_metrics
from drivers.config import ConfigError

# Exploration overrides per arm (applied to every task). `literal` is the paper's James rule as
# written; the least-confident arms are what its next sentence describes, without and with the
# three fixes measured on the prototype (SPEC.md), together and one at a time.
_OFF = {"score_only_u_space": False, "skip_clipped": False, "give_up_after_clipped": 0}
_LEAST = {"mode": "active", "goal": "least_confident_neighbour"}
ARMS: dict[str, dict[str, Any]] = {
    "passive": {"mode": "passive"},
    "random": {"mode": "passive"},
    "active": {"mode": "active"},
    "literal": {"mode": "active", "goal": "most_confident_neighbour", **_OFF},
    "least_confident": {**_LEAST, **_OFF},
    "least_confident_fixed": {**_LEAST, "score_only_u_space": True, "skip_clipped": True, "give_up_after_clipped": 2},
    "least_confident_u_only": {**_LEAST, **_OFF, "score_only_u_space": True},
    "least_confident_skip_clipped": {**_LEAST, **_OFF, "skip_clipped": True},
    "least_confident_give_up": {**_LEAST, **_OFF, "give_up_after_clipped": 2},
    # Beyond the paper (issue #16): the nearest-neighbour baselines of confsm/core/baselines.py (they need the
    # task's joint_low/joint_high and an environment that reports postures: the arm7_*.yaml experiments).
    "motor_babbling": {"mode": "motor_babbling"},
    "goal_babbling": {"mode": "goal_babbling"},
    "lp_goal_babbling": {"mode": "lp_goal_babbling"},
}

# (key, title, lower is better)
METRICS = [
    ("heldout_reach_error", "held-out reaching error", True),
    ("workspace_reach_error", "workspace reaching error", True),
    ("workspace_reach_error_noise_free", "workspace reaching error, observed without noise", True),
    ("heldout_reach_success", "reaching success rate", False),
    ("heldout_prediction_error", "held-out prediction error", True),
    ("heldout_coverage", "reachable coverage", False),
    ("heldout_confidence_coverage", "reachable confidence coverage", False),
    ("control_confidence", "mean control confidence", False),
    ("s_space_share", "S-space share of the epoch", False),
]
TESTED = [
    "heldout_reach_error",
    "workspace_reach_error",
    "workspace_reach_error_noise_free",
    "heldout_prediction_error",
    "heldout_coverage",
]


def primary_metric(curves: dict[str, Any], ref: str) -> str:
    """The reaching error the thresholds are taken on: the workspace one where the reference measured it."""
    return "workspace_reach_error" if curves["workspace_reach_error"].get(ref) else "heldout_reach_error"


@dataclass
class Arm:
    """A named variant: `experiment` with `overrides` (`--set` items)."""

    name: str
    experiment: Path
    overrides: list[str] = field(default_factory=list)


def parse_arms(spec: str, experiment: str | Path) -> list[Arm]:
    """`passive,literal,configs/experiments/james_least_confident.yaml`: names from `ARMS` apply their
    overrides to every task of `experiment`; a path to a YAML file is an arm of its own (named by its stem)."""
    from confsm.config import load_experiment

    experiment = Path(experiment)
    tasks = list(load_experiment(experiment).tasks)
    arms = []
    for item in (x.strip() for x in spec.split(",") if x.strip()):
        if item in ARMS:
            sets = [f"tasks.{t}.exploration.{k}={json.dumps(v)}" for t in tasks for k, v in ARMS[item].items()]
            arms.append(Arm(item, experiment, sets))
        elif item.endswith((".yaml", ".yml")):
            load_experiment(item)  # a missing or broken file: a ConfigError naming it, before any run starts
            arms.append(Arm(Path(item).stem, Path(item)))
        else:
            raise ConfigError("", "--arms", f"arm names {sorted(ARMS)} or experiment YAML files", item)
    if len({a.name for a in arms}) < len(arms):
        raise ValueError(f"arms named twice in {spec!r}")
    return arms


def compare(
    experiment: str | Path,
    arms: Sequence[Arm],
    seeds: Sequence[int],
    out: str | Path,
    runner: Runner | None = None,
    jobs: int = 2,
    extra: Sequence[str] = (),
    reference: str | None = None,
    budget_epoch: int | None = None,
    progress: Callable[[str], None] = print,
    retries: int = 1,
    scheduler: Any = None,
) -> dict[str, Any]:
    """Run (or keep) every arm x seed, then write the curves, samples-to-threshold, tests and compare.md.

    `scheduler`: None, the runner's pool of `jobs`; else a Dask scheduler address, a `distributed.Client`
    or any `concurrent.futures.Executor` (`confsm.evaluation.runners.open_executor`)."""
    from confsm.config import load_experiment
    from confsm.evaluation.heldout import heldout_path, needs_heldout

    runner = runner or CliRunner()
    out = Path(out)
    if scheduler is not None:  # workers elsewhere: paths that mean the same on every host (a shared --out)
        out = out.resolve()
        arms = [Arm(a.name, Path(a.experiment).resolve(), a.overrides) for a in arms]
    out.mkdir(parents=True, exist_ok=True)
    extra = list(extra)
    names = [a.name for a in arms]
    ref = reference or next((n for n in ("passive", "random") if n in names), names[0])
    if ref not in names:
        raise ValueError(f"reference arm {ref!r} is not among the arms {names}")
    # The curves compared are the runs' own evaluations (`every`, the same for every arm): no twin beside each run
    # (`evaluation.beside` adds points, not speed, to a comparison's throughput), unless `--set` asks for one.
    alone = {a.name: [f"tasks.{t}.evaluation.beside=0" for t in load_experiment(a.experiment).tasks] for a in arms}
    specs = [
        RunSpec(
            a.name,
            s,
            a.experiment,
            [*alone[a.name], *a.overrides, *extra],
            out / "runs" / a.name / f"seed_{s}",
            out / "logs" / f"{a.name}_seed_{s}.log",
        )  # fmt: skip
        for a in arms
        for s in seeds
    ]
    # Held-out sets first, once per file (every arm of one robot shares them).
    for exp in dict.fromkeys(a.experiment for a in arms):
        cfg = load_experiment(exp, split_overrides(extra)[0])
        missing = [t for t, tc in cfg.tasks.items() if needs_heldout(tc) and not heldout_path(cfg, exp, t).exists()]
        if missing:
            progress(f"building the held-out sets of {exp} ({', '.join(missing)})")
            runner.heldout(exp, extra, out / "logs" / f"heldout_{Path(exp).stem}.log")
    where = f"{jobs} at a time" if scheduler is None else f"on {scheduler}"
    progress(f"{len(specs)} runs ({len(arms)} arms x {len(seeds)} seeds), {where}")
    outcome = {}
    with open_executor(runner, jobs, scheduler) as pool:
        futures = []
        try:  # from the first submit: a signal while they are submitted stops the runs already started too
            for s in specs:
                futures.append(pool.submit(run_one, runner, s, retries))
            for f in as_completed(futures):
                arm, seed, what = f.result()
                outcome[(arm, seed)] = what
                progress(f"{arm} seed {seed}: {what}")
        except BaseException:  # interrupted: no new runs, and none left running
            for f in futures:
                f.cancel()
            runner.stop()
            raise
    failed = {k: v for k, v in outcome.items() if v.startswith("failed")}
    done = [s for s in specs if (s.arm, s.seed) not in failed]
    if not any(s.arm == ref for s in done):
        raise RuntimeError(f"every run of the reference arm {ref} failed: {failed}")
    results = analyse(done, ref, budget_epoch)
    results["failed"] = [
        {"arm": a, "seed": s, "error": e.removeprefix("failed: ")} for (a, s), e in sorted(failed.items())
    ]
    write_outputs(results, done, out)
    return results


def analyse(specs: Sequence[RunSpec], ref: str, budget_epoch: int | None = None) -> dict[str, Any]:
    """Curves, samples to the reference's final reaching error, and paired tests, per task."""
    by_arm: dict[str, dict[int, list[dict]]] = {}
    for s in specs:
        by_arm.setdefault(s.arm, {})[s.seed] = read_metrics(s.out)
    # in order of appearance: a later stage's task joins the metrics lines at its stage
    tasks = list(dict.fromkeys(t for lines in by_arm[ref].values() for m in lines for t in m["tasks"]))
    res: dict[str, Any] = {"reference": ref, "arms": list(by_arm), "tasks": {}}
    for task in tasks:
        curves = {k: {a: aggregate(runs, task, k) for a, runs in by_arm.items()} for k, _, _ in METRICS}
        primary = primary_metric(curves, ref)
        r = curves[primary].get(ref)
        tr: dict[str, Any] = {"curves": curves, "primary": primary, "unit": _unit(specs, ref, task)}
        if r is not None and r["mean"][-1] is not None:
            # On the mean curves (as asked), and on the median curves: one bad seed can drag a mean.
            for stat in ("mean", "median"):
                threshold = r[stat][-1]
                need = {}
                for a, c in curves[primary].items():
                    if c is None:
                        continue
                    need[a] = {
                        "curve": samples_to_threshold(c["samples"], c[stat], threshold),
                        "per_seed": [samples_to_threshold(c["samples"], row, threshold) for row in c["per_seed"]],
                    }
                n_ref = need[ref]["curve"]
                for v in need.values():
                    v["ratio_reference_over_arm"] = n_ref / v["curve"] if n_ref and v["curve"] else None
                tr[f"threshold_{stat}"] = threshold
                tr[f"samples_to_threshold_{stat}"] = need
        tests: dict[str, Any] = {}
        for key in TESTED:
            ref_runs = by_arm[ref]
            for a, runs in by_arm.items():
                if a == ref:
                    continue
                paired = {seed: (curve(ref_runs[seed], task, key), curve(runs[seed], task, key))
                          for seed in sorted(set(ref_runs) & set(runs))}  # fmt: skip
                # The budget: the last epoch (up to `budget_epoch`) any pair measured; every pair is
                # taken there, and a seed without both values there (a diverged network) is left out.
                measured = [e for cr, ca in paired.values() for e in set(cr) & set(ca)]
                measured = [e for e in measured if budget_epoch is None or e <= budget_epoch]
                if not measured:
                    continue
                e = max(measured)
                pairs = [(seed, e, cr[e][0], cr[e][1], ca[e][1]) for seed, (cr, ca) in paired.items()
                         if e in cr and e in ca]  # fmt: skip
                missing = [seed for seed in paired if all(p[0] != seed for p in pairs)]
                if not pairs:
                    continue
                lower = next(lb for k, _, lb in METRICS if k == key)
                # d > 0 means the arm did better than the reference.
                d = [(r_ - a_) if lower else (a_ - r_) for _, _, _, r_, a_ in pairs]
                t = sign_flip_test(d)
                t["p_two_sided_signed_rank"] = sign_flip_test(d, ranks=True)["p_two_sided"]
                t.update(
                    budget_epoch=pairs[0][1],
                    budget_samples=pairs[0][2],
                    reference_mean=float(np.mean([p[3] for p in pairs])),
                    arm_mean=float(np.mean([p[4] for p in pairs])),
                    seeds=[p[0] for p in pairs],
                    seeds_left_out=missing,
                )
                tests.setdefault(key, {})[a] = t
        tr["tests"] = tests
        res["tasks"][task] = tr
    return res


def _unit(specs: Sequence[RunSpec], ref: str, task: str) -> str | None:
    """The unit of the task's errors, from the reference's first run folder (None: it has no config.yaml)."""
    run = next(s.out for s in specs if s.arm == ref)
    return state_unit(read_config(run), task) if (Path(run) / CONFIG).exists() else None


def _plot_curves(res: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for task, tr in res["tasks"].items():
        for key, title, lower in METRICS:
            cs = {a: c for a, c in tr["curves"][key].items() if c is not None}
            if not cs:
                continue
            fig, ax = plt.subplots(figsize=(5.2, 3.4))
            for a, c in cs.items():
                x, m, sd, lo, hi = (np.array(c[k], float) for k in ("samples", "mean", "sd", "min", "max"))
                (line,) = ax.plot(x, m, "-o", ms=3, label=f"{a} (n={max(c['n'])})")
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.12, lw=0)
                ax.fill_between(x, m - sd, m + sd, color=line.get_color(), alpha=0.22, lw=0)
            if key == tr.get("primary", "heldout_reach_error") and "threshold_mean" in tr:
                ax.axhline(tr["threshold_mean"], color="k", ls=":", lw=1, label=f"{res['reference']} final mean")
            if lower:
                ax.set_yscale("log")
            ax.set_xlabel("samples (exploration steps)")
            ax.set_ylabel((tr["unit"] or "error") if key.endswith("_error") else "0 to 1")
            ax.set_title(f"{task}: {title}\nmean over seeds, bands: +-1 sd and min-max", fontsize=9)
            ax.legend(fontsize=7)
            fig.tight_layout()
            p = out / f"curves_{task}_{key}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
    return paths


def _f(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.{digits}g}"


def write_outputs(res: dict[str, Any], specs: Sequence[RunSpec], out: Path) -> None:
    from confsm.evaluation.report import write_report

    figs = _plot_curves(res, out)
    first = {}
    for s in specs:
        first.setdefault(s.arm, s.out)
    report = write_report(list(first.values()), out / "report", list(first))
    ref = res["reference"]
    seeds = sorted({s.seed for s in specs})
    md = [
        "# confsm compare",
        "",
        f"Arms: {', '.join(res['arms'])}; seeds {seeds}; reference arm `{ref}`.",
        "",
        "| arm | experiment | overrides |",
        "|---|---|---|",
    ]
    for a in res["arms"]:
        s = next(x for x in specs if x.arm == a)
        md.append(f"| {a} | `{s.experiment}` | {' '.join(f'`{o}`' for o in s.overrides) or '–'} |")
    for task, tr in res["tasks"].items():
        md += [
            "",
            f"## Task `{task}`",
            "",
            "Final epoch, mean ± sd over seeds (n: seeds with a value, if not all):",
            "",
        ]
        md += ["| arm | " + " | ".join(t for k, t, _ in METRICS) + " |", "|---|" + "---|" * len(METRICS)]
        for a in res["arms"]:
            cells = []
            for k, _, _ in METRICS:
                c = tr["curves"][k].get(a)
                if c is None:
                    cells.append("–")
                    continue
                n, total = c["n"][-1], len(c["per_seed"])
                cells.append(f"{_f(c['mean'][-1])} ± {_f(c['sd'][-1], 2)}" + (f" (n={n})" if n < total else ""))
            md.append(f"| {a} | " + " | ".join(cells) + " |")
        for stat in ("mean", "median"):
            if f"threshold_{stat}" not in tr:
                continue
            md += [
                "",
                f"Samples to reach `{ref}`'s final {stat} reaching error ({_f(tr[f'threshold_{stat}'])}), on the "
                f"{stat} curve over seeds (interpolated between evaluations) and per seed (– = not reached):",
                "",
                f"| arm | samples ({stat} curve) | ratio {ref} / arm | per seed |",
                "|---|---|---|---|",
            ]
            for a, v in tr[f"samples_to_threshold_{stat}"].items():
                per = ", ".join(_f(x, 4) for x in v["per_seed"])
                md.append(f"| {a} | {_f(v['curve'], 4)} | {_f(v['ratio_reference_over_arm'])} | {per} |")
        if tr["tests"]:
            md += [
                "",
                f"Paired sign-flip test at a fixed budget, difference {ref} - arm per seed (positive: the arm "
                "is better; for coverage arm - reference):",
                "",
                f"| metric | arm | budget (epoch, samples) | {ref} mean | arm mean | mean difference | "
                "p two-sided | p one-sided (arm better) | p two-sided, signed ranks | n | smallest p possible | "
                "seeds left out |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|",
            ]
            for key, per_arm in tr["tests"].items():
                for a, t in per_arm.items():
                    md.append(
                        f"| {key} | {a} | {t['budget_epoch']}, {t['budget_samples']:.0f} | {_f(t['reference_mean'])} | "
                        f"{_f(t['arm_mean'])} | {_f(t['mean'])} | {_f(t['p_two_sided'])} | {_f(t['p_greater'])} | "
                        f"{_f(t['p_two_sided_signed_rank'])} | {t['n']} | {_f(t['p_min'])} | "
                        f"{', '.join(map(str, t['seeds_left_out'])) or '–'} |"
                    )
        md += ["", "Learning curves:", ""]
        md += [f"![{p.stem}]({p.name})" for p in figs if p.name.startswith(f"curves_{task}_")]
    if res.get("failed"):
        md += ["", "## Failed runs (left out above; `confsm compare` again resumes them)", ""]
        md += [f"- {f['arm']} seed {f['seed']}: {f['error']}" for f in res["failed"]]
    md += ["", f"Side-by-side report of each arm's first seed: [{report.relative_to(out)}]({report.relative_to(out)})"]
    (out / "compare.md").write_text("\n".join(md) + "\n")
    (out / "compare.json").write_text(json.dumps(res, indent=1))


# --- command line -----------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", help="experiment YAML the named arms modify")
    p.add_argument(
        "--arms",
        default="passive,literal,least_confident_fixed",
        help=f"comma-separated arms: names ({', '.join(ARMS)}) or experiment YAML files",
    )
    p.add_argument("--seeds", type=int, default=5, help="number of seeds per arm (default 5)")
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed + seeds - 1")
    p.add_argument("--out", required=True, help="comparison folder (runs/, logs/, compare.md, compare.json)")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask distributed cluster (tcp://HOST:8786; pip install 'confsm[cluster]'); "
        "--out must be a path every worker shares",
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every arm")
    p.add_argument("--reference", help="arm whose final reaching error is the threshold (default passive/random)")
    p.add_argument("--budget-epoch", type=int, help="epoch of the paired test (default: the last)")
    p.add_argument("--timeout", type=float, help="wall seconds per run before it is killed")
    p.add_argument("--retries", type=int, default=1, help="resumes of a failed run before it counts as failed")
    p.add_argument(
        "--in-process", action="store_true", help="planar experiments only: run without the confsm CLI (development)"
    )


def run(args: argparse.Namespace) -> int:
    arms = parse_arms(args.arms, args.experiment)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    runner = InProcessRunner() if args.in_process else CliRunner(args.timeout)
    res = compare(
        args.experiment,
        arms,
        seeds,
        args.out,
        runner,
        args.jobs,
        args.set,
        args.reference,
        args.budget_epoch,
        retries=args.retries,
        scheduler=args.scheduler,
    )
    print(f"confsm compare: {Path(args.out) / 'compare.md'}", flush=True)
    for task, tr in res["tasks"].items():
        for a, v in tr.get("samples_to_threshold_mean", {}).items():
            med = tr["samples_to_threshold_median"][a]
            print(
                f"  {task} {a}: samples to {res['reference']}'s final error "
                f"(mean) {_f(v['curve'], 4)}, ratio {_f(v['ratio_reference_over_arm'])}; "
                f"(median) {_f(med['curve'], 4)}, ratio {_f(med['ratio_reference_over_arm'])}"
            )
    for f in res["failed"]:
        print(f"  FAILED {f['arm']} seed {f['seed']}: {f['error']}", file=sys.stderr)
    return 1 if res["failed"] else 0
