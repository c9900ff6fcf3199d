"""The epoch loop end to end on the planar arm: run folder, evaluators, replay, resume after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from confsm.config import ExperimentConfig, load_experiment
from confsm.envs.planar import make_planar_envs
from confsm.run.experiment import make_learners, run_experiment
from confsm.run.store import SampleStore, checkpoint_path, load_checkpoint
from drivers import config as _config
from tests.helpers import explore
from tests.test_store import same

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"


def two_task_config(**top):
    data = yaml.safe_load(PLANAR.read_text())
    data["tasks"]["fast"] = {
        **data["tasks"]["reach"],
        "interval": 0.2,
        "steps_per_epoch": 12,
        "exploration": {"mode": "passive"},
    }
    data.update(top)
    return _config.from_dict(ExperimentConfig, data, source=str(PLANAR))


@pytest.mark.slow
def test_run_writes_store_metrics_checkpoints_and_figures(tmp_path):
    cfg = two_task_config(epochs=3, steps_per_epoch=8, iterations=100)
    calls = []

    def evaluator(learner, env, epoch):
        calls.append((learner.name, epoch))
        env.move_to(np.array([-20.0, 30.0]))  # the run must put the arm back
        return {"probe": float(epoch), "name": learner.name}

    envs = make_planar_envs(cfg)
    metrics = run_experiment(cfg, envs, tmp_path / "run", progress=False, evaluators=[evaluator])
    run = tmp_path / "run"
    lines = [json.loads(t) for t in (run / "metrics.jsonl").read_text().splitlines()]
    assert lines == metrics and [m["epoch"] for m in lines] == [0, 1, 2, 3]
    assert sorted(calls) == sorted((n, e) for n in ("reach", "fast") for e in range(4))
    first = lines[0]["tasks"]["reach"]
    assert first["samples"] == 0 and first["control_confidence"] == 0.0 and first["probe"] == 0.0
    last = lines[-1]["tasks"]
    assert last["reach"]["samples"] == 24 and last["fast"]["samples"] == 36
    assert last["fast"]["s_space_steps"] == 0  # passive
    assert last["reach"]["us_per_iteration"] > 0 and last["reach"]["loss_psi"] is not None
    with SampleStore(run / "samples.sqlite") as st:
        assert st.count("reach") == 24 and st.count("fast") == 36
        rows = st.records("fast")
    times = [r.time for r in rows if r.epoch == 1]
    np.testing.assert_allclose(np.diff(times), 0.2)  # the fast task paces at its own interval
    for e in range(4):
        assert load_checkpoint(checkpoint_path(run / "checkpoints", e))["epoch"] == e
    with np.load(run / "confidence.npz") as z:
        assert z["reach.control"].shape == (4, 8, 8) and list(z["fast.epochs"]) == [0, 1, 2, 3]
    for f in ("fig5_confidence_maps_reach.png", "fig5_s_space_fast.png", "confidence_reach.png"):
        assert (run / f).stat().st_size > 1000
    saved = _config.from_dict(ExperimentConfig, yaml.safe_load((run / "config.yaml").read_text()))
    assert _config.to_dict(saved) == _config.to_dict(cfg)
    # exploration goes on from where the evaluator found the arm, not from its probe pose
    assert not np.allclose(envs["reach"].joint_positions(), [-20.0, 30.0])
    with pytest.raises(FileExistsError):
        run_experiment(cfg, make_planar_envs(cfg), run, progress=False)


@pytest.mark.slow
def test_replaying_stored_steps_gives_back_the_confidence_exactly(tmp_path):
    cfg = load_experiment(PLANAR, ["epochs=2", "steps_per_epoch=15", "iterations=300"])
    run_experiment(cfg, make_planar_envs(cfg), tmp_path, progress=False)
    after1 = load_checkpoint(checkpoint_path(tmp_path / "checkpoints", 1))
    after2 = load_checkpoint(checkpoint_path(tmp_path / "checkpoints", 2))
    learner = make_learners(cfg)["reach"]
    learner.load_state_dict(after1["tasks"]["reach"])
    with SampleStore(tmp_path / "samples.sqlite") as st:
        rows = st.records("reach", min_epoch=2)
    assert len(rows) == 15
    for rec in rows:
        stored = (rec.c_control, rec.c_prediction)
        learner.apply(rec)
        assert (rec.c_control, rec.c_prediction) == stored
    np.testing.assert_array_equal(learner.control.values, after2["tasks"]["reach"]["control"].numpy())
    np.testing.assert_array_equal(learner.prediction.values, after2["tasks"]["reach"]["prediction"].numpy())
    assert learner.control_global.value == after2["tasks"]["reach"]["control_global"]
    changed = load_experiment(PLANAR, ["epochs=2", "steps_per_epoch=15", "iterations=301"])
    with pytest.raises(ValueError, match="differs from this config"):
        run_experiment(changed, make_planar_envs(changed), tmp_path, resume=True, progress=False)


CHILD = """
import sys, time
sys.path.insert(0, {root!r})
from confsm.config import load_experiment
from confsm.run.experiment import run_experiment
from confsm.envs.planar import PlanarArm, make_planar_envs

