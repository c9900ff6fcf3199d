"""`confsm compare`: exact sign-flip test, threshold interpolation, arms, and a tiny planar comparison end to end."""

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from confsm.evaluation.compare import ARMS, compare, parse_arms
from confsm.evaluation.runners import CliRunner, InProcessRunner, RunSpec
from confsm.evaluation.stats import aggregate, samples_to_threshold, sign_flip_test

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
TINY = ["epochs=3", "steps_per_epoch=10", "iterations=100"]


def test_sign_flip_test_on_known_cases():
    t = sign_flip_test([1.0, 2.0, 3.0])  # every flip lowers the mean: 2 of 8 patterns as extreme
    assert t["p_two_sided"] == 0.25 and t["p_greater"] == 0.125 and t["p_min"] == 0.25 and t["exact"]
    assert sign_flip_test([1.0, -1.0])["p_two_sided"] == 1.0
    assert sign_flip_test([0.0, 0.0, 0.0])["p_two_sided"] == 1.0
    assert sign_flip_test([5.0] * 5)["p_two_sided"] == pytest.approx(2 / 32)
    assert sign_flip_test([None, float("nan"), 2.0])["n"] == 1


def test_signed_rank_version_is_wilcoxon():
    # Signed ranks of [-1, 2, 3, 4, 5] are [-1, 2, 3, 4, 5]; W+ = 14 of 15. Patterns with W+ >= 14: 2 of 32.
    t = sign_flip_test([-0.1, 0.2, 0.3, 0.4, 0.5], ranks=True)
    assert t["p_greater"] == pytest.approx(2 / 32) and t["p_two_sided"] == pytest.approx(4 / 32)
    # Four small wins and one huge loss: the mean test is all about the loss (17 of 32 patterns as high);
    # the ranks (2.5 x 4 and -5) count the four wins: 12 of 32 patterns as high.
    d = [1.0, 1.0, 1.0, 1.0, -100.0]
    assert sign_flip_test(d)["p_greater"] == pytest.approx(17 / 32)
    ranked = sign_flip_test(d, ranks=True)
    assert ranked["p_greater"] == pytest.approx(12 / 32) and ranked["mean"] == pytest.approx(-19.2)
    tied = sign_flip_test([2.0, 2.0, -2.0, 0.0], ranks=True)  # zero dropped, ranks 2, 2, 2
    assert tied["n"] == 3 and tied["p_two_sided"] == pytest.approx(1.0)


def test_sign_flip_test_matches_brute_force():
    d = np.random.default_rng(3).normal(0.4, 1.0, 7)
    means = [np.mean(np.array(s) * d) for s in itertools.product([-1, 1], repeat=7)]
    expect = np.mean(np.abs(means) >= abs(d.mean()) - 1e-12)
    assert sign_flip_test(d)["p_two_sided"] == pytest.approx(expect)
    many = sign_flip_test(np.full(22, 1.0))  # beyond max_exact: random patterns
    assert not many["exact"] and many["p_two_sided"] < 1e-4 and many["p_min"] is None


def test_samples_to_threshold_interpolates():
    x, y = np.array([0.0, 10.0, 20.0]), np.array([10.0, 6.0, 2.0])
    assert samples_to_threshold(x, y, 4.0) == pytest.approx(15.0)
    assert samples_to_threshold(x, y, 12.0) == 0.0
    assert samples_to_threshold(x, y, 1.0) is None
    assert samples_to_threshold(x, np.array([10.0, 3.0, 8.0]), 5.0) == pytest.approx(10 * 5 / 7)
    assert samples_to_threshold(x, [10.0, None, 2.0], 6.0) == pytest.approx(10.0)  # missing point skipped


