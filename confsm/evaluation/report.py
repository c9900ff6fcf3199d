"""`confsm report RUN_DIR [RUN_DIR ...]`: the paper's figures from run folders, and a report.md.

From each run's config, metrics.jsonl, sample store and held-out evaluations (`eval/`, written by
`confsm.evaluation.metrics.HeldOutEvaluator`):
- Fig. 5 left and right (`confsm.run.figures`: confidence maps at epochs 0, 5, 10, 15, 20 and S-space
  steps per epoch; with several runs side by side, e.g. the paper's prediction/active,
  control/active, prediction/passive, control/passive columns);
- Fig. 6 `fig6_prediction_<task>.png`: prediction trials at the last evaluation: the state, the
  real next state and Phi's prediction (blue cross), over the image (or the gaze angles);
- Fig. 7 `fig7_reaching_<task>.png`: the closed-loop reaching trials: start, path, target (blue cross);
- Fig. 9 `fig9_confidence_activeness.png`: per task and run, the global control confidence (eq. 12
  replayed from the stored errors) and the activeness rate (share of S-space steps over the last
  K steps) against the task's exploration steps (robot time would include the evaluations);
  for the iCub runs the paper's fixation/reaching x active/random panels;
- `heldout_<task>.png`: held-out reaching error, success, prediction error and reachable coverages per
  evaluation (`confsm.run.figures.heldout_figure`).
Legends name the arms (`--labels`, `confsm compare`'s arm names; the experiment names by default), a single
run's figures no run; metric names: `confsm.run.metric_names`. Multi-dimensional states are drawn as
2-D views: each camera of a marker state, or pairs of angles.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from confsm.core.state_space import default_tolerance, state_unit  # noqa: E402
from confsm.run import figures  # noqa: E402
from confsm.run.figures import save, write_comparison, write_run_figures  # noqa: E402
from confsm.run.folder import CONFIG, STORE, RunFolderError, eval_files, read_config, read_metrics  # noqa: E402
from confsm.run.metric_names import NAMES  # noqa: E402
from confsm.run.store import SampleStore  # noqa: E402


class Run:
    """One run folder, read back."""

    def __init__(self, path: str | Path, label: str | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RunFolderError(f"{self.path}: no such run folder")
        if not (self.path / CONFIG).is_file():
            raise RunFolderError(f"{self.path}: not a run folder (no {CONFIG})")
        self.cfg = read_config(self.path)
        self.metrics = read_metrics(self.path, missing_ok=True)
        self.label = label or self.cfg["name"]
        self.tasks = list(self.cfg["tasks"])

    def series(self, task: str, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(samples, values) over the epochs where `key` was measured."""
        return figures.metric_series(self.metrics, task, key)

    def last(self, task: str) -> dict:
        """The task's entry in the last metrics line that has it ({} before any)."""
        return next((m["tasks"][task] for m in reversed(self.metrics) if task in m["tasks"]), {})

    def last_eval(self, task: str, with_paths: bool = False) -> tuple[int, dict[str, np.ndarray]] | None:
        """The latest `eval/<task>_epoch_NNN.npz` (with reaching paths if asked), as (epoch, arrays)."""
        for epoch, f in reversed(eval_files(self.path, task)):
            with np.load(f) as z:
                if with_paths and "paths" not in z.files:
                    continue
                return epoch, {k: z[k] for k in z.files}
        return None

    def store_series(self, task: str) -> dict[str, np.ndarray]:
        """Per step of `task`: robot time, S-space flag, global control confidence after the step."""
        with SampleStore(self.path / STORE) as st:
            recs = st.records(task)
        t = self.cfg["tasks"][task]
        alpha, sigma = t["confidence"]["alpha"], t["confidence"]["sigma_u"]
        c, conf = 0.0, []
        for r in recs:  # eq. 11-12 on the scored steps, as GlobalConfidence did during the run
            if r.scored and r.e_u is not None:  # a step without an inverse error (a bootstrap step) leaves C
                c = (1 - alpha) * c + alpha * math.exp(-(r.e_u**2) / (2 * sigma**2))
            conf.append(c)
        return {
            "time": np.array([r.time for r in recs], float),
            "s_space": np.array([r.mode == "S" for r in recs], float),
            "confidence": np.array(conf, float),
            "cell_confidence": np.array([np.nan if r.c_control is None else r.c_control for r in recs], float),
        }

    def steps_per_epoch(self, task: str) -> int:
        k = self.cfg["tasks"][task].get("steps_per_epoch")
        return int(k if k is not None else self.cfg["steps_per_epoch"])


