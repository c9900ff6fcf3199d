"""Rest-pose held-out sets (`evaluation.start: rest`, issue #16): far-apart targets, one start, reachable in time."""

from pathlib import Path

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.core.state_space import command_box, state_distance
from confsm.envs.planar import PlanarArm, make_planar_envs
from confsm.evaluation.heldout import build_heldout, build_heldouts
from confsm.evaluation.metrics import reach_trials

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
REST = ["tasks.reach.evaluation.start=rest", "tasks.reach.evaluation.targets=12", "tasks.reach.evaluation.steps=10"]


@pytest.fixture(scope="module")
def rest_set():
    cfg = load_experiment(PLANAR, REST)
    task = cfg.tasks["reach"]
    arm = PlanarArm(cfg.planar, seed=5)
    babbling = build_heldout(arm, load_experiment(PLANAR).tasks["reach"], 1500, seed=11, name="reach")
    return task, arm, build_heldout(arm, task, 1500, seed=11, name="reach"), babbling


def jacobian_servo(arm: PlanarArm):
    """Psi from the true Jacobian at the pose the arm is in (a perfect local inverse)."""

    def psi(s, ds):
        q, h = arm.joint_positions(), 1e-4
        jac = np.stack([(arm.project(q + h * e) - arm.project(q - h * e)) / (2 * h) for e in np.eye(2)], 1)
        return np.linalg.solve(jac, ds)

    return psi


def test_every_trial_starts_from_the_rest_pose(rest_set):
    task, arm, ho, _ = rest_set
    assert len(ho.targets) == 12 and ho.meta["start"] == "rest"
    np.testing.assert_array_equal(ho.start_q, np.tile(arm.cfg.home, (12, 1)))
    np.testing.assert_allclose(ho.start_s, np.tile(arm.project(np.array(arm.cfg.home)), (12, 1)))
    assert len(ho.pred_s) == task.evaluation.prediction_samples and not np.isnan(ho.states).any()


def test_targets_lie_far_apart_and_far_from_the_start(rest_set):
    _, _, ho, babbling = rest_set
    d = np.linalg.norm(ho.targets[:, None] - ho.targets[None], axis=2)
    assert d[~np.eye(len(d), dtype=bool)].min() > 10.0  # pixels: no two targets crowd together
    # Farther to go than the babbling-start trials, whose targets lie 3 steps from their starts.
    assert (
        np.linalg.norm(ho.targets - ho.start_s, axis=1).mean()
        > 1.5 * np.linalg.norm(babbling.targets - babbling.start_s, axis=1).mean()
    )


def test_a_true_jacobian_servo_reaches_every_target_in_the_steps(rest_set):
    task, arm, ho, _ = rest_set
    dist = state_distance(task)
    tr = reach_trials(arm, jacobian_servo(arm), ho, task.evaluation.steps, command_box(task.motor), dist)
    assert tr.final_error.max() <= 5.0 and not tr.lost.any()  # within the 5 px tolerance
    short = reach_trials(arm, jacobian_servo(arm), ho, 2, command_box(task.motor), dist)
    assert short.final_error.mean() > 5.0  # two commands are not enough: the set does not saturate


def test_rest_start_is_refused_for_a_fixed_goal():
    cfg = load_experiment(
        PLANAR, [*REST, "tasks.reach.exploration.goal=fixed", "tasks.reach.exploration.goal_state=[160.0, 120.0]"]
    )
    with pytest.raises(ValueError, match=r"tasks\.reach\.evaluation\.start"):
        build_heldouts(cfg, make_planar_envs(cfg))
