"""PNG figures of a run folder, after the paper's Fig. 5 (matplotlib, Agg backend).

- `fig5_confidence_maps.png`: confidence maps of prediction and control at five epochs
  (0, E/4, E/2, 3E/4, E: 0, 5, 10, 15, 20 for the paper's E = 20), one row per epoch; light = confident.
- `fig5_s_space.png`: S-space steps per epoch.
- `confidence.png`: mean map confidence, global confidence and confidence coverage per epoch.
`write_comparison` puts several runs side by side (the paper's four columns: prediction/active,
control/active, prediction/passive, control/passive). Maps are drawn for 2-D states only, over the
task's state box in its unit (pixels, image y down, for a marker; degrees for joint angles).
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

from confsm.run.folder import read_confidence, read_config, read_metrics  # noqa: E402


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
            cols.append((f"{kind}\n{title}", conf[f"{task}.epochs"], conf[f"{task}.{kind}"], axes_of))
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


def _s_space(series: list[tuple[str, list[dict], str]], path: Path) -> Path:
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


def _confidence(series: list[tuple[str, list[dict], str]], path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for label, metrics, task in series:
        lines = task_lines(metrics, task)
        eps = [e for e, _ in lines]

        def get(key: str, lines: list[tuple[int, dict]] = lines) -> list:
            return [t[key] for _, t in lines]

        axes[0].plot(eps, get("control_confidence"), "-o", ms=3, label=f"control map mean {label}")
        axes[0].plot(eps, get("prediction_confidence"), "-s", ms=3, label=f"prediction map mean {label}")
        axes[0].plot(eps, get("control_confidence_global"), "--", label=f"control global {label}")
        axes[1].plot(eps, get("confidence_coverage"), "-o", ms=3, label=f"control C > 0.5 {label}")
        axes[1].plot(eps, get("visited_coverage"), "--", label=f"visited {label}")
    axes[0].set_ylabel("confidence")
    axes[1].set_ylabel("share of cells")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylim(0, 1)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return save(fig, path)


def write_run_figures(run_dir: str | Path) -> list[Path]:
    """The figures of one run, into its folder (one set per task; the task name is a suffix when there are several)."""
    run = Path(run_dir)
    cfg, metrics, conf = _load(run)
    out = []
    tasks = list(cfg["tasks"])
    for task in tasks:
        sfx = "" if len(tasks) == 1 else f"_{task}"
        m = _maps([(cfg["name"], cfg, task, conf)], run / f"fig5_confidence_maps{sfx}.png")
        out += [m] if m else []
        out.append(_s_space([(cfg["name"], metrics, task)], run / f"fig5_s_space{sfx}.png"))
        out.append(_confidence([(cfg["name"], metrics, task)], run / f"confidence{sfx}.png"))
    return out


def write_comparison(runs: Mapping[str, str | Path], out_dir: str | Path, task: str | None = None) -> list[Path]:
    """Runs side by side (e.g. {"active": dir, "passive": dir}): Fig. 5 left and right, and the confidence curves."""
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
    out.append(_confidence(series, out_dir / "confidence.png"))
    return out
