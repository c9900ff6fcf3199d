"""Exploration: the U/S switch follows C, the goal generators pick the right cells, clipping and the fixes."""

import math

import numpy as np
import pytest

from confsm.config import ConfidenceConfig, ExplorationConfig, MotorConfig, PlanarConfig, StateConfig, TaskConfig
from confsm.core.confidence import ConfidenceMap
from confsm.core.exploration import Choice, Explorer
from confsm.core.learner import TaskLearner
from confsm.envs.planar import PlanarArm

LOW, HIGH = np.array([0.0, 0.0]), np.array([320.0, 240.0])


def task(confidence=None, **exploration):
    return TaskConfig(
        part="arm",
        joints=["a", "b"],
        state=StateConfig(kind="marker", cameras=["eye"]),
        state_low=list(LOW),
        state_high=list(HIGH),
        confidence=confidence or ConfidenceConfig(),
        exploration=ExplorationConfig(**exploration),
    )


def explorer(seed=0, **cfg):
    return Explorer(ExplorationConfig(**cfg), MotorConfig(), 2, LOW, HIGH, np.random.default_rng(seed))


def zero_psi(s, ds):
    return np.zeros(2)


@pytest.mark.parametrize("kind", ["map", "global"])
def test_s_space_share_follows_a_fixed_confidence(kind):
    """With C = 0.3 the S-space share over n steps is 0.3 within 4.5 binomial standard deviations."""
    learner = TaskLearner("reach", task(ConfidenceConfig(kind=kind)), seed=1)
    learner.control.values[...] = 0.3
    learner.control_global.value = 0.3
    rng = np.random.default_rng(2)
    n = 4000
    s_steps = sum(learner.choose(rng.uniform(LOW, HIGH)).mode == "S" for _ in range(n))
    bound = 4.5 * math.sqrt(0.3 * 0.7 / n)
    assert abs(s_steps / n - 0.3) < bound


def test_switch_uses_the_current_cell():
    learner = TaskLearner("reach", task(), seed=1)
    learner.control.values[2, 1] = 1.0  # only the cell of (100, 50)
    assert all(learner.choose(np.array([100.0, 50.0])).mode == "S" for _ in range(50))
    assert all(learner.choose(np.array([300.0, 200.0])).mode == "U" for _ in range(50))
    assert learner.choose(None).mode == "U"  # no state, no goal


def test_passive_is_u_space_only_and_u_space_is_uniform_in_du_times_g():
    ex = explorer(mode="passive")
    cmap = ConfidenceMap([8, 8], LOW, HIGH)
    cmap.values[...] = 1.0
    us = np.array([ex.choose(np.array([100.0, 50.0]), 1.0, cmap, zero_psi).u for _ in range(3000)])
    assert us.min() >= -5.0 and us.max() <= 5.0
    assert us.min() < -4.9 and us.max() > 4.9
    assert abs(us.mean()) < 0.2


@pytest.mark.parametrize(
    "goal, current, values, expected",
    [
        # interior: the current cell and a far cell are more confident but not neighbours
        ("most_confident_neighbour", (3, 3), {(3, 3): 0.9, (6, 6): 0.95, (4, 2): 0.6, (2, 3): 0.5}, (4, 2)),
        (
            "least_confident_neighbour",
            (3, 3),
            {(3, 3): 0.0, **{c: 0.5 for c in [(2, 2), (2, 3), (2, 4), (3, 2), (3, 4), (4, 3), (4, 4)]}},
            (4, 2),
        ),  # noqa: E501
        # corner: only (0, 1), (1, 0), (1, 1) are neighbours
        ("most_confident_neighbour", (0, 0), {(0, 0): 1.0, (2, 2): 1.0, (1, 0): 0.4, (0, 1): 0.2}, (1, 0)),
        ("least_confident_neighbour", (0, 0), {(0, 1): 0.3, (1, 0): 0.2, (1, 1): 0.25}, (1, 0)),
        # edge (x = 7): five neighbours
        ("most_confident_neighbour", (7, 4), {(6, 5): 0.7, (7, 3): 0.6, (0, 4): 1.0}, (6, 5)),
        (
            "least_confident_neighbour",
            (7, 4),
            {(6, 3): 0.1, (6, 4): 0.1, (6, 5): 0.1, (7, 3): 0.1, (7, 5): 0.0},
            (7, 5),
        ),
    ],
)
def test_neighbour_generators_pick_the_right_cell(goal, current, values, expected):
    ex = explorer(goal=goal)
    cmap = ConfidenceMap([8, 8], LOW, HIGH)
    for c, v in values.items():
        cmap.values[c] = v
    s = cmap.centre(current) + np.array([3.0, -2.0])  # anywhere inside the current cell
    choice = ex.choose(s, 1.0, cmap, zero_psi)
    assert choice.mode == "S" and choice.goal_cell == expected
    np.testing.assert_allclose(choice.goal, cmap.centre(expected))


def test_ties_are_broken_at_random_among_the_best():
    ex = explorer(goal="most_confident_neighbour")
    cmap = ConfidenceMap([8, 8], LOW, HIGH)
    cmap.values[2, 2] = cmap.values[4, 4] = 0.5
    s = cmap.centre((3, 3))
    picked = {ex.choose(s, 1.0, cmap, zero_psi).goal_cell for _ in range(60)}
    assert picked == {(2, 2), (4, 4)}