def test_aggregate_over_seeds():
    def run(values):
        return [
            {
                "epoch": e,
                "tasks": {"t": {"samples": 10 * e, "heldout_reach_error": v, "s_space_steps": e, "epoch_steps": 10}},
            }  # fmt: skip
            for e, v in enumerate(values)
        ]

    a = aggregate({0: run([4.0, 2.0, None]), 1: run([6.0, 4.0, 1.0])}, "t", "heldout_reach_error")
    assert a["epochs"] == [0, 1, 2] and a["samples"] == [0.0, 10.0, 20.0] and a["n"] == [2, 2, 1]
    assert a["mean"] == [5.0, 3.0, 1.0] and a["min"] == [4.0, 2.0, 1.0] and a["max"] == [6.0, 4.0, 1.0]
    assert a["sd"] == pytest.approx([np.sqrt(2), np.sqrt(2), 0.0])
    assert a["per_seed"] == [[4.0, 2.0, None], [6.0, 4.0, 1.0]]  # epoch 2 missing in seed 0
    share = aggregate({0: run([1, 1, 1])}, "t", "s_space_share")
    assert share["mean"] == [0.0, 0.1, 0.2]


def test_parse_arms():
    arms = parse_arms(f"passive,least_confident_fixed,{ROOT / 'configs/experiments/james_passive.yaml'}", PLANAR)
    assert [a.name for a in arms] == ["passive", "least_confident_fixed", "james_passive"]
    assert arms[0].overrides == ['tasks.reach.exploration.mode="passive"']
    assert "tasks.reach.exploration.give_up_after_clipped=2" in arms[1].overrides
    assert arms[2].overrides == [] and arms[2].experiment.name == "james_passive.yaml"
    with pytest.raises(ValueError, match="expected arm names"):
        parse_arms("passive,bogus", PLANAR)
    with pytest.raises(ValueError, match="twice"):
        parse_arms("passive,passive", PLANAR)
    assert set(ARMS["literal"]) == {"mode", "goal", "score_only_u_space", "skip_clipped", "give_up_after_clipped"}


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    base = tmp_path_factory.mktemp("cmp")
    exp = base / "planar.yaml"
    shutil.copy(PLANAR, exp)
    arms = parse_arms("passive,literal,least_confident_fixed", exp)
    log = []
    res = compare(exp, arms, [0, 1], base / "out", InProcessRunner(), jobs=2, extra=TINY, progress=log.append)
    return base, exp, arms, res, log


@pytest.mark.slow
def test_comparison_writes_curves_thresholds_and_tests(comparison):
    base, _, _, res, log = comparison
    out = base / "out"
    assert (base / "heldout" / "planar_reach.npz").exists()  # built once beside the experiment
    assert sum("ran" in x for x in log) == 6
    saved = json.loads((out / "compare.json").read_text())
    assert saved["reference"] == "passive" and saved["arms"] == ["passive", "literal", "least_confident_fixed"]
    tr = saved["tasks"]["reach"]
    assert tr["unit"] == "px"  # the planar camera's marker: the curves' error axes are labelled in pixels
    passive = tr["curves"]["heldout_reach_error"]["passive"]
    assert passive["samples"] == [0.0, 10.0, 20.0, 30.0] and len(passive["per_seed"]) == 2
    assert tr["threshold_mean"] == pytest.approx(passive["mean"][-1])
    assert tr["threshold_median"] == pytest.approx(passive["median"][-1])
    for stat in ("mean", "median"):
        stt = tr[f"samples_to_threshold_{stat}"]
        assert 0 < stt["passive"]["curve"] <= 30.0 and stt["passive"]["ratio_reference_over_arm"] == 1.0
    for arm in ("literal", "least_confident_fixed"):
        t = tr["tests"]["heldout_reach_error"][arm]
        assert t["n"] == 2 and t["budget_epoch"] == 3 and t["p_min"] == 0.5
        assert t["mean"] == pytest.approx(t["reference_mean"] - t["arm_mean"])
        assert t["p_two_sided_signed_rank"] in (0.5, 1.0)  # two pairs: 2/4 or 4/4 of the patterns
        assert t["seeds_left_out"] == []
        # Same seed, same untrained networks and arm: epoch 0 scores the same in every arm.
        c = tr["curves"]["heldout_reach_error"][arm]
        assert c["per_seed"][0][0] == pytest.approx(passive["per_seed"][0][0])
    text = (out / "compare.md").read_text()
    assert "ratio passive / arm" in text and "Paired sign-flip test" in text
    for key in ("heldout_reach_error", "heldout_coverage", "s_space_share"):
        assert (out / f"curves_reach_{key}.png").stat().st_size > 5000
    assert (out / "report" / "report.md").exists() and (out / "report" / "fig5_confidence_maps.png").exists()


