"""Own environments are first-class (issue 23): an `environment:` factory of the user's runs from the CLI,
one transition type carries every field an option reads, an option or evaluator the environment cannot
serve is refused at start in one line, evaluators are named in config, and a robot evaluates only on a
held-out set of its own body, on as many trials as `evaluation.targets` asks.

The user's arm is the one of docs/adding-an-environment.md, written from that page into a folder outside
the repository.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from confsm.compose import find_heldouts, open_environments, resolve_robot
from confsm.config import load_experiment
from confsm.core.env import Transition
from confsm.evaluation.heldout import HeldOut, heldout_path, load_heldouts
from confsm.evaluation.metrics import HeldOutEvaluator, make_evaluators
from confsm.run.experiment import run_experiment
from drivers.config import ConfigError
from drivers.robot import load_robot

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs/adding-an-environment.md"
JAMES = ROOT / "configs/experiments/james_active.yaml"
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
TINY = ["epochs=1", "steps_per_epoch=10", "iterations=50"]

# Arms that cannot serve what the doc's experiment asks for (a second user module beside myarm.py).
BLIND = '''
import numpy as np
import myarm


class BlindArm(myarm.TwoLinkArm):
    """The doc's arm declaring nothing: no posture in its transitions, no workspace."""

    capabilities = frozenset()


class Bare:
    """Not an Environment: the methods of one, but no `capabilities`."""

    state_dim = motor_dim = 2

    def observe(self):
        return np.zeros(2)

    def step(self, u):
        raise AssertionError("never stepped: refused at start")

    def joint_positions(self):
        return np.zeros(2)

    def move_to(self, q):
        pass

    def close(self):
        pass


def make(exp, exp_path):
    return {n: BlindArm(t.joint_low, t.joint_high, exp.interval(n)) for n, t in exp.tasks.items()}


def bare(exp, exp_path):
    return {n: Bare() for n in exp.tasks}
