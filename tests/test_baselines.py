"""Nearest-neighbour baselines (issue #16): the model, the two exploration modes, a short run on the 7-joint arm."""

import numpy as np

from confsm.config import load_experiment
from confsm.core.baselines import NearestNeighbourModel
from confsm.core.learner import TaskLearner
from confsm.envs.planar import PlanarArm
from confsm.evaluation.metrics import WorkspaceEvaluator
from tests.helpers import explore

EXP = "configs/experiments/arm7_passive.yaml"


def test_inverse_returns_the_posture_of_the_nearest_state():
    m = NearestNeighbourModel(2, 2)
    assert m.inverse(np.zeros(2)) is None
    m.add([1.0, 2.0], [0.0, 0.0])
    m.add([3.0, 4.0], [1.0, 1.0])
    assert np.allclose(m.inverse([0.9, 0.8]), [3.0, 4.0])
    m.add([5.0, 6.0], [0.8, 0.8])  # the tree is rebuilt after a new pair
    assert np.allclose(m.inverse([0.9, 0.8]), [5.0, 6.0])


def _learner(mode, n=150):
    cfg = load_experiment(EXP, [f"tasks.reach.exploration.mode={mode}", "tasks.reach.evaluation.workspace_targets=50"])
    env = PlanarArm(cfg.planar, seed=3)
    lr = TaskLearner("reach", cfg.tasks["reach"], 0)
    explore(env, lr, n)
    return cfg, env, lr


def test_motor_babbling_visits_random_postures():
    _, env, lr = _learner("motor_babbling", 60)
    q = np.array(lr.baseline.model._q)
    assert len(q) == 60 and np.all(np.abs(q) <= 60.0)
    assert q.std(0).min() > 20  # uniform in +-60 deg: sd ~35


def test_goal_babbling_reaches_the_workspace():
    cfg, env, lr = _learner("goal_babbling", 300)
    assert len(lr.baseline.model) == 300
    cfg.epochs = 1
    out = WorkspaceEvaluator(cfg, {"reach": env})(lr, env, 1)
    assert out["workspace_reach_error"] < 0.12
    untrained = TaskLearner("reach", cfg.tasks["reach"], 0)
    assert WorkspaceEvaluator(cfg, {"reach": env})(untrained, env, 1)["workspace_reach_error"] > 0.3
