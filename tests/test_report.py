"""`confsm report`: figures and report.md from real (tiny) runs; Fig. 9's replayed confidence matches the run's."""

import shutil
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from linear_head import make_envs

from confsm.config import load_experiment
from confsm.envs.planar import make_planar_envs
from confsm.evaluation.heldout import build_heldouts
from confsm.evaluation.metrics import make_evaluators
from confsm.evaluation.report import (
    FIG9_LABELS,
    Run,
    confidence_activeness_figure,
    heldout_figure,
    views,
    write_report,
)
from confsm.evaluation.report import main as report_main
from confsm.run.experiment import run_experiment
from confsm.run.figures import confidence_figure, map_axes, maps_figure, write_run_figures
from confsm.run.folder import read_confidence

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
ICUB = ROOT / "configs/experiments/icub_fixation_reaching.yaml"
TINY = ["epochs=3", "steps_per_epoch=12", "iterations=200"]


def _run(path, cfg, envs, heldouts):
    run_experiment(cfg, envs, path, progress=False, evaluators=make_evaluators(cfg, heldouts, envs, path))
    return path


@pytest.fixture(scope="module")
def planar_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    heldouts = build_heldouts(load_experiment(PLANAR), make_planar_envs(load_experiment(PLANAR, ["seed=77"])))
    out = {}
    for arm, extra in (("active", []), ("passive", ["tasks.reach.exploration.mode=passive"])):
        cfg = load_experiment(PLANAR, TINY + extra)
        out[arm] = _run(base / arm, cfg, make_planar_envs(cfg), heldouts)
    return out


def _png(path: Path) -> np.ndarray:
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert img[..., :3].std() > 0.01  # something is drawn
    return img


@pytest.mark.slow
def test_single_run_report(planar_runs):
    report = write_report([planar_runs["active"]])
    run = planar_runs["active"]
    assert report == run / "report.md"
    text = report.read_text()
    for name in (
        "fig5_confidence_maps.png",
        "fig5_s_space.png",
        "fig6_prediction_reach.png",
        "fig7_reaching_reach.png",
        "fig9_confidence_activeness.png",
        "heldout_reach.png",
    ):
        assert f"]({name})" in text, name
        _png(run / name)
    assert "E = 3, K = 12, L = 200" in text and "goal most_confident_neighbour" in text
    assert "| planar_active | reach | 3 | 36 |" in text


@pytest.mark.slow
def test_fig9_confidence_replays_the_runs_global_confidence(planar_runs):
    run = Run(planar_runs["active"])
    d = run.store_series("reach")
    assert len(d["confidence"]) == 36 and set(np.unique(d["s_space"])) <= {0.0, 1.0}
    for m in run.metrics[1:]:
        k = m["tasks"]["reach"]["samples"]
        assert d["confidence"][k - 1] == pytest.approx(m["tasks"]["reach"]["control_confidence_global"], abs=1e-12)


@pytest.mark.slow
def test_side_by_side_report(planar_runs, tmp_path):
    out = tmp_path / "cmp"
    assert report_main([str(planar_runs["active"]), str(planar_runs["passive"]), "--out", str(out),
                        "--labels", "active,passive"]) == 0  # fmt: skip
    text = (out / "report.md").read_text()
    assert "**active**" in text and "**passive**" in text and "exploration passive" in text
    maps = _png(out / "fig5_confidence_maps.png")
    single = _png(planar_runs["active"] / "fig5_confidence_maps.png")
    assert maps.shape[1] > 1.5 * single.shape[1]  # four map columns against two
    for name in ("fig6_prediction_reach_0.png", "fig7_reaching_reach_1.png", "fig9_confidence_activeness.png"):
        _png(out / name)


def test_report_argument_errors(planar_runs):
    with pytest.raises(ValueError, match="output folder"):
        write_report([planar_runs["active"], planar_runs["passive"]])
    with pytest.raises(ValueError, match="labels"):
        write_report([planar_runs["active"]], labels=["a", "b"])


@pytest.mark.slow
def test_icub_like_report_draws_both_views_and_both_tasks(tmp_path):
    overrides = ["epochs=2", "steps_per_epoch=6", "iterations=100", "tasks.fixation.steps_per_epoch=15"]
    cfg = load_experiment(ICUB, overrides)
    _, build_envs = make_envs()
    heldouts = build_heldouts(cfg, build_envs)
    _, envs = make_envs()
    run = _run(tmp_path / "icub", cfg, envs, heldouts)
    tasks = Run(run).cfg["tasks"]
    assert [v[2] for v in views(tasks["fixation"])] == ["left image (px)", "right image (px)"]
    assert [v[2] for v in views(tasks["reaching"])] == [
        "eyes_version / eyes_tilt (deg)",
        "eyes_version / eyes_vergence (deg)",
    ]
    text = write_report([run]).read_text()
    for name in ("fig6_prediction_fixation.png", "fig7_reaching_reaching.png", "fig9_confidence_activeness.png"):
        assert f"]({name})" in text
        _png(run / name)
    fig9 = _png(run / "fig9_confidence_activeness.png")
    assert fig9.shape[0] > fig9.shape[1] * 0.8  # two rows (fixation, reaching) in one column