'''


def doc_files() -> dict[str, str]:
    """The files the walk-through writes: each fenced block after a `<!-- file: NAME -->` line."""
    return dict(re.findall(r"<!-- file: (\S+) -->\n```\w*\n(.*?)```", DOC.read_text(), re.S))


@pytest.fixture
def arm(tmp_path, monkeypatch):
    """The doc's `myarm.py` and `myarm.yaml` (and BLIND's `blindarm.py`) in a folder on sys.path; the path
    of the experiment."""
    folder = tmp_path / "arm"
    folder.mkdir()
    for name, text in {**doc_files(), "blindarm.py": BLIND}.items():
        (folder / name).write_text(text)
    monkeypatch.syspath_prepend(str(folder))
    yield folder / "myarm.yaml"
    for module in ("myarm", "blindarm"):
        sys.modules.pop(module, None)


def one_line(e: pytest.ExceptionInfo, *parts: str) -> str:
    msg = str(e.value)
    assert "\n" not in msg and all(p in msg for p in parts), msg
    return msg


# --- 1. any factory from the CLI ------------------------------------------------------------------------
def test_a_factory_without_a_robot_has_no_robot_config_and_its_own_heldout_name(arm):
    exp = load_experiment(arm, TINY)
    for embedded in (True, False):  # `confsm run`, `confsm learn`
        assert resolve_robot(exp, arm, [], embedded) is None  # was: TypeError on `exp_path.parent / None`
    assert heldout_path(exp, arm, "reach") == arm.parent / "heldout" / "myarm_make_reach.npz"


@pytest.mark.slow
def test_the_walkthrough_runs_from_a_module_outside_the_repo(arm, tmp_path):
    """Steps 4 to 6 of docs/adding-an-environment.md as subprocesses, from another folder, with tiny epochs:
    a first run, a comparison against a baseline (which builds the held-out set first) and a report."""
    doc = DOC.read_text()
    for command in (
        "confsm run myarm.yaml --out runs/first",
        "confsm report runs/second",
        "confsm compare myarm.yaml --arms passive,active,motor_babbling,goal_babbling",
    ):
        assert command in doc, command
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(arm.parent), os.environ.get("PYTHONPATH", "")])}
    tiny = [a for s in TINY for a in ("--set", s)]

    def confsm(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, "-m", "confsm.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=240
        )
        assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
        return done.stdout + done.stderr

    out = confsm("run", str(arm), "--out", "runs/first", *tiny)
    assert "no held-out metrics" in out and "workspace reaching error" in out
    last = json.loads((cwd / "runs/first/metrics.jsonl").read_text().splitlines()[-1])["tasks"]["reach"]
    assert last["workspace_reach_error"] >= 0 and last["home_reach_error"] >= 0  # the doc's own evaluator

    confsm("compare", str(arm), "--arms", "passive,motor_babbling", "--seeds", "1", "--out", "cmp", *tiny)
    assert (arm.parent / "heldout/myarm_make_reach.npz").exists()  # compare built the set on the arm
    md = (cwd / "cmp/compare.md").read_text()
    assert "| motor_babbling |" in md and "Samples to reach `passive`" in md

    run = cwd / "cmp/runs/motor_babbling/seed_0"
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["tasks"]["reach"]
    assert last["heldout_reach_error"] is not None and last["workspace_reach_error"] is not None
    confsm("report", str(run))
    assert "heldout_reach.png" in (run / "report.md").read_text()


# --- 2. one transition type -----------------------------------------------------------------------------
def test_the_transition_declares_every_field_an_option_reads():
    from confsm.envs.planar import PostureTransition

    assert {"q", "q_next", "unconfirmed"} <= {f.name for f in dataclasses.fields(Transition)}
    assert PostureTransition is Transition
    tr = Transition(None, None, np.zeros(2), np.zeros(2), False, 0.0)
    assert tr.q is None and tr.q_next is None and tr.unconfirmed is None


@pytest.mark.slow
def test_the_posture_options_run_on_a_plain_transition(arm, tmp_path):
    over = [*TINY, "epochs=2", "tasks.reach.network.context=posture", "tasks.reach.exploration.memory_start=true"]
    exp = load_experiment(arm, [*over, "tasks.reach.exploration.episode_steps=4", "tasks.reach.evaluation.kind=[]"])
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, arm, [], True, stack)
        threads = envs.threads
        lines = run_experiment(exp, envs, tmp_path / "run", progress=False, threads=threads)
    assert lines[-1]["tasks"]["reach"]["samples"] == 20 and lines[-1]["tasks"]["reach"]["loss_phi"] is not None


# --- 3. what an environment cannot serve is refused at start --------------------------------------------
@pytest.mark.parametrize(
    "option, field",
    [
        ("network.context=posture", "tasks.reach.network.context"),
        ("exploration.memory_start=true", "tasks.reach.exploration.memory_start"),
        ("exploration.episode_steps=5", "tasks.reach.exploration.episode_steps"),
        ("exploration.mode=motor_babbling", "tasks.reach.exploration.mode"),
        ("exploration.mode=goal_babbling", "tasks.reach.exploration.mode"),
    ],
)
def test_an_option_needing_the_posture_is_refused_on_an_arm_without_it(arm, option, field):
    exp = load_experiment(arm, ["environment=blindarm:make", "tasks.reach.evaluation.kind=[]", f"tasks.reach.{option}"])
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, arm, [], True, stack)
    one_line(e, str(arm), f"field '{field}'", "declaring 'posture'", "BlindArm, which declares []")


def test_an_object_that_is_not_an_environment_is_refused(arm):
    exp = load_experiment(arm, ["environment=blindarm:bare", "tasks.reach.evaluation.kind=[]"])
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, arm, [], True, stack)
    one_line(e, "field 'environment'", "confsm.core.env.Environment", "Bare has no ['capabilities']")


# --- 4. evaluators named in config ----------------------------------------------------------------------
def test_evaluators_are_named_in_config_built_in_and_own(arm):
    exp = load_experiment(arm, TINY)  # kind: [heldout, workspace, myarm:HomeReach]
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, arm, [], True, stack)
        evaluators = make_evaluators(exp, {}, envs)
        assert [type(e).__name__ for e in evaluators] == ["WorkspaceEvaluator", "HomeReach"]  # no held-out set yet
    planar = load_experiment(PLANAR, ["tasks.reach.evaluation.kind=heldout"])
    sets = {"reach": HeldOut.load(ROOT / "configs/experiments/heldout/planar_reach.npz")}
    assert [type(e) for e in make_evaluators(planar, sets, {})] == [HeldOutEvaluator]


def test_an_evaluator_serves_only_the_tasks_naming_it(arm):
    from confsm.core.learner import TaskLearner
    from confsm.evaluation.metrics import ForTasks

    exp = load_experiment(arm, [*TINY, "tasks.reach.evaluation.kind=myarm:HomeReach"])
    exp.tasks["other"] = dataclasses.replace(
        exp.tasks["reach"], evaluation=dataclasses.replace(exp.tasks["reach"].evaluation, kind=[])
    )
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, arm, [], True, stack)
        (ev,) = make_evaluators(exp, {}, envs)
        assert isinstance(ev, ForTasks)
        assert "home_reach_error" in ev(TaskLearner("reach", exp.tasks["reach"]), envs["reach"], 0)
        assert ev(TaskLearner("other", exp.tasks["other"]), envs["other"], 0) == {}


def test_the_workspace_evaluator_is_refused_on_an_arm_it_cannot_serve(arm):
    # The planar arm seen by its camera: workspace targets are hand points, its states pixels (it used to
    # give no workspace metrics at all, silently).
    exp = load_experiment(PLANAR, ["tasks.reach.evaluation.workspace_targets=5"])
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, PLANAR, [], True, stack)
    one_line(e, str(PLANAR), "field 'tasks.reach.evaluation.kind'", "declaring 'workspace'", "PlanarArm declares")
    # an own evaluator's `requires` likewise
    exp = load_experiment(arm, ["environment=blindarm:make", "tasks.reach.evaluation.kind=myarm:HomeReach"])
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, arm, [], True, stack)
    one_line(e, "evaluator myarm:HomeReach", "BlindArm declares []")
    import blindarm  # and through the Python API: make_evaluators checks too

    with pytest.raises(ConfigError, match="declaring 'workspace'"):
        make_evaluators(exp, {}, blindarm.make(exp, arm))


@pytest.mark.parametrize(
    "kind, expected",
    [
        ("no_such_module:Eval", "an evaluator: an importable 'package.module:Class'"),
        ("json:dumps", "a subclass of confsm.evaluation.metrics.Evaluator"),
    ],
)
def test_an_evaluator_that_does_not_load_is_refused_at_start(arm, kind, expected):
    exp = load_experiment(arm, [f"tasks.reach.evaluation.kind={kind}"])
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, arm, [], True, stack)
    one_line(e, str(arm), "field 'tasks.reach.evaluation.kind'", expected)


# --- 5. a robot evaluates on a set of its own, on `targets` trials --------------------------------------
HARDWARE = ["robot=../robots/james_hardware.yaml", "robot_overrides=[]"]


def test_a_real_robot_does_not_evaluate_on_the_simulators_set(caplog):
    exp = load_experiment(JAMES, HARDWARE)
    with caplog.at_level(logging.WARNING, logger="confsm"):
        assert find_heldouts(exp, JAMES) == {}
    (line,) = [r.getMessage() for r in caplog.records]
    assert "james_reach_rest.npz was built on a simulator, not on real robot james" in line and "\n" not in line
    assert "tasks.reach.evaluation.heldout" in line
    assert set(find_heldouts(load_experiment(JAMES), JAMES)) == {"reach"}  # the simulator keeps it


def test_a_real_robot_evaluates_on_its_own_set(tmp_path, caplog):
    ho = HeldOut.load(ROOT / "configs/experiments/heldout/james_reach_rest.npz")
    ho.meta["built_on"] = {"robot": "james", "simulator": None}
    ho.save(tmp_path / "james_hw_reach.npz")
    exp = load_experiment(JAMES, [*HARDWARE, f"tasks.reach.evaluation.heldout={tmp_path / 'james_hw_reach.npz'}"])
    with caplog.at_level(logging.WARNING, logger="confsm"):
        assert set(find_heldouts(exp, JAMES)) == {"reach"}
    assert not caplog.records
    # ... and the simulator not on the real robot's
    sim = load_experiment(JAMES, [f"tasks.reach.evaluation.heldout={tmp_path / 'james_hw_reach.npz'}"])
    assert find_heldouts(sim, JAMES) == {}


def test_which_body_a_set_belongs_to():
    from confsm.evaluation.heldout import foreign_heldout

    sim, real = load_robot(ROOT / "configs/robots/james.yaml"), load_robot(ROOT / "configs/robots/james_hardware.yaml")
    icub = load_robot(ROOT / "configs/robots/icub.yaml")

    def built(robot, simulator):
        return HeldOut("t", *[np.zeros((1, 2))] * 7, meta={"built_on": {"robot": robot, "simulator": simulator}})

    legacy = HeldOut("t", *[np.zeros((1, 2))] * 7)
    assert foreign_heldout(legacy, sim) is None and foreign_heldout(legacy, icub) is None
    assert foreign_heldout(legacy, real) == "built on a simulator, not on real robot james"
    assert foreign_heldout(built("james", "james"), sim) is None
    assert foreign_heldout(built("renamed", "james"), sim) is None  # a simulator is its model
    assert foreign_heldout(built("james", "james"), icub) == "built on simulator james, not on simulator icub"
    assert foreign_heldout(built("james", None), real) is None
    assert foreign_heldout(built("other", None), real) == "built on real robot other, not on real robot james"
    assert foreign_heldout(built("james", None), sim) == "built on real robot james, not on simulator james"


def test_evaluation_targets_is_honoured_or_refused():
    full = load_heldouts(load_experiment(JAMES), JAMES)["reach"]
    two = find_heldouts(load_experiment(JAMES, ["tasks.reach.evaluation.targets=2"]), JAMES)["reach"]
    assert len(two.targets) == 2 and np.array_equal(two.targets, full.targets[:2])  # a spread-out prefix
    assert np.array_equal(two.start_q, full.start_q[:2]) and np.array_equal(two.states, full.states)
    with pytest.raises(ConfigError) as e:
        find_heldouts(load_experiment(JAMES, ["tasks.reach.evaluation.targets=20"]), JAMES)
    one_line(e, str(JAMES), "field 'tasks.reach.evaluation.targets'", "at most 16", "james_reach_rest.npz")
