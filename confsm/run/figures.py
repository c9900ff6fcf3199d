"""PNG figures of a run folder, after the paper's Fig. 5 (matplotlib, Agg backend).

- `fig5_confidence_maps.png`: confidence maps of prediction and control at five epochs
  (0, E/4, E/2, 3E/4, E: 0, 5, 10, 15, 20 for the paper's E = 20), one row per epoch; light = confident.
- `fig5_s_space.png`: S-space steps per epoch.
- `confidence.png`: mean map confidence, global confidence, grid confidence coverage and grid coverage per epoch.
- `heldout_<task>.png`: the held-out curves (reaching error, success, prediction error, reachable coverages)
  against the samples taken, when the run measured them.
`write_comparison` puts several runs side by side (the paper's four columns: prediction/active,
control/active, prediction/passive, control/passive); there the legends name the arms (the labels given),
a single run's name none. Maps are drawn for 2-D states only, over the task's state box in its unit
(pixels, image y down, for a marker; degrees for joint angles). Metric names: `confsm.run.metric_names`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from confsm.core.state_space import state_unit  # noqa: E402
from confsm.run.folder import read_confidence, read_config, read_metrics  # noqa: E402
from confsm.run.metric_names import NAMES  # noqa: E402


def _load(run: Path) -> tuple[dict, list[dict], dict]:
    return read_config(run), read_metrics(run), read_confidence(run)


def figure_epochs(last: int) -> list[int]:
    """Five epochs from 0 to `last` (the paper's 0, 5, 10, 15, 20), fewer when the run is short."""
    return sorted({int(round(v)) for v in np.linspace(0, last, 5)})


def map_axes(task_cfg: dict) -> tuple[list[float], str, str, str]:
    """A 2-D state's (imshow extent, origin, x label, y label): a camera image's pixels with y down, or two angles."""
    lo, hi, st = task_cfg["state_low"], task_cfg["state_high"], task_cfg["state"]
    if st["kind"] == "marker":
        cam = st["cameras"][0]
        return [lo[0], hi[0], hi[1], lo[1]], "upper", f"{cam} x (px)", f"{cam} y (px)"
    a, b = st["joints"][:2]
    return [lo[0], hi[0], lo[1], hi[1]], "lower", f"{a} (deg)", f"{b} (deg)"


def save(fig: Figure, path: Path) -> Path:
    """Write `fig` as a PNG and free it."""
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def maps_figure(columns: list[tuple[str, dict, str, dict]]) -> Figure | None:
    """Fig. 5 left; `columns`: (title, run config, task, confidence arrays), a prediction and a control map each.

    None when no task has a 2-D state. Every map has the state box's axes; the outer ones are labelled.
    """
    cols = []
    for title, cfg, task, conf in columns:
        if f"{task}.control" not in conf or conf[f"{task}.control"].ndim != 3:
            continue  # not a 2-D state
        axes_of = map_axes(cfg["tasks"][task])
        for kind in ("prediction", "control"):
            head = f"{kind}\n{title}" if title else kind
            cols.append((head, conf[f"{task}.epochs"], conf[f"{task}.{kind}"], axes_of))
    if not cols:
        return None
    last = min(int(c[1][-1]) for c in cols)
    epochs = figure_epochs(last)
    fig, axes = plt.subplots(
        len(epochs),
        len(cols),
        figsize=(1.9 * len(cols) + 1.6, 1.45 * len(epochs) + 0.9),
        layout="constrained",
        sharex="col",
        sharey="col",
    )
    axes = np.atleast_2d(axes).reshape(len(epochs), len(cols))
    for j, (title, eps, maps, (extent, origin, xlabel, ylabel)) in enumerate(cols):
        new_box = j == 0 or extent != cols[j - 1][3][0]  # y tick labels where the box changes
        for i, e in enumerate(epochs):
            ax = axes[i, j]
            k = int(np.flatnonzero(eps == e)[-1])
            im = ax.imshow(
                maps[k].T, cmap="gray", vmin=0.0, vmax=1.0, extent=extent, origin=origin, interpolation="nearest"
            )
            ax.xaxis.set_major_locator(MaxNLocator(3))
            ax.yaxis.set_major_locator(MaxNLocator(3))
            ax.tick_params(labelsize=6, labelbottom=i == len(epochs) - 1, labelleft=new_box)
            if i == 0:
                ax.set_title(title, fontsize=8)
            if i == len(epochs) - 1:
                ax.set_xlabel(xlabel, fontsize=7)
            if new_box:
                ax.set_ylabel(f"epoch {e}\n{ylabel}" if j == 0 else ylabel, fontsize=7)
    fig.colorbar(im, ax=axes, shrink=0.6, label="confidence")
    return fig


def _maps(columns: list[tuple[str, dict, str, dict]], path: Path) -> Path | None:
    fig = maps_figure(columns)
    return None if fig is None else save(fig, path)


def task_lines(metrics: list[dict], task: str) -> list[tuple[int, dict]]:
    """(the task's own epoch, its entry) for the metrics lines of its stage."""
    return [(m["tasks"][task].get("task_epoch", m["epoch"]), m["tasks"][task]) for m in metrics if task in m["tasks"]]


# (label, metrics lines, task): label None for a run drawn alone (its legends name curves, not the run)
Series = tuple[str | None, list[dict], str]


def _s_space(series: list[Series], path: Path) -> Path:
    """Fig. 5 right; with several runs, their legend right of the bars, where it hides none."""
    fig, ax = plt.subplots(figsize=(5 + 1.6 * (len(series) > 1), 3.2), layout="constrained")
    width = 0.8 / max(len(series), 1)
    for i, (label, metrics, task) in enumerate(series):
        lines = [(e, t) for e, t in task_lines(metrics, task) if e > 0]
        eps = np.array([e for e, _ in lines])
        counts = [t["s_space_steps"] for _, t in lines]
        ax.bar(eps + (i - (len(series) - 1) / 2) * width, counts, width, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("S-space steps")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if len(series) > 1:
        fig.legend(loc="outside right upper", fontsize=8)
    return save(fig, path)


# (key, line style, marker, legend text) of the two panels of confidence.png
_CONFIDENCE = [
    ("control_confidence", "-", "o", f"{NAMES['control_confidence']} (map)"),
    ("prediction_confidence", "-", "s", f"{NAMES['prediction_confidence']} (map)"),
    ("control_confidence_global", "--", None, NAMES["control_confidence_global"]),
]
_COVERAGE = [
    ("confidence_coverage", "-", "o", f"{NAMES['confidence_coverage']} (C > 0.5)"),
    ("visited_coverage", "--", None, f"{NAMES['visited_coverage']} (a sample)"),
]


def confidence_figure(series: list[Series]) -> Figure:
    """Confidence and grid coverages per epoch. One run: a colour per curve, a legend per panel; several: a
    colour per arm and a line style per curve, one legend right of the panels naming both."""
    several = len(series) > 1
    fig, axes = plt.subplots(1, 2, figsize=(9 + 2.2 * several, 3.4), layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (_, metrics, task) in enumerate(series):
        lines = task_lines(metrics, task)
        eps = [e for e, _ in lines]
        for ax, curves in zip(axes, (_CONFIDENCE, _COVERAGE), strict=True):
            for j, (key, ls, marker, text) in enumerate(curves):
                colour = colours[(i if several else j) % len(colours)]
                y = [t[key] for _, t in lines]
                ax.plot(eps, y, ls=ls, marker=marker, ms=3, color=colour, label=None if several else text)
    axes[0].set_ylabel("confidence")
    axes[1].set_ylabel("share of the grid's cells")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylim(0, 1.02)
        if not several:
            ax.legend(fontsize=7)
    if several:
        curves = _CONFIDENCE + _COVERAGE
        styles = [plt.Line2D([], [], color="k", ls=ls, marker=marker, ms=3) for _, ls, marker, _ in curves]
        arms = [plt.Line2D([], [], color=colours[i % len(colours)], lw=4) for i in range(len(series))]
        texts = [t for *_, t in curves] + [label for label, _, _ in series]
        fig.legend(styles + arms, texts, loc="outside right upper", fontsize=7)
    return fig


def metric_series(metrics: list[dict], task: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(samples, values) over the epochs where `key` was measured."""
    pts = [(m["tasks"][task]["samples"], m["tasks"][task].get(key)) for m in metrics if task in m["tasks"]]
    pts = [(x, y) for x, y in pts if y is not None]
    return np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)


# (key, what its panel's y axis counts) of the held-out figure; the panel's title is the metric's name
HELDOUT_CURVES = [
    ("heldout_reach_error", "mean error"),
    ("heldout_reach_success", "share of trials"),
    ("heldout_prediction_error", "mean error"),
    ("heldout_coverage", "share of reachable cells\nwith a sample"),
    ("heldout_confidence_coverage", "share of reachable cells\nwith C > 0.5"),
]


def heldout_figure(series: list[Series], cfg: dict) -> Figure | None:
    """Held-out metrics per evaluation against the samples taken, a line per arm; errors in the state's unit
    (`cfg`: a run config of the task). None when no run measured any."""
    task = series[0][2]
    keys = [(k, y) for k, y in HELDOUT_CURVES if any(len(metric_series(m, task, k)[0]) for _, m, _ in series)]
    if not keys:
        return None
    unit = state_unit(cfg, task)
    several = len(series) > 1
    fig, axes = plt.subplots(1, len(keys), figsize=(3.1 * len(keys) + 1.4 * several, 3.0), layout="constrained")
    for ax, (key, ylabel) in zip(np.atleast_1d(axes), keys, strict=True):
        for label, metrics, _ in series:
            x, y = metric_series(metrics, task, key)
            ax.plot(x, y, "-o", ms=3, label=label)
        ax.set_title(NAMES[key], fontsize=9)
        ax.set_xlabel("samples", fontsize=8)
        ax.tick_params(labelsize=7)
        if ylabel == "mean error":
            ax.set_yscale("log")
            ax.set_ylabel(f"mean error ({unit})", fontsize=8)
        else:
            ax.set_ylim(0, 1.02)
            ax.set_ylabel(ylabel, fontsize=8)
    if several:  # one entry per arm (every panel has the same lines)
        fig.legend(*np.atleast_1d(axes)[0].get_legend_handles_labels(), loc="outside right upper", fontsize=7)
    return fig


def write_run_figures(run_dir: str | Path) -> list[Path]:
    """The figures of one run, into its folder (one set per task; the task name is a suffix when there are several)."""
    run = Path(run_dir)
    cfg, metrics, conf = _load(run)
    out = []
    tasks = list(cfg["tasks"])
    for task in tasks:
        sfx = "" if len(tasks) == 1 else f"_{task}"
        m = _maps([("", cfg, task, conf)], run / f"fig5_confidence_maps{sfx}.png")
        out += [m] if m else []
        out.append(_s_space([(None, metrics, task)], run / f"fig5_s_space{sfx}.png"))
        out.append(save(confidence_figure([(None, metrics, task)]), run / f"confidence{sfx}.png"))
        h = heldout_figure([(None, metrics, task)], cfg)
        out += [save(h, run / f"heldout_{task}.png")] if h else []
    return out


def write_comparison(runs: Mapping[str, str | Path], out_dir: str | Path, task: str | None = None) -> list[Path]:
    """Runs side by side, legends naming them by their keys (the arms, e.g. {"active": dir, "passive": dir}):
    Fig. 5 left and right, the confidence curves and the held-out curves."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    loaded = {label: _load(Path(p)) for label, p in runs.items()}
    if task is None:
        task = next(iter(next(iter(loaded.values()))[0]["tasks"]))
    cols = [(label, cfg, task, conf) for label, (cfg, _, conf) in loaded.items()]
    series = [(label, metrics, task) for label, (_, metrics, _) in loaded.items()]
    out = []
    m = _maps(cols, out_dir / "fig5_confidence_maps.png")
    out += [m] if m else []
    out.append(_s_space(series, out_dir / "fig5_s_space.png"))
    out.append(save(confidence_figure(series), out_dir / "confidence.png"))
    h = heldout_figure(series, cols[0][1])
    out += [save(h, out_dir / f"heldout_{task}.png")] if h else []
    return out