@pytest.mark.slow
def test_comparison_keeps_finished_runs(comparison):
    base, exp, arms, res, _ = comparison
    log = []
    again = compare(exp, arms, [0, 1], base / "out", InProcessRunner(), jobs=1, extra=TINY, progress=log.append)
    assert sum("kept" in x for x in log) == 6 and not any("held-out" in x for x in log)
    assert again["tasks"]["reach"]["threshold_mean"] == res["tasks"]["reach"]["threshold_mean"]


class _FlakyRunner(InProcessRunner):
    """Fails seed 1's first attempt of every arm, and every attempt of literal seed 0."""

    parallel = staticmethod(lambda n: __import__("concurrent.futures").futures.ThreadPoolExecutor(n))

    def __init__(self):
        self.attempts: dict = {}

    def run(self, spec):
        n = self.attempts[spec.arm, spec.seed] = self.attempts.get((spec.arm, spec.seed), 0) + 1
        if (spec.arm, spec.seed) == ("literal", 0) or (spec.seed == 1 and n == 1):
            raise OSError(f"motion timed out ({spec.arm} {spec.seed} attempt {n})")
        super().run(spec)


@pytest.mark.slow
def test_a_failed_run_is_retried_then_reported(tmp_path):
    exp = tmp_path / "planar.yaml"
    shutil.copy(PLANAR, exp)
    (tmp_path / "heldout").mkdir()
    shutil.copy(ROOT / "configs/experiments/heldout/planar_reach.npz", tmp_path / "heldout")
    log, runner = [], _FlakyRunner()
    res = compare(exp, parse_arms("passive,literal", exp), [0, 1], tmp_path / "out", runner, jobs=1,
                  extra=["epochs=1", "steps_per_epoch=5", "iterations=20"], progress=log.append)  # fmt: skip
    assert res["failed"] == [
        {
            "arm": "literal",
            "seed": 0,
            "error": "OSError: motion timed out (literal 0 attempt 1) | "
            "OSError: motion timed out (literal 0 attempt 2)",
        }  # fmt: skip
    ]
    assert "passive seed 1: ran (after 1 failed attempt(s))" in log
    assert res["tasks"]["reach"]["tests"]["heldout_reach_error"]["literal"]["seeds"] == [1]
    assert "## Failed runs" in (tmp_path / "out" / "compare.md").read_text()


@pytest.mark.slow
def test_run_states(tmp_path, comparison):
    base = comparison[0]
    done = base / "out" / "runs" / "passive" / "seed_0"
    spec = RunSpec("passive", 0, PLANAR, TINY, done, tmp_path / "log")
    assert spec.state() == "done"
    assert RunSpec("passive", 0, PLANAR, ["epochs=5", *TINY[1:]], done, tmp_path / "log").state() == "partial"
    assert RunSpec("passive", 0, PLANAR, TINY, tmp_path / "nothing", tmp_path / "log").state() == "new"
    killed = tmp_path / "killed"  # before its first checkpoint: only the store
    killed.mkdir()
    (killed / "samples.sqlite").write_bytes(b"")
    assert RunSpec("passive", 0, PLANAR, TINY, killed, tmp_path / "log").state() == "partial"


@pytest.mark.slow
def test_cli_runner_runs_confsm_run_in_a_subprocess(tmp_path):
    spec = RunSpec("passive", 4, PLANAR, ["epochs=2", "steps_per_epoch=5", "iterations=20"], tmp_path / "r",
                   tmp_path / "logs" / "r.log")  # fmt: skip
    CliRunner(timeout=240).run(spec)
    lines = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [0, 1, 2] and spec.state() == "done"
    assert lines[-1]["tasks"]["reach"]["heldout_reach_error"] > 0  # the committed planar held-out set
    assert "confsm.cli run" in spec.log.read_text()
    cfg = (tmp_path / "r" / "config.yaml").read_text()
    assert "seed: 4" in cfg


