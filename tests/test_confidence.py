"""Confidence, eq. 11-12: hand computations, the map's cells, and how a step updates them."""

import math

import numpy as np
import pytest

from confsm.config import ConfidenceConfig, StateConfig, TaskConfig
from confsm.core.confidence import ConfidenceMap, GlobalConfidence, normalised
from confsm.core.env import Transition
from confsm.core.exploration import Choice
from confsm.core.learner import TaskLearner


def test_eq11_and_eq12_against_a_hand_computation():
    # sigma = 2: c = exp(-e^2 / 8). Errors 0, 2, 4 -> c = 1, e^-0.5, e^-2.
    assert normalised(0.0, 2.0) == 1.0
    assert normalised(2.0, 2.0) == pytest.approx(0.6065306597)
    assert normalised(4.0, 2.0) == pytest.approx(0.1353352832)
    g = GlobalConfidence()
    assert g.value == 0.0  # C[0] = 0
    # alpha = 0.1: C1 = 0.1 * 1 = 0.1; C2 = 0.9 * 0.1 + 0.1 * 0.60653066 = 0.150653066;
    # C3 = 0.9 * 0.150653066 + 0.1 * 0.13533528 = 0.149121288.
    out = [g.update(normalised(e, 2.0), 0.1) for e in (0.0, 2.0, 4.0)]
    assert out == pytest.approx([0.1, 0.150653066, 0.149121288])


def test_map_updates_only_the_visited_cell():
    m = ConfidenceMap([8, 8], [0, 0], [320, 240])
    cell = m.cell(np.array([100.0, 50.0]))
    assert cell == (2, 1)  # 320/8 = 40 px, 240/8 = 30 px per cell
    m.update(cell, 1.0, 0.1)
    m.update(cell, 1.0, 0.1)
    assert m[cell] == pytest.approx(0.19)
    assert np.count_nonzero(m.values) == 1
    assert m.coverage(0.1) == pytest.approx(1 / 64)


@pytest.mark.parametrize(
    "s, cell",
    [((0, 0), (0, 0)), ((319.9, 239.9), (7, 7)), ((320, 240), (7, 7)), ((-5, 500), (0, 7)), ((40, 30), (1, 1))],
)
def test_cells_at_and_beyond_the_edges(s, cell):
    assert ConfidenceMap([8, 8], [0, 0], [320, 240]).cell(np.array(s, float)) == cell


def test_neighbours_and_centres():
    m = ConfidenceMap([8, 8], [0, 0], [320, 240])
    assert sorted(m.neighbours((0, 0))) == [(0, 1), (1, 0), (1, 1)]
    assert len(m.neighbours((0, 4))) == 5
    assert len(m.neighbours((3, 3))) == 8 and (3, 3) not in m.neighbours((3, 3))
    np.testing.assert_allclose(m.centre((0, 0)), [20, 15])
    assert m.cell(m.centre((5, 2))) == (5, 2)
    assert len(ConfidenceMap([3, 3, 3], [0] * 3, [1] * 3).neighbours((1, 1, 1))) == 26


def task(**confidence):
    return TaskConfig(
        part="arm",
        joints=["a", "b"],
        state=StateConfig(kind="marker", cameras=["eye"]),
        state_low=[0.0, 0.0],
        state_high=[320.0, 240.0],
        confidence=ConfidenceConfig(**confidence),
    )


def test_a_step_scores_the_cell_it_started_from_with_the_models_errors():
    learner = TaskLearner("reach", task(sigma_u=1.0, sigma_s=3.0), seed=0)
    s, s_next = np.array([100.0, 50.0]), np.array([150.0, 130.0])  # ends in another cell
    u = np.array([2.0, -1.0])
    tr = Transition(s, s_next, u, u, clipped=False, time=3.0)
    rec = learner.make_record(tr, Choice(u, "U"), epoch=1, step=0)
    e_u = np.linalg.norm(learner.models.control(s, s_next - s) - u)  # eq. 8
    e_s = np.linalg.norm(learner.models.predict(s, u) - (s_next - s))
    assert rec.e_u == pytest.approx(e_u) and rec.e_s == pytest.approx(e_s)
    learner.apply(rec)
    start = learner.control.cell(s)
    assert learner.control[start] == pytest.approx(0.1 * math.exp(-(e_u**2) / 2))
    assert learner.prediction[start] == pytest.approx(0.1 * math.exp(-(e_s**2) / 18))
    assert np.count_nonzero(learner.control.values) <= 1  # the end cell is untouched
    assert learner.control[learner.control.cell(s_next)] == 0.0
    assert learner.control_global.value == pytest.approx(learner.control[start])
    assert rec.c_control == learner.control[start] and learner.n_samples == 1


def test_a_step_without_the_marker_is_recorded_not_learned():
    learner = TaskLearner("reach", task(), seed=0)
    tr = Transition(np.array([10.0, 10.0]), None, np.ones(2), np.ones(2), clipped=False, time=0.0)
    rec = learner.make_record(tr, Choice(np.ones(2), "U"), epoch=1, step=0)
    learner.apply(rec)
    assert not rec.valid and not rec.scored and rec.e_u is None
    assert learner.n_samples == 0 and learner.total_steps == 1
    assert not learner.control.values.any() and not learner.control.visits.any()
