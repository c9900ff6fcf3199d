"""Baselines at their authors' settings (issues #16, #26): the model, the interest model, each mode pinned on a seed."""

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.core.baselines import DiscretizedProgress, NearestNeighbourModel, exploration_noise
from confsm.core.learner import TaskLearner
from confsm.envs.planar import PlanarArm, make_planar_envs
from confsm.evaluation.metrics import WorkspaceEvaluator
from confsm.run.experiment import run_experiment
from confsm.run.folder import saved_world
from tests.helpers import explore
from tests.test_resume_identity import ArmsWorld, samples

EXP = "configs/experiments/arm7_passive.yaml"


def test_inverse_returns_the_posture_of_the_nearest_state():
    m = NearestNeighbourModel(2, 2)
    assert m.inverse(np.zeros(2)) is None
    m.add([1.0, 2.0], [0.0, 0.0])
    m.add([3.0, 4.0], [1.0, 1.0])
    assert np.allclose(m.inverse([0.9, 0.8]), [3.0, 4.0])
    m.add([5.0, 6.0], [0.8, 0.8])  # the tree is rebuilt after a new pair
    assert np.allclose(m.inverse([0.9, 0.8]), [5.0, 6.0])
    assert list(m.nearest([0.0, 0.1], k=2)) == [0, 2]


def _learner(mode, n=150):
    cfg = load_experiment(EXP, [f"tasks.reach.exploration.mode={mode}", "tasks.reach.evaluation.workspace_targets=50"])
    env = PlanarArm(cfg.planar, seed=3)
    lr = TaskLearner("reach", cfg.tasks["reach"], 0)
    explore(env, lr, n)
    return cfg, env, lr


def test_goal_babbling_noise_is_explautos_share_of_the_joint_range():
    cfg = load_experiment(EXP, ["tasks.reach.exploration.mode=goal_babbling"])
    assert np.allclose(exploration_noise(cfg.tasks["reach"]), 12.0)  # 0.1 of +-60 deg
    cfg = load_experiment(EXP, ["tasks.reach.exploration.mode=goal_babbling", "tasks.reach.exploration.nn_noise=3"])
    assert np.allclose(exploration_noise(cfg.tasks["reach"]), 3.0)


def test_motor_babbling_visits_random_postures():
    _, env, lr = _learner("motor_babbling", 60)
    q = np.array(lr.baseline.model._q)
    assert len(q) == 60 and np.all(np.abs(q) <= 60.0)
    assert q.std(0).min() > 20  # uniform in +-60 deg: sd ~35


def test_goal_babbling_jitters_the_nearest_posture():
    _, env, lr = _learner("goal_babbling", 300)
    q = np.array(lr.baseline.model._q)
    steps = np.abs(np.diff(q[10:], axis=0))
    assert 12 < np.median(steps) < 60  # jumps of 12 deg sd around a remembered posture, not a 3 deg walk


def test_discretized_progress_draws_where_competence_changes():
    im = DiscretizedProgress(np.zeros(2), np.ones(2), cells=16, window=10)
    assert im.per_dim == 4 and im.dist_min == pytest.approx(np.hypot(0.25, 0.25))
    goal = np.array([0.1, 0.1])
    for e in np.linspace(0.85, 0.4, 10):  # competence for a goal of cell (0, 0) rising; reached: cells (0, 1-3)
        im.update(goal, goal + [0.0, e])
    assert im.progress()[im.index(goal)] > 0
    rng = np.random.default_rng(0)
    draws = np.array([im.sample(rng) for _ in range(200)])
    assert np.mean(draws[:, 0] < 0.25) > 0.9  # the cells whose competence changed, at temp = 16 cells
    flat = DiscretizedProgress(np.zeros(2), np.ones(2), cells=16, window=10)
    draws = np.array([flat.sample(rng) for _ in range(400)])
    assert np.mean(np.all(draws < 0.25, axis=1)) < 0.2  # no progress anywhere: uniform over the cells


