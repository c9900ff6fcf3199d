"""One name per metric everywhere (issue 27 point 4): the epoch line on the terminal, the summary a run ends
with, report.md and `confsm compare` call each metric by its name in `confsm.run.metric_names`, and no bare
"coverage" or "S-space share" is left that could be one of two metrics."""

from pathlib import Path

import pytest

from confsm.config import load_experiment
from confsm.envs.planar import make_planar_envs
from confsm.evaluation.compare import METRICS
from confsm.evaluation.heldout import build_heldouts
from confsm.evaluation.metrics import make_evaluators, summary_lines
from confsm.evaluation.report import write_report
from confsm.run.experiment import run_experiment
from confsm.run.metric_names import NAMES

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
AMBIGUOUS = ("coverage", "S-space share")  # words that name a metric only with their qualifier


def unnamed(text: str) -> str:
    """`text` with every metric name taken out (longest first: a name may hold a shorter one)."""
    for name in sorted(NAMES.values(), key=len, reverse=True):
        text = text.replace(name, "")
    return text


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny planar run and the epoch lines it printed."""
    out = tmp_path_factory.mktemp("run") / "planar"
    cfg = load_experiment(PLANAR, ["epochs=2", "steps_per_epoch=10", "iterations=100"])
    heldouts = build_heldouts(load_experiment(PLANAR), make_planar_envs(load_experiment(PLANAR, ["seed=77"])))
    envs = make_planar_envs(cfg)
    with pytest.MonkeyPatch.context() as mp:
        lines: list[str] = []
        mp.setattr("confsm.run.progress.Progress.line", lambda self, text: lines.append(text))
        run_experiment(cfg, envs, out, evaluators=make_evaluators(cfg, heldouts, envs, out))
    return cfg, out, [x for x in lines if x.startswith("epoch")]


@pytest.mark.slow
def test_the_epoch_line_names_grid_coverages_and_mean_confidences(run):
    _, _, lines = run
    assert len(lines) == 3  # epochs 0, 1, 2
    for key in ("confidence_coverage", "visited_coverage", "control_confidence", "prediction_confidence"):
        assert all(NAMES[key] in line for line in lines), key
    for word in AMBIGUOUS:
        assert not any(word in unnamed(line) for line in lines), word


@pytest.mark.slow
def test_the_summary_names_the_reachable_coverage_and_the_runs_s_space_share(run):
    cfg, out, _ = run
    text = "\n".join(summary_lines(cfg, out))
    for key in ("heldout_reach_error", "heldout_coverage", "s_space_share_run"):
        assert NAMES[key] in text, key
    for word in AMBIGUOUS:
        assert word not in unnamed(text), word


@pytest.mark.slow
def test_the_report_names_every_metric_of_its_table(run):
    _, out, _ = run
    text = write_report([out]).read_text()
    header = next(line for line in text.splitlines() if line.startswith("| run |"))
    for key in ("s_space_share", "s_space_share_run", "heldout_coverage", "heldout_confidence_coverage"):
        assert f"| {NAMES[key]} |" in header, key
    for word in AMBIGUOUS:
        assert word not in unnamed(text), word


def test_compare_calls_each_metric_by_its_name():
    assert {key: title for key, title, _ in METRICS} == {key: NAMES[key] for key, _, _ in METRICS}