class SlowArm(PlanarArm):
    def step(self, u):
        time.sleep(0.03)  # a robot taking its time, so the kill lands inside an epoch
        return super().step(u)

cfg = load_experiment({cfg!r}, {overrides!r})
envs = {{n: SlowArm(e.cfg, seed=1, interval=1.0) for n, e in make_planar_envs(cfg).items()}}
run_experiment(cfg, envs, {out!r}, progress=False)
"""


def stored_steps(db: Path, epoch: int) -> int:
    import sqlite3

    if not db.exists():
        return 0
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute("SELECT COUNT(*) FROM samples WHERE epoch = ?", (epoch,)).fetchone()[0]
    except sqlite3.OperationalError:  # the table is not created yet
        return 0
    finally:
        con.close()


@pytest.mark.slow
def test_resume_after_sigkill_mid_epoch_keeps_every_sample(tmp_path):
    overrides = ["epochs=3", "steps_per_epoch=20", "iterations=200"]
    out = tmp_path / "run"
    code = CHILD.format(root=str(ROOT), cfg=str(PLANAR), overrides=overrides, out=str(out))
    child = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while stored_steps(out / "samples.sqlite", 2) < 5:
            assert child.poll() is None, child.stderr.read()
            assert time.monotonic() < deadline, "the child took no steps of epoch 2 in time"
            time.sleep(0.005)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stderr.close()
    with SampleStore(out / "samples.sqlite") as st:
        before = st.records()
    killed_at = sum(r.epoch == 2 for r in before)
    assert 5 <= killed_at < 20  # mid-epoch
    cfg = load_experiment(PLANAR, overrides)
    metrics = run_experiment(cfg, make_planar_envs(cfg), out, resume=True, progress=False)
    assert [m["epoch"] for m in metrics] == [0, 1, 2, 3]
    with SampleStore(out / "samples.sqlite") as st:
        after = st.records()
    assert len(after) == 60
    assert all(same(a, b) for a, b in zip(before, after, strict=False))  # every committed row, unchanged
    for e in (1, 2, 3):
        assert sorted(r.step for r in after if r.epoch == e) == list(range(20))
    assert metrics[2]["tasks"]["reach"]["epoch_steps"] == 20  # replayed + new steps of the interrupted epoch
    assert (out / "fig5_confidence_maps.png").exists()
    # resuming a finished run only rewrites its figures
    again = run_experiment(cfg, make_planar_envs(cfg), out, resume=True, progress=False)
    assert again == metrics


@pytest.mark.parametrize(
    "override, field, expected",
    [
        ("tasks.reach.exploration.goal=nearest", "tasks.reach.exploration.goal", "'most_confident_neighbour'"),
        ("tasks.reach.confidence.grid=[8]", "tasks.reach", "2 cell counts"),
        ("tasks.reach.network.eta=fast", "tasks.reach.network.eta", "float"),
        ("tasks.reach.exploration.goal=fixed", "tasks.reach.exploration", "goal_state"),
    ],
)
def test_bad_experiment_config_names_file_field_and_expectation(override, field, expected):
    with pytest.raises(_config.ConfigError) as e:
        load_experiment(PLANAR, [override])
    assert str(PLANAR) in str(e.value) and field in str(e.value) and expected in str(e.value)


def test_paper_values_are_the_defaults():
    cfg = load_experiment(ROOT / "configs/experiments/james_literal.yaml")  # the paper's rule, as written
    t = cfg.tasks["reach"]
    assert (cfg.epochs, cfg.steps_per_epoch, cfg.iterations, cfg.dt) == (20, 30, 10000, 1.0)
    assert (t.network.hidden, t.network.eta, t.network.tau, t.network.init_range) == (100, 0.05, 1.0, 1.0)
    assert (t.motor.low, t.motor.high, t.motor.gain, t.confidence.alpha) == (-0.5, 0.5, 10.0, 0.1)
    assert t.exploration.goal == "most_confident_neighbour" and t.confidence.grid == [8, 8]
    ex = t.exploration
    assert not ex.score_only_u_space and not ex.skip_clipped and ex.give_up_after_clipped == 0
    assert load_experiment(ROOT / "configs/experiments/james_passive.yaml").tasks["reach"].exploration.mode == "passive"


def test_a_run_folder_has_one_writer(tmp_path):
    """A second process resuming a run that is still going would interleave its steps: it is refused."""
    import fcntl

    from confsm.run.folder import LOCK

    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / LOCK, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running confsm would hold it
        cfg = load_experiment(PLANAR, ["epochs=1", "steps_per_epoch=2", "iterations=1"])
        with pytest.raises(RuntimeError, match="in use by another process"):
            run_experiment(cfg, make_planar_envs(cfg), tmp_path, progress=False)


class CountingArm:
    """A planar arm that counts its steps; each step first waits (bounded) for `gate()`, so that a
    side task surely moves while this one learns, whatever the thread scheduling."""

    def __init__(self, arm):
        self.arm, self.steps, self.gate = arm, 0, None
        self.state_dim, self.motor_dim = arm.state_dim, arm.motor_dim

    def step(self, u):
        deadline = time.monotonic() + 10.0
        while self.gate is not None and not self.gate():
            assert time.monotonic() < deadline, "the side task never moved"
            time.sleep(0.001)
        self.steps += 1
        return self.arm.step(u)

    def __getattr__(self, name):
        return getattr(self.arm, name)


def staged_config(waiting: str):
    data = yaml.safe_load(PLANAR.read_text())
    reach = data["tasks"].pop("reach")
    data["tasks"]["fix"] = {**reach, "exploration": {"goal": "fixed", "goal_state": [160.0, 120.0]}}
    data["tasks"]["reach"] = {**reach, "after": "fix", "waiting": waiting}
    data.update(epochs=2, steps_per_epoch=6, iterations=50)
    return _config.from_dict(ExperimentConfig, data, source=str(PLANAR))


@pytest.mark.slow
@pytest.mark.parametrize("waiting", ["hold", "babble"])
def test_stages_learn_in_turn_while_the_earlier_task_serves(tmp_path, waiting):
    cfg = staged_config(waiting)
    assert cfg.total_epochs == 4 and cfg.task_epoch("reach", 2) == 0 and cfg.task_epoch("fix", 3) is None
    calls = []

    def evaluator(learner, env, epoch):
        calls.append((learner.name, epoch))
        return {}

    envs = {n: CountingArm(a) for n, a in make_planar_envs(cfg).items()}
    fix, reach = envs["fix"], envs["reach"]
    if waiting == "hold":  # reach steps only in its stage: each waits until fix served beyond its 12 steps
        reach.gate = lambda: fix.steps > 12
    else:  # fix's steps wait until reach babbled
        fix.gate = lambda: reach.steps > 0
    lines = run_experiment(cfg, envs, tmp_path, progress=False, evaluators=[evaluator])
    assert [m["epoch"] for m in lines] == [0, 1, 2, 3, 4]
    own = {n: [(m["epoch"], m["tasks"][n]["task_epoch"]) for m in lines if n in m["tasks"]] for n in cfg.tasks}
    assert own == {"fix": [(0, 0), (1, 1), (2, 2)], "reach": [(2, 0), (3, 1), (4, 2)]}
    assert calls == [("fix", 0), ("fix", 1), ("fix", 2), ("reach", 0), ("reach", 1), ("reach", 2)]
    with SampleStore(tmp_path / "samples.sqlite") as st:
        assert {r.epoch for r in st.records("fix")} == {1, 2} and st.count("fix") == 12
        assert {r.epoch for r in st.records("reach")} == {3, 4} and st.count("reach") == 12
    last = lines[-1]["tasks"]["reach"]
    # babbling leaves reach wherever its thread got to (timing): its steps may all leave the view
    if last["valid_samples"] or waiting == "hold":
        assert last["us_per_iteration"] > 0
    else:
        assert last["us_per_iteration"] is None  # nothing valid to learn from: no iteration timed
    if waiting == "hold":
        assert fix.steps > 12 and reach.steps == 12  # fix served while reach learned; reach held before
    else:
        assert reach.steps > 12  # it babbled, unrecorded, while fix learned


def test_a_cycle_of_stages_is_refused():
    data = yaml.safe_load(PLANAR.read_text())
    reach = data["tasks"]["reach"]
    fixed = {"goal": "fixed", "goal_state": [160.0, 120.0]}
    data["tasks"] = {n: {**reach, "after": other, "exploration": fixed} for n, other in (("a", "b"), ("b", "a"))}
    with pytest.raises(_config.ConfigError, match="cycle"):
        _config.from_dict(ExperimentConfig, data, source=str(PLANAR))


def test_a_task_that_keeps_losing_its_state_goes_home(tmp_path):
    cfg = load_experiment(PLANAR, ["epochs=1", "steps_per_epoch=7", "iterations=10", "tasks.reach.home_after_lost=3"])
    arm = make_planar_envs(cfg)["reach"]
    home, moves = arm.joint_positions(), []

    class Blind(CountingArm):
        """Never sees the marker; records where it is sent home to."""

        def observe(self):
            return None

        def step(self, u):
            tr = super().step(u)
            tr.s = tr.s_next = None
            return tr

        def move_to(self, q):
            moves.append((self.steps, np.array(q)))
            self.arm.move_to(q)

    run_experiment(cfg, {"reach": Blind(arm)}, tmp_path, progress=False)
    assert [k for k, _ in moves] == [3, 6]  # after every third unseen state in a row
    for _, q in moves:
        np.testing.assert_array_equal(q, home)


# --- issue #16: the redundant-arm options -----------------------------------------------------------
ARM7 = "configs/experiments/arm7_passive.yaml"


def _drive(cfg, n, seed=3, learn_every=0):
    from confsm.core.learner import TaskLearner

    env = make_planar_envs(cfg)["reach"]
    lr = TaskLearner("reach", cfg.tasks["reach"], seed)
    explore(env, lr, n, learn_every)
    return env, lr


@pytest.mark.slow
def test_posture_context_models_train_on_the_postures():
    cfg = load_experiment(ARM7, ["tasks.reach.network.context=posture"])
    _, lr = _drive(cfg, 40)
    assert len(lr._q) == lr.n_samples == 40
    before = lr.models.losses(*lr.samples(), np.array(lr._q))["phi"]
    lr.learn(2000)
    assert lr.models.losses(*lr.samples(), np.array(lr._q))["phi"] < before
    assert lr.models.control(np.zeros(2), np.zeros(2), q=np.zeros(7)).shape == (7,)


def test_local_linear_model_recovers_a_linear_map():
    from confsm.config import NetworkConfig
    from confsm.core.learner import LocalLinearModels

    rng = np.random.default_rng(0)
    j = rng.normal(size=(2, 3))
    m = LocalLinearModels(-np.ones(3) * 5, np.ones(3) * 5, -np.ones(3), np.ones(3), NetworkConfig(neighbours=50))
    u = rng.uniform(-5, 5, (200, 3))
    m.fit(np.zeros((200, 2)), u, u @ j.T, rng.uniform(-1, 1, (200, 3)), 0, rng)
    assert np.allclose(m.jacobian(np.zeros(3)), j, atol=0.02)
    ds = np.array([0.3, -0.2])
    u_hat = m.control(np.zeros(2), ds, q=np.zeros(3))
    assert np.abs(u_hat).max() <= 5 + 1e-9
    assert np.allclose(j @ u_hat, ds, atol=0.05)  # the damped pseudo-inverse reaches ds


def test_best_arm7_variant_explores_in_episodes_and_scores_by_prediction():
    cfg = load_experiment("configs/experiments/arm7_confsm_best.yaml")
    env, lr = _drive(cfg, 120)
    assert len(lr.memory) == 120  # every posture reached is remembered
    assert lr.n_samples < 120  # returns to an episode start are counted, not learned from
    env2, lr2 = _drive(cfg, 300, learn_every=50)
    assert lr2.metrics()["s_space_steps"] > 0 and lr2.control.mean() > 0  # C grows, S-space steps happen
    errors = []
    for target in env2.workspace_targets(20, seed=1):
        env2.move_to(np.zeros(7))
        lr2.reach(env2, target, 25)
        errors.append(np.linalg.norm(env2.project(env2.joint_positions()) - target))
    assert np.median(errors) < 0.08


@pytest.mark.slow
@pytest.mark.parametrize("field, value, why", [("s", "[NaN, 3.0]", "not finite"), ("u", "[1e308, 0.0]", "outside")])
def test_a_resume_refuses_a_stored_row_no_step_of_this_run_could_give(tmp_path, field, value, why):
    """A row written by another hand after the last checkpoint (NaN, or finite and absurd) is refused in one
    line naming it, before anything trains on it."""
    from confsm.run.folder import RunFolderError

    overrides = ["epochs=1", "steps_per_epoch=5", "iterations=20"]
    cfg = load_experiment(PLANAR, overrides)
    run_experiment(cfg, make_planar_envs(cfg), tmp_path, progress=False)
    import sqlite3

    con = sqlite3.connect(tmp_path / "samples.sqlite")
    with con:
        row = con.execute("SELECT * FROM samples ORDER BY id DESC LIMIT 1").fetchone()
        cols = [r[1] for r in con.execute("PRAGMA table_info(samples)")]
        new = dict(zip(cols, row, strict=True), id=None, epoch=2, step=0)
        new[field] = value
        con.execute(f"INSERT INTO samples VALUES ({', '.join('?' * len(cols))})", [new[c] for c in cols])
    con.close()
    cfg2 = load_experiment(PLANAR, ["epochs=2", *overrides[1:]])
    with pytest.raises(RunFolderError, match=rf"sample reach/2/0: field {field} is {why}"):
        run_experiment(cfg2, make_planar_envs(cfg2), tmp_path, resume=True, progress=False)


@pytest.mark.slow
def test_a_run_whose_fits_keep_diverging_stops_and_says_why(tmp_path):
    """At a rate where every fit diverges (weights left unchanged), the run stops after
    `network.diverged_fits_stop` epochs in a row, naming the task, instead of storing samples for nothing."""
    from confsm.core.errors import TrainingDiverged

    sets = ["epochs=6", "steps_per_epoch=10", "iterations=50", "tasks.reach.network.eta=1000000.0"]
    sets.append("tasks.reach.network.divergence_retries=0")
    cfg = load_experiment(PLANAR, sets)
    with pytest.raises(TrainingDiverged, match="task reach: training diverged at every rate in 3 fits in a row"):
        run_experiment(cfg, make_planar_envs(cfg), tmp_path / "run", progress=False)
    with SampleStore(tmp_path / "run" / "samples.sqlite") as st:
        assert st.count("reach") == 30  # three epochs' steps kept; the third fit stopped the run
    done = subprocess.run(
        [sys.executable, "-m", "confsm.cli", "run", str(PLANAR), "--out", str(tmp_path / "cli")]
        + [f"--set={s}" for s in sets],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("confsm: task reach: training diverged")
    assert "Traceback" not in done.stderr