def test_fig5_maps_have_the_state_box_in_pixels(planar_runs):
    run = Run(planar_runs["active"])
    fig = maps_figure([("active", run.cfg, "reach", read_confidence(run.path))])
    axes = np.array(fig.axes[:-1]).reshape(-1, 2)  # epochs x (prediction, control); the last axes is the colour bar
    for ax in axes.flat:
        assert ax.get_xlim() == (0.0, 320.0) and ax.get_ylim() == (240.0, 0.0)  # image y down
    corner = axes[-1, 0]
    assert (corner.get_xlabel(), corner.get_ylabel()) == ("eye x (px)", f"epoch {run.metrics[-1]['epoch']}\neye y (px)")
    fig.canvas.draw()
    assert {t.get_text() for t in corner.get_xticklabels()} & {"0", "100", "200", "300"}
    assert all(not t.get_visible() or not t.get_text() for t in axes[0, 0].get_xticklabels())  # inner rows share
    joints = {"state": {"kind": "joints", "joints": ["a", "b"]}, "state_low": [-1, -2], "state_high": [1, 2]}
    assert map_axes(joints) == ([-1, 1, -2, 2], "lower", "a (deg)", "b (deg)")  # angles up


def test_heldout_panels_have_units_and_name_the_arms(planar_runs):
    fig = heldout_figure([Run(planar_runs["active"], "active"), Run(planar_runs["passive"], "passive")], "reach")
    labels = {ax.get_title(): ax.get_ylabel() for ax in fig.axes}
    assert labels["held-out reaching error"] == labels["held-out prediction error"] == "mean error (px)"
    assert labels["reaching success rate"] == "share of trials"
    assert labels["reachable coverage"] == "share of reachable cells\nwith a sample"
    assert labels["reachable confidence coverage"] == "share of reachable cells\nwith C > 0.5"
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["active", "passive"]


def _inside(fig, artist) -> bool:
    fig.canvas.draw()
    box, page = artist.get_window_extent(), fig.bbox
    return page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and box.y1 <= page.y1


@pytest.mark.parametrize("arms", [["active"], ["active", "passive"]])
def test_fig9_legend_fits_the_figure_and_covers_no_panel(planar_runs, arms):
    runs = [Run(planar_runs[a], a) for a in arms]
    fig = confidence_activeness_figure(runs)
    (legend,) = fig.legends
    assert _inside(fig, legend)  # not clipped at either edge
    assert all(ax.get_legend() is None for ax in fig.axes)
    box = legend.get_window_extent()
    shown = [t.get_text() for t in legend.get_texts()]
    assert shown == list(FIG9_LABELS.values())  # once each, for every panel
    for ax in fig.axes:
        assert not box.overlaps(ax.get_window_extent()), ax.get_title()
    assert fig.axes[0].get_ylabel() == "confidence, activeness rate"
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == (["reach (K = 12)"] if len(arms) == 1 else [f"reach, {a} (K = 12)" for a in arms])


@pytest.mark.slow
def test_a_run_draws_its_heldout_curves_and_its_legends_name_no_run(planar_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(planar_runs["active"], run)
    for f in run.glob("*.png"):
        f.unlink()
    names = {p.name for p in write_run_figures(run)}
    assert {"heldout_reach.png", "confidence.png", "fig5_s_space.png"} <= names
    _png(run / "heldout_reach.png")
    cfg, metrics = Run(run).cfg, Run(run).metrics
    fig = heldout_figure([Run(run)], "reach")
    assert not fig.legends and all(ax.get_legend() is None for ax in fig.axes)  # one run: nothing to tell apart
    x, y = Run(run).series("reach", "heldout_reach_error")
    assert list(x) == [m["tasks"]["reach"]["samples"] for m in metrics]  # every epoch: evaluation.every = 1
    conf = confidence_figure([(None, metrics, "reach")])
    texts = [t.get_text() for ax in conf.axes for t in ax.get_legend().get_texts()]
    assert texts and not any(cfg["name"] in t for t in texts)
    two = confidence_figure([("active", metrics, "reach"), ("passive", Run(planar_runs["passive"]).metrics, "reach")])
    (legend,) = two.legends
    assert [t.get_text() for t in legend.get_texts()][-2:] == ["active", "passive"]
    assert _inside(two, legend)
