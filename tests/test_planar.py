"""The planar arm's redundant-arm benchmark mode (issue #16): hand observation, postures, workspace targets."""

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.envs.planar import PlanarArm, PostureTransition, geometric_links, redundant_arm_config


def test_geometric_links_sum_to_one():
    links = geometric_links(7, 3.0)
    assert len(links) == 7 and sum(links) == pytest.approx(1.0)
    assert np.allclose(np.array(links[:-1]) / np.array(links[1:]), 3.0)


def test_hand_mode_rest_posture_and_noise():
    arm = PlanarArm(redundant_arm_config(noise=0.0))
    assert np.allclose(arm.observe(), [1.0, 0.0])  # straight along +x, length 1
    q = np.array([90.0, 0, 0, 0, 0, 0, 0])
    assert np.allclose(arm.hand(q), [0.0, 1.0], atol=1e-12)
    noisy = PlanarArm(redundant_arm_config(noise=0.02), seed=1)
    obs = np.array([noisy.observe() for _ in range(400)])
    assert obs.std(0) == pytest.approx([0.02, 0.02], rel=0.2)


def test_step_carries_postures_and_clips_at_the_limits():
    arm = PlanarArm(redundant_arm_config(noise=0.0))
    tr = arm.step(np.full(7, 70.0))
    assert isinstance(tr, PostureTransition) and tr.clipped and tr.valid
    assert np.allclose(tr.q, 0.0) and np.allclose(tr.q_next, 60.0)
    assert np.allclose(tr.s_next, arm.hand(tr.q_next))


def test_workspace_targets_are_reachable_and_spread():
    arm = PlanarArm(redundant_arm_config())
    t = arm.workspace_targets(300, seed=0)
    assert t.shape == (300, 2)
    assert np.all(np.linalg.norm(t, axis=1) <= 1.0 + 0.011)
    assert t[:, 1].min() < -0.6 and t[:, 1].max() > 0.6  # both sides of the x axis
    assert np.array_equal(t, arm.workspace_targets(300, seed=0))


def test_arm7_experiment_config_matches_the_benchmark():
    cfg = load_experiment("configs/experiments/arm7_passive.yaml")
    ref = redundant_arm_config()
    assert cfg.planar.links == pytest.approx(ref.links)
    assert cfg.planar.joint_min == ref.joint_min and cfg.planar.observe == "hand"
    assert cfg.steps_per_epoch * cfg.epochs == 2000


def test_arm10_config_is_the_second_arm():
    cfg = load_experiment("configs/experiments/arm10_confsm_goal.yaml")
    assert cfg.planar.links == pytest.approx(geometric_links(10, 1.5))
    assert cfg.planar.joint_max == [45.0] * 10 and cfg.tasks["reach"].motor_dim == 10
    arm = PlanarArm(cfg.planar)
    hands = arm.hand(np.random.default_rng(0).uniform(-45, 45, (20_000, 10)))
    task = cfg.tasks["reach"]
    assert np.all(hands >= task.state_low) and np.all(hands <= task.state_high)  # the goal box holds the workspace


def test_an_evaluation_leaves_the_training_stream_and_the_pose_alone():
    def run(evaluate: bool) -> list[np.ndarray]:
        arm = PlanarArm(redundant_arm_config(noise=0.02), seed=5)
        seen = [arm.step(np.full(7, 3.0)).s_next]
        if evaluate:
            with arm.evaluation(seed=1):
                arm.move_to(np.full(7, -40.0))
                noisy = [arm.observe() for _ in range(3)]
            with arm.evaluation(seed=1, noisy=False):
                assert np.allclose(arm.observe(), arm.hand(arm.joint_positions()))
            with arm.evaluation(seed=1):
                arm.move_to(np.full(7, -40.0))
                assert np.allclose(noisy[0], arm.observe())  # its own stream, seeded
        seen.append(arm.step(np.full(7, 3.0)).s_next)
        return seen

    assert np.array_equal(run(False), run(True))