# --- views of a state -------------------------------------------------------------------------
def views(task_cfg: dict) -> list[tuple[int, int, str, list[float]]]:
    """2-D views of a state: (dim x, dim y, title, [x0, x1, y0, y1] limits), image y pointing down."""
    lo, hi = task_cfg["state_low"], task_cfg["state_high"]
    st = task_cfg["state"]
    if st["kind"] == "marker":
        return [
            (2 * i, 2 * i + 1, f"{cam} image (px)", [lo[2 * i], hi[2 * i], hi[2 * i + 1], lo[2 * i + 1]])
            for i, cam in enumerate(st["cameras"])
        ]
    names = st["joints"]
    pairs = [(0, 1)] if len(names) == 2 else [(0, 1), (0, 2)] if len(names) >= 3 else [(0, 0)]
    return [(a, b, f"{names[a]} / {names[b]} (deg)", [lo[a], hi[a], lo[b], hi[b]]) for a, b in pairs]


def _setup_view(ax: plt.Axes, view: tuple[int, int, str, list[float]]) -> None:
    _, _, title, lim = view
    ax.set_xlim(lim[0], lim[1])
    ax.set_ylim(lim[2], lim[3])
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal" if "image" in title else "auto")
    ax.tick_params(labelsize=7)


# --- figures ----------------------------------------------------------------------------------
def _save_trials(fig: Figure, axes: np.ndarray, title: str, path: Path) -> Path:
    """A trials figure (Fig. 6, 7) finished: the legend in its first view, the title, the file."""
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def fig_prediction(run: Run, task: str, path: Path, trials: int = 12) -> Path | None:
    """Fig. 6: held-out prediction trials: s (dot), real next state (circle), Phi's prediction (blue cross)."""
    ev = run.last_eval(task)
    if ev is None:
        return None
    epoch, z = ev
    vs = views(run.cfg["tasks"][task])
    s = z["pred_s"][:trials]
    real, pred = s + z["pred_ds"][:trials], s + z["pred_hat"][:trials]
    fig, axes = plt.subplots(1, len(vs), figsize=(max(5.6, 4.2 * len(vs)), 3.8), squeeze=False)
    for ax, v in zip(axes[0], vs, strict=True):
        a, b = v[0], v[1]
        for i in range(len(s)):
            ax.plot([s[i, a], real[i, a]], [s[i, b], real[i, b]], "-", color="0.5", lw=1)
            ax.plot([s[i, a], pred[i, a]], [s[i, b], pred[i, b]], ":", color="tab:blue", lw=1)
        ax.plot(s[:, a], s[:, b], "k.", ms=4, label="state s")
        ax.plot(real[:, a], real[:, b], "o", mfc="none", color="tab:green", ms=6, label="real next state")
        ax.plot(pred[:, a], pred[:, b], "x", color="tab:blue", ms=6, label="predicted s + Phi(s, u)")
        _setup_view(ax, v)
    err = np.linalg.norm(z["pred_hat"] - z["pred_ds"], axis=1)
    title = (
        f"{run.label}, {task}: prediction trials, epoch {epoch}\n"
        f"held-out mean error {err.mean():.2f} {state_unit(run.cfg, task)}"
    )
    return _save_trials(fig, axes, title, path)


def fig_reaching(run: Run, task: str, path: Path) -> Path | None:
    """Fig. 7: held-out reaching trials: start (dot), closed-loop path, end (square), target (blue cross)."""
    ev = run.last_eval(task, with_paths=True)
    if ev is None:
        return None
    epoch, z = ev
    vs = views(run.cfg["tasks"][task])
    rate = run.last(task).get("heldout_reach_success")
    unit = state_unit(run.cfg, task)
    fig, axes = plt.subplots(1, len(vs), figsize=(max(5.6, 4.2 * len(vs)), 3.8), squeeze=False)
    for ax, v in zip(axes[0], vs, strict=True):
        a, b = v[0], v[1]
        for i, p in enumerate(z["paths"]):
            p = p[~np.isnan(p).any(1)]
            if not len(p):
                continue
            colour = "tab:red" if z["lost"][i] else "tab:green" if z["final_error"][i] <= _tol(run, task) else "0.4"
            ax.plot(p[:, a], p[:, b], "-", color=colour, lw=1)
            ax.plot(p[0, a], p[0, b], ".", color=colour, ms=5)
            ax.plot(p[-1, a], p[-1, b], "s", mfc="none", color=colour, ms=4)
        ax.plot(z["targets"][:, a], z["targets"][:, b], "x", color="tab:blue", ms=7, label="target")
        _setup_view(ax, v)
    title = (
        f"{run.label}, {task}: reaching trials, epoch {epoch}\nmean final error {z['final_error'].mean():.2f} {unit}, "
        f"success {'–' if rate is None else f'{rate:.0%}'} (green: within {_tol(run, task):g} {unit}, red: state lost)"
    )
    return _save_trials(fig, axes, title, path)


