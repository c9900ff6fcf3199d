"""Held-out reaching beside the run (`evaluation.beside`, `confsm.evaluation.beside`): a twin of the run's
environments in another process reaches at the epochs the run does not, from their checkpoints. The run's samples
are those of the run without it; its points are those the run would have measured itself; a resumed run's are the
uninterrupted run's; a real robot has no twin."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.envs.planar import make_planar_envs
from confsm.evaluation.beside import due, has_twin, wanted
from confsm.evaluation.heldout import load_heldouts
from confsm.evaluation.metrics import make_evaluators
from confsm.run.experiment import run_experiment
from confsm.run.folder import eval_file, read_metrics, saved_world
from confsm.run.store import comparable_rows
from tests import helpers
from tests.test_resume_identity import ArmsWorld

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
ICUB = ROOT / "configs/experiments/icub_fixation_reaching.yaml"
JAMES = ROOT / "configs/experiments/james_active.yaml"
SMALL = ["epochs=4", "steps_per_epoch=8", "iterations=200"]
REACH = ("heldout_reach_error", "heldout_reach_median", "heldout_reach_success", "heldout_reach_lost")


def reached(run: Path, task: str = "reach") -> dict[int, tuple]:
    """{epoch: the reaching metrics} of the epochs of metrics.jsonl that have them."""
    out = {}
    for line in read_metrics(run):
        m = line["tasks"].get(task, {})
        if m.get("heldout_reach_error") is not None:
            out[line["epoch"]] = tuple(m[k] for k in REACH)
    return out


def planar_run(out: Path, sets: list[str], stop_at: int | None = None, resume: bool = False) -> None:
    """A planar run in this process with the evaluators `confsm run` makes (the twin among them), its world the
    arms (a resume loads them back: the same run)."""
    cfg = load_experiment(PLANAR, sets)
    envs = make_planar_envs(cfg)
    world = ArmsWorld(envs)
    if resume:
        world.load(saved_world(out))
    evaluators = make_evaluators(cfg, load_heldouts(cfg, PLANAR), envs, out, twin=(PLANAR, sets))
    if stop_at is not None:
        evaluators.append(stop_after(stop_at))
    run_experiment(cfg, envs, out, resume=resume, progress=resume, evaluators=evaluators, world=world)


class Stopped(Exception):
    """Where the test stops a run: after an epoch's evaluation, before its checkpoint."""


def stop_after(epoch: int):
    def stop(learner, env, own):
        if own == epoch:
            raise Stopped
        return {}

    return stop


def test_the_epochs_beside_are_every_nth_the_run_does_not_reach_at_itself():
    cfg = load_experiment(PLANAR, ["epochs=10", "tasks.reach.evaluation.every=5", "tasks.reach.evaluation.beside=2"])
    assert [e for e in range(11) if due(cfg, {"reach"}, cfg.plan(e))] == [2, 4, 6, 8]  # 0, 10: the run's own
    assert not wanted(cfg, set())  # a task without a held-out set has no reaching trials anywhere
    assert not wanted(load_experiment(PLANAR, ["tasks.reach.evaluation.every=2"]), {"reach"})
    # Staged tasks (iCub: reaching after fixation): each by its own epoch, in the run epochs of its stage.
    sets = ["epochs=4", "tasks.reaching.evaluation.every=4", "tasks.reaching.evaluation.beside=2"]
    staged = load_experiment(ICUB, sets)
    got = {e: due(staged, set(staged.tasks), staged.plan(e)) for e in range(staged.total_epochs + 1)}
    assert {e: d for e, d in got.items() if d} == {6: {"reaching": 2}}
    with pytest.raises(ValueError, match="beside"):
        load_experiment(PLANAR, ["tasks.reach.evaluation.beside=-1"])


def test_a_real_robot_has_no_twin_a_simulated_one_and_the_planar_arm_have():
    class World:
        def __init__(self, state):
            self.state = state

        def fetch(self):
            return self.state

    robot = load_experiment(JAMES)
    assert not has_twin(robot, World(None)) and not has_twin(robot, None)  # a real robot's world gives no state
    assert has_twin(robot, World(b"state"))
    assert has_twin(load_experiment(PLANAR), None)


@pytest.mark.slow
def test_a_curve_beside_the_run_leaves_its_samples_and_gives_the_points_the_run_would_measure(tmp_path):
    itself, beside = tmp_path / "itself", tmp_path / "beside"
    planar_run(itself, [*SMALL, "tasks.reach.evaluation.every=1"])
    planar_run(beside, [*SMALL, "tasks.reach.evaluation.every=4", "tasks.reach.evaluation.beside=1"])
    untimed = [[r[:3] + r[4:] for r in comparable_rows(run / "samples.sqlite")] for run in (beside, itself)]
    assert untimed[0] == untimed[1]  # the steps, but not when: the run's own trials took robot time
    assert sorted(reached(beside)) == [0, 1, 2, 3, 4]
    assert reached(beside) == reached(itself)
    for epoch in (1, 2, 3):  # the twin's trials in the epoch's eval file, as the run writes its own
        with np.load(eval_file(beside, "reach", epoch)) as got, np.load(eval_file(itself, "reach", epoch)) as want:
            assert set(got.files) == set(want.files) and np.array_equal(got["paths"], want["paths"], equal_nan=True)
    assert (beside / "beside.log").exists() and not (itself / "beside.log").exists()


@pytest.mark.slow
def test_a_resumed_runs_points_beside_it_are_the_uninterrupted_runs(tmp_path):
    """The arm's noise makes every trial depend on what the twin did before: a resumed run's twin reaches at every
    due epoch again from the first, so the points come out as in the run that was not interrupted."""
    sets = [*SMALL, "planar.noise_px=0.5", "tasks.reach.evaluation.every=4", "tasks.reach.evaluation.beside=1"]
    whole, out = tmp_path / "whole", tmp_path / "run"
    planar_run(whole, sets)
    with pytest.raises(Stopped):
        planar_run(out, sets, stop_at=3)
    assert 0 in reached(out) and set(reached(out)) <= {0, 1, 2}  # 1 and 2: as far as the twin got before the stop
    planar_run(out, sets, resume=True)
    assert reached(out) == reached(whole) and sorted(reached(out)) == [0, 1, 2, 3, 4]


@pytest.mark.slow
def test_confsm_run_james_with_a_curve_beside_it_stores_the_samples_of_the_run_without(tmp_path):
    """The main job's robot: the twin is an embedded simulator of its own; the run's lockstep world, and so
    every sample, is as without it."""
    small = [
        "--set=epochs=2",
        "--set=steps_per_epoch=5",
        "--set=iterations=200",
        "--set=tasks.reach.evaluation.targets=4",
        "--set=tasks.reach.evaluation.every=2",
        "--set=figures=false",
    ]
    runs = {}
    for name, extra in (("without", []), ("beside", ["--set=tasks.reach.evaluation.beside=1"])):
        out = tmp_path / name
        run = helpers.confsm("run", str(JAMES), "--out", str(out), *small, *extra, timeout=240)
        assert run.finish() == 0, run.seen[-30:]
        runs[name] = out, run.seen
    (without, _), (beside, said) = runs["without"], runs["beside"]
    digest = [hashlib.sha256(repr(comparable_rows(r / "samples.sqlite")).encode()).digest() for r in (without, beside)]
    assert digest[0] == digest[1]
    assert sorted(reached(without)) == [0, 2] and sorted(reached(beside)) == [0, 1, 2]
    assert {e: v for e, v in reached(beside).items() if e != 1} == reached(without)
    assert any("held-out evaluation of reach beside the run, epoch 1: reach error" in line for line in said)
