"""Active goal babbling (issue #26): the forward model, its learned joint weights, the switch, and a win on a seed."""

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.core.goal_learner import LocalForwardModel, damped_pinv
from confsm.core.learner import TaskLearner
from confsm.envs.planar import PlanarArm
from confsm.evaluation.metrics import WorkspaceEvaluator
from tests.helpers import explore

EXP = "configs/experiments/arm7_confsm_goal.yaml"


def test_the_forward_model_averages_the_noise_of_its_neighbours():
    rng = np.random.default_rng(0)
    a = np.array([[0.02, -0.01, 0.0], [0.01, 0.03, 0.0]])  # the third joint moves nothing
    q = rng.uniform(-60, 60, (3000, 3))
    s = q @ a.T + rng.normal(0, 0.02, (3000, 2))
    m = LocalForwardModel(np.full(3, -60.0), np.full(3, 60.0), 20, None, learn_weights=True)
    m.fit(q, s, rng)
    probe = rng.uniform(-50, 50, (50, 3))
    err = np.linalg.norm([m.predict(p) - a @ p for p in probe], axis=1)
    assert err.mean() < 0.012  # under the 0.025 of a single noisy observation
    f, j = m.local(np.zeros(3))
    assert np.allclose(j, a, atol=3e-3)
    assert m.w[2] < 0.2 < m.w[0]  # learned: the joint that moves nothing barely counts in the distance


def test_the_model_inverse_reaches_a_goal_on_a_linear_map():
    rng = np.random.default_rng(1)
    a = np.array([[0.02, -0.01, 0.005], [0.01, 0.03, 0.0]])
    q = rng.uniform(-60, 60, (2000, 3))
    m = LocalForwardModel(np.full(3, -60.0), np.full(3, 60.0), 20, None, learn_weights=False)
    m.fit(q, q @ a.T, rng)
    goal = np.array([0.3, -0.2])
    q_star = m.inverse(goal, q[:2], iterations=10)  # steps of at most 10 deg per joint
    assert np.linalg.norm(a @ q_star - goal) < 1e-3
    assert np.allclose(a @ damped_pinv(a) @ goal, goal, atol=1e-3)


def _run(overrides=(), n=300):
    cfg = load_experiment(EXP, ["tasks.reach.evaluation.workspace_targets=60", *overrides])
    env = PlanarArm(cfg.planar, seed=3)
    lr = TaskLearner("reach", cfg.tasks["reach"], 0)
    explore(env, lr, n, learn_every=100)
    cfg.epochs = 1
    return lr, WorkspaceEvaluator(cfg, {"reach": env})(lr, env, 1)


@pytest.mark.slow
def test_confidence_switches_to_s_space_where_the_model_knows_the_arm():
    lr, _ = _run(n=300)
    assert lr.control.values.max() > 0.5  # C rose where the forward model's error is small
    assert 0 < lr.epoch_stats["s_space"] < 300
    lr, _ = _run(["tasks.reach.exploration.s_space=false"], n=300)
    assert lr.epoch_stats["s_space"] == 0


@pytest.mark.slow
def test_it_beats_goal_babbling_at_300_samples_on_a_seed():
    _, mine = _run(n=300)
    cfg = load_experiment(
        EXP, ["tasks.reach.exploration.mode=goal_babbling", "tasks.reach.evaluation.workspace_targets=60"]
    )
    env = PlanarArm(cfg.planar, seed=3)
    gb = TaskLearner("reach", cfg.tasks["reach"], 0)
    explore(env, gb, 300)
    cfg.epochs = 1
    theirs = WorkspaceEvaluator(cfg, {"reach": env})(gb, env, 1)
    assert mine["workspace_reach_error"] < 0.75 * theirs["workspace_reach_error"]
    assert mine["workspace_reach_error_noise_free"] < mine["workspace_reach_error"]
    assert theirs["workspace_reach_error"] == pytest.approx(theirs["workspace_reach_error_noise_free"])