def _tol(run: Run, task: str) -> float:
    t = run.cfg["tasks"][task]
    given = (t.get("evaluation") or {}).get("tolerance")
    return float(given) if given is not None else default_tolerance(t["state"]["kind"])


# Fig. 9's curves: (legend text, the name it is called by elsewhere)
FIG9_LABELS = {
    "confidence": f"{NAMES['control_confidence_global']} C (eq. 12)",
    "cell": "C of the visited cell",
    "rate": f"{NAMES['activeness']}: S-space share of the last K steps",
}


def confidence_activeness_figure(runs: Sequence[Run]) -> Figure:
    """Fig. 9: rows = tasks, columns = runs (titled by the arm when there are several); global control
    confidence and activeness rate per exploration step, both from 0 to 1.

    One legend for every panel, below them, as wide as the figure allows: it hides no curve and fits the figure.
    """
    tasks = list(dict.fromkeys(t for r in runs for t in r.tasks))
    fig, axes = plt.subplots(
        len(tasks),
        len(runs),
        figsize=(max(4.2 * len(runs), 5.0), 2.6 * len(tasks) + 0.9),
        squeeze=False,
        layout="constrained",
    )
    legend: dict[str, Artist] = {}
    for j, run in enumerate(runs):
        for i, task in enumerate(tasks):
            ax = axes[i, j]
            if task not in run.tasks:
                ax.axis("off")
                continue
            d = run.store_series(task)
            k = run.steps_per_epoch(task)
            if len(d["time"]):
                rate = np.convolve(d["s_space"], np.ones(k), "full")[: len(d["s_space"])] / np.minimum(
                    np.arange(1, len(d["s_space"]) + 1), k
                )
                step = np.arange(1, len(d["time"]) + 1)
                ax.plot(step, d["confidence"], color="tab:blue", label=FIG9_LABELS["confidence"])
                if run.cfg["tasks"][task]["confidence"]["kind"] == "map":
                    ax.plot(
                        step,
                        d["cell_confidence"],
                        ".",
                        color="tab:blue",
                        ms=1.5,
                        alpha=0.3,
                        label=FIG9_LABELS["cell"],
                    )
                ax.plot(step, rate, color="tab:orange", label=FIG9_LABELS["rate"])
            ax.set_ylim(0, 1.02)
            ax.set_title(f"{task}, {run.label} (K = {k})" if len(runs) > 1 else f"{task} (K = {k})", fontsize=9)
            ax.set_xlabel(f"exploration steps of {task}", fontsize=8)
            if j == 0 or tasks[i] not in runs[j - 1].tasks:
                ax.set_ylabel("confidence, activeness rate", fontsize=8)
            ax.tick_params(labelsize=7)
            handles, labels = ax.get_legend_handles_labels()
            legend.update(zip(labels, handles, strict=True))
    if legend:
        # one column per run fits (each label is at most a panel wide)
        where = {"loc": "outside lower center", "ncols": max(1, min(len(legend), len(runs)))}
        fig.legend(legend.values(), legend.keys(), **where, fontsize=7, markerscale=4)
    return fig


def fig_confidence_activeness(runs: Sequence[Run], path: Path) -> Path:
    return save(confidence_activeness_figure(runs), path)


def heldout_figure(runs: Sequence[Run], task: str) -> Figure | None:
    """Held-out metrics per evaluation against the samples, a line per run named by its label (the arm)."""
    have = [r for r in runs if task in r.tasks]
    if not have:
        return None
    several = len(have) > 1
    return figures.heldout_figure([(r.label if several else None, r.metrics, task) for r in have], have[0].cfg)


