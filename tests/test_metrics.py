"""Held-out metrics on cases with known answers: perfect models score zero, a zero model the start distance."""

import json
from pathlib import Path

import numpy as np
import pytest
from linear_head import Head, image_jacobian, make_envs

from confsm.config import load_experiment
from confsm.core.confidence import ConfidenceMap
from confsm.core.state_space import command_box, state_distance
from confsm.envs.planar import PlanarArm, make_planar_envs
from confsm.evaluation.heldout import (
    BroydenServo,
    HeldOut,
    build_heldout,
    build_heldouts,
    heldout_path,
    load_heldouts,
    save_heldouts,
    write_heldouts,
)
from confsm.evaluation.metrics import (
    closed_loop,
    confidence_coverage,
    coverage,
    make_evaluators,
    prediction_errors,
    reach_trials,
    reachable_cells,
    summary_lines,
)
from confsm.run.experiment import run_experiment

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
ICUB = ROOT / "configs/experiments/icub_fixation_reaching.yaml"


# --- the planar arm and its exact models ------------------------------------------------------
def planar_ik(arm: PlanarArm, s: np.ndarray) -> np.ndarray:
    """Joint angles (deg) putting the marker at pixel `s` (elbow in [0, 180]: the config's branch)."""
    c = arm.cfg
    x = (s[0] - (c.width - 1) / 2) * c.distance / c.focal - c.base[0]
    y = ((c.height - 1) / 2 - s[1]) * c.distance / c.focal - c.base[1]
    l1, l2 = c.links
    q2 = np.arccos(np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1, 1))
    q1 = np.arctan2(x, y) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    return np.degrees([q1, q2])


def perfect_models(arm: PlanarArm):
    def jac(q, h=1e-4):
        return np.stack([(arm.project(q + h * e) - arm.project(q - h * e)) / (2 * h) for e in np.eye(2)], 1)

    def psi(s, ds):  # the analytic Jacobian's inverse at the pose seen
        return np.linalg.solve(jac(planar_ik(arm, s)), ds)

    def phi(s, u):  # exact next state
        s, u = np.atleast_2d(s), np.atleast_2d(u)
        return np.array([arm.project(planar_ik(arm, a) + b) - a for a, b in zip(s, u, strict=True)])

    return phi, psi


@pytest.fixture(scope="module")
def planar():
    cfg = load_experiment(PLANAR)
    task = cfg.tasks["reach"]
    arm = PlanarArm(cfg.planar, seed=5)
    ho = build_heldout(arm, task, 1500, seed=11, name="reach")
    return cfg, task, arm, ho


def test_ik_inverts_the_projection(planar):
    _, _, arm, _ = planar
    for q in ([0.0, 90.0], [-40.0, 30.0], [60.0, 120.0]):
        np.testing.assert_allclose(planar_ik(arm, arm.project(np.array(q))), q, atol=1e-6)


def test_heldout_set_spans_the_reachable_cells(planar):
    _, task, _, ho = planar
    assert len(ho.targets) == 16 and ho.start_q.shape == (16, 2) and len(ho.pred_s) == 400
    assert not np.isnan(ho.states).any() and not np.isnan(ho.pred_s).any()
    cmap = ConfidenceMap(task.confidence.grid, np.array(task.state_low), np.array(task.state_high))
    cells = {cmap.cell(t) for t in ho.targets}
    assert len(cells) == 16  # one trial per reachable cell, 16 different cells
    # A start lies `horizon` = 3 babbling steps before its target: at most 3 * 5 deg per joint away.
    q_targets = np.array([planar_ik(PlanarArm(), t) for t in ho.targets])
    assert np.all(np.abs(q_targets - ho.start_q) <= 15.0 + 1e-6)


def test_perfect_inverse_model_reaches_every_target(planar):
    _, task, arm, ho = planar
    _, psi = perfect_models(arm)
    tr = reach_trials(arm, psi, ho, steps=4, box=command_box(task.motor), dist=state_distance(task))
    assert tr.final_error.max() < 0.05  # pixels
    s = tr.summary(5.0)
    assert s["heldout_reach_success"] == 1.0 and s["heldout_reach_lost"] == 0.0
    assert s["heldout_reach_start_error"] > 10.0  # the trials do have somewhere to go