@pytest.mark.slow
def test_cli_runner_builds_held_out_sets(tmp_path):
    exp = tmp_path / "planar.yaml"
    shutil.copy(PLANAR, exp)
    CliRunner(timeout=240).heldout(exp, ["tasks.reach.evaluation.babbling_steps=300"], tmp_path / "h.log")
    with np.load(tmp_path / "heldout" / "planar_reach.npz") as z:
        assert json.loads(str(z["meta"]))["babbling_steps"] == 300


def test_cli_runner_reports_a_failed_run(tmp_path):
    spec = RunSpec("passive", 0, tmp_path / "missing.yaml", [], tmp_path / "r", tmp_path / "r.log")
    with pytest.raises(RuntimeError, match="exit status"):
        CliRunner(timeout=120).run(spec)


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text in (d / "cmdline").read_bytes().decode(errors="replace"):
                    found.append(int(d.name))
            except OSError:
                continue
    return found


@pytest.mark.slow
def test_sigterm_kills_the_runs_in_flight(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "confsm.cli", "compare", str(PLANAR), "--arms", "passive,literal", "--seeds", "2",
           "--out", str(out), "--set", "iterations=200000"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(_processes_mentioning(f"{out}/runs/")) < 2:
            time.sleep(0.2)
        assert len(_processes_mentioning(f"{out}/runs/")) == 2  # two runs in flight
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) != 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _processes_mentioning(f"{out}/runs/"):
            time.sleep(0.2)
        assert _processes_mentioning(f"{out}/runs/") == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in _processes_mentioning(f"{out}/runs/"):
            os.kill(pid, signal.SIGKILL)


def test_a_seed_without_a_value_at_the_budget_is_left_out_of_the_pairs(tmp_path):
    from confsm.evaluation.compare import analyse

    def write(path, errors):
        path.mkdir(parents=True)
        lines = [{"epoch": e, "tasks": {"t": {"samples": 10 * e, "epoch_steps": 10, "s_space_steps": 0,
                                              "heldout_reach_error": v}}} for e, v in enumerate(errors)]  # fmt: skip
        (path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))

    specs = []
    for arm, per_seed in (
        ("passive", [[9, 4, 2], [9, 5, 3], [9, 6, 4]]),
        ("active", [[9, 3, 1], [9, 2, 1], [9, 2, None]]),
    ):
        for seed, errors in enumerate(per_seed):
            write(tmp_path / arm / str(seed), errors)
            specs.append(RunSpec(arm, seed, PLANAR, [], tmp_path / arm / str(seed), tmp_path / "log"))
    t = analyse(specs, "passive")["tasks"]["t"]
    test = t["tests"]["heldout_reach_error"]["active"]
    assert test["budget_epoch"] == 2 and test["seeds"] == [0, 1] and test["seeds_left_out"] == [2]
    assert test["mean"] == pytest.approx(((2 - 1) + (3 - 1)) / 2)
    c = t["curves"]["heldout_reach_error"]["active"]
    assert c["n"] == [3, 3, 2] and c["mean"][-1] == 1.0
    assert t["threshold_mean"] == pytest.approx(3.0)
    # active's mean curve [9, 7/3, 1] crosses 3 between 0 and 10 samples: 10 * (9 - 3) / (9 - 7/3)
    assert t["samples_to_threshold_mean"]["active"]["curve"] == pytest.approx(10 * 6 / (9 - 7 / 3))


@pytest.mark.slow  # two arm runs and the report: about a minute
def test_a_comparison_with_an_arm_of_unscored_inverse_steps_writes_its_report(tmp_path):
    # Active goal babbling's bootstrap steps are scored but have no inverse error e_u: the report's confidence
    # curves leave them out instead of failing at the end of the comparison.
    exp = ROOT / "configs/experiments/arm7_passive.yaml"
    arms = parse_arms(f"passive,{ROOT / 'configs/experiments/arm7_confsm_goal.yaml'}", exp)
    log = []
    extra = [*TINY, "tasks.reach.evaluation.workspace_targets=10"]
    compare(exp, arms, [0], tmp_path / "out", InProcessRunner(), jobs=1, extra=extra, progress=log.append)
    assert sum("ran" in x for x in log) == 2
    assert (tmp_path / "out" / "report" / "fig9_confidence_activeness.png").stat().st_size > 5000