def fig_heldout(runs: Sequence[Run], task: str, path: Path) -> Path | None:
    fig = heldout_figure(runs, task)
    return None if fig is None else save(fig, path)


# --- report.md --------------------------------------------------------------------------------
def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.0%}" if pct else f"{v:.3g}"


def _parameters(run: Run) -> list[str]:
    c = run.cfg
    env = c["environment"] + (f" ({c['robot']})" if c["environment"] == "robot" else "")
    lines = [
        f"- **{run.label}** (`{run.path}`): `{c['name']}`, environment {env}, seed {c['seed']}, "
        f"E = {c['epochs']}, K = {c['steps_per_epoch']}, L = {c['iterations']}, dt = {c['dt']} s",
    ]
    for name, t in c["tasks"].items():
        st, ex, cf, net, mo = t["state"], t["exploration"], t["confidence"], t["network"], t["motor"]
        state = f"marker in {', '.join(st['cameras'])}" if st["kind"] == "marker" else f"{st['part']} {st['joints']}"
        fixes = [k for k in ("score_only_u_space", "skip_clipped") if ex.get(k)]
        if ex.get("give_up_after_clipped"):
            fixes.append(f"give_up_after_clipped={ex['give_up_after_clipped']}")
        lines.append(
            f"  - task `{name}`: u = {t['part']} {t['joints']}, s = {state}; exploration {ex['mode']}"
            + (f", goal {ex['goal']}" if ex["mode"] == "active" else "")
            + (f" ({', '.join(fixes)})" if fixes else "")
            + f"; confidence {cf['kind']} (grid {cf['grid']}, sigma_u {cf['sigma_u']}, sigma_s {cf['sigma_s']}, "
            f"alpha {cf['alpha']}); MLP nh {net['hidden']}, eta {net['eta']}, tau {net['tau']}; "
            f"Du [{mo['low']}, {mo['high']}], G {mo['gain']}"
            + (f"; interval {t['interval']} s" if t.get("interval") else "")
            + (f"; K {t['steps_per_epoch']}" if t.get("steps_per_epoch") else "")
            + (f"; learns after {t['after']} (waiting: {t.get('waiting', 'hold')})" if t.get("after") else "")
        )
    return lines


# the final table's metric columns: (key, as a percentage)
FINAL_COLUMNS = [
    ("s_space_share", True),
    ("s_space_share_run", True),
    ("heldout_reach_error", False),
    ("heldout_reach_success", True),
    ("heldout_prediction_error", False),
    ("heldout_coverage", True),
    ("heldout_confidence_coverage", True),
]


def _final_table(runs: Sequence[Run]) -> list[str]:
    rows = [
        "| run | task | epochs | samples | " + " | ".join(NAMES[k] for k, _ in FINAL_COLUMNS) + " | wall time (s) |",
        "|---|---|---|---|" + "---|" * len(FINAL_COLUMNS) + "---|",
    ]
    for run in runs:
        if not run.metrics:
            continue
        last = run.metrics[-1]
        for task in run.tasks:
            m = run.last(task)
            if not m:
                continue
            mine = [x["tasks"][task] for x in run.metrics if task in x["tasks"]]
            steps = sum(x["epoch_steps"] for x in mine)
            values = {
                **m,
                "s_space_share": m["s_space_steps"] / m["epoch_steps"] if m.get("epoch_steps") else None,
                "s_space_share_run": sum(x["s_space_steps"] for x in mine) / steps if steps else None,
            }
            cells = " | ".join(_fmt(values.get(k), pct) for k, pct in FINAL_COLUMNS)
            epoch = m.get("task_epoch", last["epoch"])
            rows.append(f"| {run.label} | {task} | {epoch} | {m['samples']} | {cells} | {last['wall_time']:.1f} |")
    return rows


def _fig5_title(name: str) -> str:
    """Titles of the figures `confsm.run.figures` writes."""
    for prefix, title in (
        ("fig5_confidence_maps", "Fig. 5 left: confidence maps (light = confident)"),
        ("fig5_s_space", "Fig. 5 right: S-space steps per epoch"),
        ("confidence", f"Confidence, {NAMES['confidence_coverage']} and {NAMES['visited_coverage']} per epoch"),
        ("heldout_", "Held-out metrics, "),
    ):
        if name.startswith(prefix):
            return title + name[len(prefix) : -len(".png")].replace("_", " ")
    return name