def test_zero_model_scores_the_start_to_target_distance(planar):
    _, task, arm, ho = planar
    tr = reach_trials(arm, lambda s, ds: np.zeros(2), ho, 4, command_box(task.motor), state_distance(task))
    expected = np.linalg.norm(ho.targets - ho.start_s, axis=1)  # noise-free arm: the start is seen as built
    np.testing.assert_allclose(tr.final_error, expected, atol=1e-9)
    np.testing.assert_allclose(tr.start_error, expected, atol=1e-9)
    assert np.isfinite(tr.paths).all()  # nothing moved, nothing lost


def test_a_diverged_model_fails_its_trials_without_moving(planar):
    _, task, arm, ho = planar
    q = arm.joint_positions()
    tr = reach_trials(arm, lambda s, ds: np.full(2, np.nan), ho, 4, command_box(task.motor), state_distance(task))
    assert tr.lost.all() and tr.summary(5.0)["heldout_reach_success"] == 0.0
    np.testing.assert_allclose(tr.final_error, tr.start_error)
    arm.move_to(q)


def test_prediction_error_zero_for_exact_forward_model(planar):
    _, task, arm, ho = planar
    phi, _ = perfect_models(arm)
    dist = state_distance(task)
    assert prediction_errors(phi, ho, dist).max() < 1e-6
    zero = prediction_errors(lambda s, u: np.zeros_like(s), ho, dist)
    np.testing.assert_allclose(zero, np.linalg.norm(ho.pred_ds, axis=1))


def test_coverage_of_a_hand_made_sample_set():
    cmap = ConfidenceMap([4, 4], np.array([0.0, 0.0]), np.array([40.0, 40.0]))
    reach = reachable_cells(np.array([[1, 1], [12, 1], [12, 3], [25, 25], [39, 39]]), cmap)
    assert reach.sum() == 4  # cells (0,0), (1,0), (2,2), (3,3)
    visits = np.zeros((4, 4), int)
    visits[0, 0] = 3
    visits[2, 2] = 1
    visits[0, 3] = 9  # not reachable: does not count
    assert coverage(visits, reach) == 0.5
    values = np.zeros((4, 4))
    values[0, 0], values[1, 0], values[3, 3], values[0, 3] = 0.9, 0.5, 0.51, 1.0
    assert confidence_coverage(values, reach) == 0.5  # (0,0) and (3,3); 0.5 is not above 0.5


def test_state_distance_averages_over_cameras():
    cfg = load_experiment(ICUB)
    d = state_distance(cfg.tasks["fixation"])
    assert d(np.array([3.0, 4.0, 0.0, 0.0]), np.zeros(4)) == pytest.approx(2.5)
    assert state_distance(cfg.tasks["reaching"])(np.array([1.0, 2.0, 2.0]), np.zeros(3)) == pytest.approx(3.0)


def test_heldout_round_trip_and_default_path(tmp_path, planar):
    cfg, _, _, ho = planar
    exp = tmp_path / "exp.yaml"
    exp.write_text(PLANAR.read_text())
    assert heldout_path(cfg, exp, "reach") == tmp_path / "heldout" / "planar_reach.npz"
    with pytest.raises(FileNotFoundError, match="confsm heldout"):
        load_heldouts(cfg, exp)
    save_heldouts(cfg, exp, {"reach": ho})
    back = load_heldouts(cfg, exp)["reach"]
    assert back.task == "reach" and back.meta["seed"] == 11
    for k in ("states", "pred_s", "pred_u", "pred_ds", "start_q", "start_s", "targets"):
        np.testing.assert_array_equal(getattr(back, k), getattr(ho, k))