def test_s_space_command_is_psi_towards_the_goal_clipped_to_the_motor_domain():
    seen = []

    def psi(s, ds):
        seen.append(ds)
        return np.array([2.0, 40.0])

    ex = explorer(goal="fixed", goal_state=[160.0, 120.0])
    cmap = ConfidenceMap([8, 8], LOW, HIGH)
    choice = ex.choose(np.array([100.0, 100.0]), 1.0, cmap, psi)
    np.testing.assert_allclose(seen[0], [60.0, 20.0])  # ds* = s* - s
    np.testing.assert_allclose(choice.u, [2.0, 5.0])
    goals = np.array([explorer(seed=i, goal="uniform").choose(LOW + 1, 1.0, cmap, zero_psi).goal for i in range(200)])
    assert (goals >= LOW).all() and (goals <= HIGH).all() and goals[:, 0].std() > 60


def at_limit_arm():
    """A planar arm parked at its first joint's upper limit: a positive command on it is clipped."""
    arm = PlanarArm(PlanarConfig(), seed=0)
    arm.move_to(np.array([30.0, 60.0]))
    return arm


def step(learner, arm, u, mode="U", goal_cell=None):
    s = arm.observe()
    goal = None if goal_cell is None else learner.control.centre(goal_cell)
    tr = arm.step(np.asarray(u, float))
    rec = learner.make_record(tr, Choice(np.asarray(u, float), mode, goal, goal_cell), 1, 0)
    learner.apply(rec)
    return s, tr, rec


def test_clipping_is_recorded_and_scored_by_default():
    learner = TaskLearner("reach", task(), seed=0)
    s, tr, rec = step(learner, at_limit_arm(), [4.0, 1.0])
    assert tr.clipped and rec.clipped
    np.testing.assert_allclose(rec.u_cmd, [4.0, 1.0])
    np.testing.assert_allclose(rec.u, [0.0, 1.0])  # what really ran: the target clipped at 30 deg
    assert rec.scored and learner.control[learner.control.cell(s)] > 0


def test_skip_clipped_leaves_confidence_alone_but_keeps_the_sample():
    learner = TaskLearner("reach", task(skip_clipped=True), seed=0)
    _, _, rec = step(learner, at_limit_arm(), [4.0, 1.0])
    assert rec.clipped and not rec.scored
    assert not learner.control.values.any() and learner.control_global.value == 0.0
    assert learner.n_samples == 1
    _, _, rec = step(learner, at_limit_arm(), [-4.0, 1.0])
    assert not rec.clipped and rec.scored and learner.control.values.any()


def test_score_only_u_space_ignores_s_space_steps():
    learner = TaskLearner("reach", task(score_only_u_space=True), seed=0)
    arm = PlanarArm(PlanarConfig(), seed=0)
    _, _, rec = step(learner, arm, [1.0, 1.0], mode="S", goal_cell=(4, 4))
    assert not rec.scored and not learner.control.values.any() and learner.n_samples == 1
    _, _, rec = step(learner, arm, [1.0, 1.0], mode="U")
    assert rec.scored and learner.control.values.any()


def test_give_up_a_goal_cell_after_n_clipped_tries():
    learner = TaskLearner("reach", task(goal="most_confident_neighbour", give_up_after_clipped=2), seed=0)
    arm = at_limit_arm()
    s = arm.observe()
    here = learner.control.cell(s)
    target = learner.control.neighbours(here)[0]
    learner.control.values[target] = 1.0
    learner.control.values[here] = 1.0  # always S-space from here
    step(learner, arm, [4.0, 0.0], mode="S", goal_cell=target)
    learner.control.values[here] = learner.control.values[target] = 1.0
    assert learner.choose(s).goal_cell == target  # one clipped try: still a goal
    step(learner, arm, [-1.0, 0.0], mode="S", goal_cell=target)  # not clipped: does not count
    arm.move_to(np.array([30.0, 60.0]))
    step(learner, arm, [4.0, 0.0], mode="S", goal_cell=target)
    assert target in learner.explorer.given_up
    learner.control.values[here] = learner.control.values[target] = 1.0
    assert all(learner.choose(s).goal_cell != target for _ in range(30))


def test_give_up_is_off_by_default():
    learner = TaskLearner("reach", task(), seed=0)
    arm = at_limit_arm()
    for _ in range(5):
        arm.move_to(np.array([30.0, 60.0]))
        step(learner, arm, [4.0, 0.0], mode="S", goal_cell=(1, 1))
    assert not learner.explorer.given_up


def test_pursuit_keeps_an_s_space_goal_for_n_steps():
    """issue #16: `pursuit_steps` N: a drawn S-space goal is pursued for N steps, whatever C says."""
    cfg = ExplorationConfig(mode="active", goal="uniform", pursuit_steps=3)
    ex = Explorer(cfg, MotorConfig(), 2, np.zeros(2), np.ones(2) * 10, np.random.default_rng(0))
    cmap = ConfidenceMap([2, 2], np.zeros(2), np.ones(2) * 10)
    psi = lambda s, ds: ds  # noqa: E731
    first = ex.choose(np.ones(2), 1.0, cmap, psi)
    assert first.mode == "S"
    for _ in range(2):
        nxt = ex.choose(np.ones(2), 0.0, cmap, psi)  # C = 0 would mean U-space, but the pursuit goes on
        assert nxt.mode == "S" and np.array_equal(nxt.goal, first.goal)
    assert ex.choose(np.ones(2), 0.0, cmap, psi).mode == "U"