def write_report(
    run_dirs: Sequence[str | Path], out_dir: str | Path | None = None, labels: Sequence[str] | None = None
) -> Path:
    """Figures and report.md for one run (into its folder by default) or several side by side."""
    if not run_dirs:
        raise ValueError("at least one run folder")
    labels = list(labels) if labels else [None] * len(run_dirs)
    if len(labels) != len(run_dirs):
        raise ValueError(f"{len(labels)} labels for {len(run_dirs)} runs")
    runs = [Run(p, lab) for p, lab in zip(run_dirs, labels, strict=True)]
    if len(runs) > 1 and len({r.label for r in runs}) < len(runs):
        for r in runs:
            r.label = f"{r.label} ({r.path.name})"
    if out_dir is None:
        if len(runs) > 1:
            raise ValueError("several runs: give an output folder")
        out_dir = runs[0].path
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs: list[tuple[str, Path]] = []
    if len(runs) == 1:
        base = write_run_figures(runs[0].path)
        if out != runs[0].path:
            for f in base:
                (out / f.name).write_bytes(f.read_bytes())
        figs += [(_fig5_title(f.name), out / f.name) for f in base]
    else:
        for task in runs[0].tasks:
            d = out / task if len(runs[0].tasks) > 1 else out
            made = write_comparison({r.label: r.path for r in runs}, d, task)
            figs += [(f"{_fig5_title(f.name)}, {task}", f) for f in made]
    tasks = list(dict.fromkeys(t for r in runs for t in r.tasks))
    for task in tasks:
        f = None if len(runs) == 1 else fig_heldout(runs, task, out / f"heldout_{task}.png")  # one run: its own
        if f:
            figs.append((f"Held-out metrics, {task}", f))
        for i, run in enumerate(runs):
            if task not in run.tasks:
                continue
            sfx = "" if len(runs) == 1 else f"_{i}"
            for title, make, name in (
                ("Fig. 6 prediction trials", fig_prediction, "fig6_prediction"),
                ("Fig. 7 reaching trials", fig_reaching, "fig7_reaching"),
            ):
                f = make(run, task, out / f"{name}_{task}{sfx}.png")
                if f:
                    figs.append((f"{title}, {task}, {run.label}", f))
    figs.append(
        (
            "Fig. 9 confidence and activeness rate",
            fig_confidence_activeness(runs, out / "fig9_confidence_activeness.png"),
        )
    )
    md = ["# confsm report", "", "## Runs", "", *[x for r in runs for x in _parameters(r)], "", "## Final epoch", ""]
    md += _final_table(runs)
    md += [
        "",
        f"{NAMES['heldout_reach_error'].capitalize()}: mean final distance to held-out targets after the "
        "closed-loop S-space commands (pixels, mean over cameras, for a marker state; degrees for joint angles); "
        f"{NAMES['heldout_coverage']}: share of the reachable cells (the grid's cells holding a held-out state) "
        f"with a training sample; {NAMES['heldout_confidence_coverage']}: share of reachable cells with control "
        f"C > 0.5 (`confsm/evaluation/metrics.py`); {NAMES['s_space_share']}: of the last epoch's steps, "
        f"{NAMES['s_space_share_run']}: of all the task's steps.",
        "",
        "## Figures",
        "",
    ]
    for title, f in figs:
        rel = f.relative_to(out) if f.is_relative_to(out) else f
        md += [f"### {title}", "", f"![{title}]({rel})", ""]
    if not any(r.last_eval(t) for r in runs for t in r.tasks):
        md += [
            "No held-out evaluations in these runs (no `eval/`): Fig. 6 and 7 and the held-out metrics are missing.",
            "",
        ]
    report = out / "report.md"
    report.write_text("\n".join(md))
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run folder(s); several are drawn side by side (e.g. active, passive)")
    p.add_argument("--out", help="where the figures and report.md go (default: the run folder; needed for several)")
    p.add_argument("--labels", help="comma-separated labels for the runs (default: the experiment names)")


def run(args: argparse.Namespace) -> int:
    labels = args.labels.split(",") if args.labels else None
    path = write_report(args.runs, args.out, labels)
    print(f"confsm report: {path}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="confsm report", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    import sys

    sys.exit(main())