@pytest.mark.slow
def test_evaluator_writes_metrics_every_epoch(tmp_path):
    cfg = load_experiment(PLANAR, ["epochs=2", "steps_per_epoch=15", "iterations=300"])
    heldouts = build_heldouts(cfg, make_planar_envs(load_experiment(PLANAR, ["seed=99"])))
    envs = make_planar_envs(cfg)
    evaluators = make_evaluators(cfg, heldouts, envs, tmp_path)
    metrics = run_experiment(cfg, envs, tmp_path, progress=False, evaluators=evaluators)
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [0, 1, 2] == [m["epoch"] for m in metrics]
    for m in lines:
        t = m["tasks"]["reach"]
        assert t["heldout_reach_error"] > 0 and 0 <= t["heldout_reach_success"] <= 1
        assert t["heldout_prediction_error"] > 0 and 0 <= t["heldout_coverage"] <= 1
    assert lines[0]["tasks"]["reach"]["heldout_coverage"] == 0.0  # nothing explored at epoch 0
    assert lines[2]["tasks"]["reach"]["heldout_coverage"] > 0.0
    with np.load(tmp_path / "eval" / "reach_epoch_002.npz") as z:
        assert z["paths"].shape == (16, 5, 2) and z["pred_hat"].shape == z["pred_ds"].shape


# --- two concurrent tasks, one settling the other's state (iCub-like, linear) -------------------
class _Models:
    def __init__(self, phi, psi):
        self.predict, self.control = phi, psi


class _Learner:
    def __init__(self, name, task, models):
        self.name, self.cfg, self.models = name, task, models
        low, high = np.array(task.state_low), np.array(task.state_high)
        self.control = ConfidenceMap(task.confidence.grid, low, high)
        self.prediction = ConfidenceMap(task.confidence.grid, low, high)


@pytest.fixture(scope="module")
def head_setup():
    cfg = load_experiment(ICUB)
    head, envs = make_envs()
    return cfg, head, envs


def test_fixation_settles_the_reaching_state():
    cfg = load_experiment(ICUB)
    assert cfg.settlers() == {"reaching": "fixation"}


def test_broyden_servo_fixates_the_linear_head(head_setup):
    cfg, head, envs = head_setup
    head.arm[:] = [5.0, -3.0, 4.0]
    head.eyes[:] = [0.0, -10.0, 20.0]
    goal = np.array([159.5, 119.5, 159.5, 119.5])
    servo = BroydenServo(envs["fixation"], goal, command_box(cfg.tasks["fixation"].motor))
    s = servo(10)
    np.testing.assert_allclose(s, [159.5, 119.5, 159.5, 119.5], atol=1e-6)
    np.testing.assert_allclose(head.eyes, head.hand(), atol=1e-6)  # fixating = gaze on the hand
    np.testing.assert_allclose(servo.jac, image_jacobian(), atol=1e-6)


def test_perfect_models_score_zero_on_fixation_and_reaching(head_setup):
    cfg, head, envs = head_setup
    heldouts = build_heldouts(cfg, envs)
    fix, rea = heldouts["fixation"], heldouts["reaching"]
    assert set(fix.scene) == {"reaching"} and set(rea.scene) == {"fixation"}
    assert len(fix.targets) == 16 and np.all(fix.targets == [159.5, 119.5, 159.5, 119.5])
    assert len(rea.targets) == 16 and rea.meta["settled_by"] == "fixation"
    # Reaching's held-out gaze is where the hand was: M q + c at the trial's arm pose.
    minv, jac = np.linalg.inv(Head.M), image_jacobian()
    learners = {
        "fixation": _Learner(
            "fixation",
            cfg.tasks["fixation"],
            _Models(lambda s, u: np.atleast_2d(u) @ jac.T, lambda s, ds: np.linalg.pinv(jac) @ ds),
        ),
        "reaching": _Learner("reaching", cfg.tasks["reaching"], _Models(None, lambda s, ds: minv @ ds)),
    }
    learners["reaching"].models.predict = lambda s, u: np.atleast_2d(u) @ Head.M.T
    ev = make_evaluators(cfg, heldouts, envs)[0]
    out_f = ev(learners["fixation"], envs["fixation"], 0)
    out_r = ev(learners["reaching"], envs["reaching"], 0)
    assert out_f["heldout_reach_error"] < 1e-6 and out_f["heldout_reach_success"] == 1.0
    assert out_f["heldout_reach_start_error"] > 1.0
    assert out_r["heldout_reach_error"] < 1e-6 and out_r["heldout_reach_success"] == 1.0
    assert out_r["heldout_reach_start_error"] > 1.0
    assert out_f["heldout_prediction_error"] < 1e-9
    # The build's servo stops within 1 px of the image centres: the held-out gaze is that exact.
    assert out_r["heldout_prediction_error"] < 0.05