# Each baseline pinned on a fixed seed (arm seed 3, learner seed 0, 300 samples, 50 workspace targets): a change
# of behaviour, wanted or not, shows here.
PINNED = {
    "motor_babbling": [-188.88243800865428, 0.03891658185217013],
    "goal_babbling": [-10121.958724985096, 0.03459416145283819],
    "lp_goal_babbling": [-22781.729920943675, 0.05096595542956926],
}


@pytest.mark.parametrize("mode", sorted(PINNED))
def test_each_baseline_is_pinned_on_a_seed(mode):
    cfg, env, lr = _learner(mode, 300)
    cfg.epochs = 1
    q = np.array(lr.baseline.model._q)
    out = WorkspaceEvaluator(cfg, {"reach": env})(lr, env, 1)
    assert [float(q.sum()), out["workspace_reach_error"]] == pytest.approx(PINNED[mode], rel=1e-9)


def test_goal_babbling_reaches_the_workspace():
    cfg, env, lr = _learner("goal_babbling", 300)
    assert len(lr.baseline.model) == 300
    cfg.epochs = 1
    out = WorkspaceEvaluator(cfg, {"reach": env})(lr, env, 1)
    assert out["workspace_reach_error"] < 0.06
    assert out["workspace_reach_error_noise_free"] == out["workspace_reach_error"]  # one shot: nothing observed
    untrained = TaskLearner("reach", cfg.tasks["reach"], 0)
    assert WorkspaceEvaluator(cfg, {"reach": env})(untrained, env, 1)["workspace_reach_error"] > 0.3


class _Interrupted(Exception):
    """Where the test stops a run (a SIGKILL would leave the run folder as this does)."""


class _Stopping:
    """The arm, stopping the run at its step `at` (1-based; None: never)."""

    def __init__(self, arm: PlanarArm, at: int | None):
        self.arm, self.at, self.count = arm, at, 0

    def step(self, u):
        self.count += 1
        if self.count == self.at:
            raise _Interrupted
        return self.arm.step(u)

    def __getattr__(self, name):
        return getattr(self.arm, name)


def _session(cfg, out, resume=False, at=None):
    """One run session on a fresh arm, its world brought back from the run folder on resume."""
    arms = make_planar_envs(cfg)
    world = ArmsWorld(arms)
    if resume:
        world.load(saved_world(out))
    envs = {n: _Stopping(a, at) for n, a in arms.items()}
    run_experiment(cfg, envs, out, resume=resume, progress=False, world=world)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lp_goal_babbling", "motor_babbling", "active_goal_babbling"])
def test_a_baseline_run_interrupted_and_resumed_is_the_same_run(tmp_path, mode):
    # A baseline commands whole-posture displacements (beyond the U-space box a resume checks the store
    # against), and its memory holds postures the store does not keep: both must survive a resume.
    cfg = load_experiment(
        EXP,
        [
            f"tasks.reach.exploration.mode={mode}",
            "epochs=3",
            "steps_per_epoch=40",
            "tasks.reach.exploration.nn_bootstrap=10",
        ],
    )
    _session(cfg, tmp_path / "reference")
    out = tmp_path / "run"
    with pytest.raises(_Interrupted):
        _session(cfg, out, at=2 * 40 + 7)  # mid epoch 3
    _session(cfg, out, resume=True)
    assert samples(out) == samples(tmp_path / "reference")


def test_figures_are_written_only_where_asked(tmp_path):
    # issue #26 point 5: the end-of-run figures cost a run several times a short algorithm's CPU
    sets = ["tasks.reach.exploration.mode=goal_babbling", "epochs=2", "steps_per_epoch=20"]
    for figures in (True, False):
        cfg = load_experiment(EXP, [*sets, f"figures={str(figures).lower()}"])
        out = tmp_path / str(figures)
        _session(cfg, out)
        assert bool(list(out.glob("*.png"))) is figures
        assert (out / "metrics.jsonl").exists()