class _Logged:
    """An environment whose state is its joints, logging what an evaluation asks of it."""

    def __init__(self):
        self.q, self.calls = np.zeros(3), []

    def observe(self) -> np.ndarray:
        self.calls.append("observe")
        return self.q.copy()

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()

    def move_to(self, q: np.ndarray) -> None:
        self.calls.append("move")
        self.q = np.asarray(q, float)

    def step(self, u: np.ndarray):
        raise AssertionError("a settled state is read after the settling task, not with the move")


def test_a_settled_closed_loop_reads_its_state_once_settled():
    """iCub reaching: the gaze is read once fixation has run, not right after the arm moved (no one holds it then)."""
    env = _Logged()
    seen = closed_loop(
        env, lambda s, ds: ds, np.full(3, 3.0), 2, (-2.0, 2.0), settle=lambda: env.calls.append("settle")
    )
    assert env.calls == ["observe", "move", "settle", "observe", "move", "settle", "observe"]
    np.testing.assert_allclose(seen, [[0, 0, 0], [2, 2, 2], [3, 3, 3]])


def test_settling_task_must_come_first():
    cfg = load_experiment(ICUB)
    cfg.tasks = {"reaching": cfg.tasks["reaching"], "fixation": cfg.tasks["fixation"]}
    with pytest.raises(ValueError, match="before reaching"):
        make_evaluators(cfg, {"reaching": HeldOut("reaching", *[np.zeros((1, 3))] * 7)}, {})


def test_heldouts_are_saved_as_they_are_built(tmp_path, head_setup):
    cfg, _, envs = head_setup
    (tmp_path / "experiments").mkdir()
    (tmp_path / "robots").symlink_to(ROOT / "configs/robots")  # the experiment's `robot: ../robots/icub.yaml`
    exp = tmp_path / "experiments" / "icub.yaml"
    exp.write_text(ICUB.read_text())
    with pytest.raises(ValueError, match="no task"):
        build_heldouts(cfg, envs, tasks=["nope"])
    paths = write_heldouts(cfg, exp, envs, tasks=["fixation"])
    assert paths == [tmp_path / "experiments" / "heldout" / "icub_fixation.npz"] and paths[0].exists()
    assert not (tmp_path / "experiments" / "heldout" / "icub_reaching.npz").exists()
    # the set records the body it was built on (`foreign_heldout` reads it)
    assert HeldOut.load(paths[0]).meta["built_on"] == {"robot": "icub", "simulator": "icub"}


def test_summary_names_the_last_reaching_error_coverage_s_space_share_and_figures(tmp_path):
    cfg = load_experiment(ROOT / "configs/experiments/james_passive.yaml")
    base = {"epoch_steps": 30, "s_space_steps": 0, "samples": 30, "heldout_coverage": 0.2}
    rows = [
        {"epoch": 0, "tasks": {"reach": {**base, "epoch_steps": 0, "samples": 0, "heldout_reach_error": 90.0}}},
        {"epoch": 1, "tasks": {"reach": {**base, "s_space_steps": 6, "heldout_reach_error": 1.25}}},
        {"epoch": 2, "tasks": {"reach": {**base, "samples": 60, "s_space_steps": 12, "heldout_coverage": 0.5}}},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "fig5_s_space.png").write_bytes(b"")
    lines = summary_lines(cfg, tmp_path)
    assert lines == [
        "confsm: reach: held-out reaching error 1.25 px at 30 samples, reachable coverage 0.50, "
        "S-space share of the run 0.30 (60 steps)",
        f"confsm: figures in {tmp_path}: fig5_s_space.png",
    ]
    assert summary_lines(cfg, tmp_path / "missing") == []  # a run that never started says nothing
