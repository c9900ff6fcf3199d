"""A resumed run is the same run (issue #23 point 3): interrupted at any step and resumed with its world
brought back to the last checkpoint's state, a run stores the samples and metrics of the uninterrupted
run (the robot instance and the wall times aside).

On the planar arm, in process: the arms are the world (`ArmsWorld`, a test adapter: they live in this
process), and the run is interrupted by an exception at a chosen step, mid-epoch or at an epoch boundary
(before or after the checkpoint). Without its world state a resume keeps the weaker promise, nothing lost
and nothing duplicated, and says so; a world that is not as it was is a one-line error naming the step.

On simulated James in lockstep, as a user runs it: SIGINT of `confsm run`, SIGKILL of a `confsm learn`
daemon against a `confsm sim` daemon, SIGKILL of that simulator (then a new one), each mid-epoch and at an
epoch boundary (every step of an epoch stored, none of the next), compared with the uninterrupted embedded
run. The interruption point is read from the store (bounded polling); nothing asserts a duration.
"""

from __future__ import annotations

import dataclasses
import pickle
import signal
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.core.steps import StepRecord
from confsm.envs.planar import PlanarArm, make_planar_envs
from confsm.run.experiment import run_experiment
from confsm.run.folder import RunFolderError, read_metrics, saved_world, world_file
from confsm.run.resume import SimWorld
from confsm.run.robot_watch import EXIT_ROBOT_LOST, RobotLost
from drivers.sim_state import state_key
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from tests import helpers
from tests.transport_rigs import free_zenoh_channel

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
SMALL = ["epochs=3", "steps_per_epoch=8", "iterations=200", "planar.noise_px=0.5"]  # noise: the arms' RNG counts
K = 8
COLUMNS = ", ".join(f.name for f in dataclasses.fields(StepRecord) if f.name != "robot")
WALL = ("wall_time", "explore_s", "learn_s", "eval_s", "us_per_iteration")  # wall-clock measures differ run to run


def samples(run: Path) -> list[tuple]:
    """Every stored step, every column but the robot instance, in task and step order."""
    con = sqlite3.connect(f"file:{run / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        return con.execute(f"SELECT {COLUMNS} FROM samples ORDER BY task, epoch, step").fetchall()
    finally:
        con.close()


def metrics(run: Path) -> list[dict]:
    """metrics.jsonl less the wall-clock measures."""
    out = []
    for line in read_metrics(run):
        tasks = {n: {k: v for k, v in m.items() if k not in WALL} for n, m in line["tasks"].items()}
        out.append({**{k: v for k, v in line.items() if k not in WALL}, "tasks": tasks})
    return out


class ArmsWorld:
    """The planar arms' whole state (pose, time, noise RNG) as a `confsm.run.resume.World`."""

    def __init__(self, arms: dict[str, PlanarArm]):
        self.arms, self.loaded = arms, None

    def fetch(self) -> bytes:
        return pickle.dumps({n: vars(a) for n, a in self.arms.items()})

    def load(self, state: bytes) -> None:
        for n, d in pickle.loads(state).items():
            vars(self.arms[n]).update(d)
        self.loaded = state


class Interrupted(Exception):
    """Where the test stops a run (a SIGKILL would leave the run folder as this does)."""


class Stopping:
    """An arm that stops the run when asked for its step `at` (1-based, counted over the run session)."""

    def __init__(self, arm: PlanarArm, at: int | None):
        self.arm, self.at, self.count = arm, at, 0
        self.state_dim, self.motor_dim = arm.state_dim, arm.motor_dim

    def step(self, u):
        self.count += 1
        if self.count == self.at:
            raise Interrupted
        return self.arm.step(u)

    def __getattr__(self, name):
        return getattr(self.arm, name)


def evaluator(stop_at_epoch: int | None):
    """A probe of every epoch's models (so that metrics carry results), stopping the run at `stop_at_epoch`:
    after that epoch's steps and learning, before its checkpoint."""

    def probe(learner, env, epoch):
        if epoch == stop_at_epoch:
            raise Interrupted
        s, ds = np.array([160.0, 120.0]), np.array([5.0, -5.0])
        return {"probe_u": [float(x) for x in learner.models.control(s, ds)]}

    return probe


def session(cfg, out: Path, resume: bool, at_step: int | None = None, at_epoch: int | None = None, load=True):
    """One run session on fresh arms, the world loaded from the run folder on resume (if `load`); task
    `reach` stops it at its step `at_step`, the evaluator at epoch `at_epoch`."""
    arms = make_planar_envs(cfg)
    world = ArmsWorld(arms)
    if resume and load:
        world.load(saved_world(out))
    envs = {n: Stopping(a, at_step if n == "reach" else None) for n, a in arms.items()}
    return run_experiment(cfg, envs, out, resume=resume, progress=resume, evaluators=[evaluator(at_epoch)], world=world)


def two_tasks():
    """`reach` and a passive task `fast` beside it, in its own thread, at its own interval and step count."""
    cfg = load_experiment(PLANAR, SMALL)
    fast = dataclasses.replace(
        cfg.tasks["reach"],
        interval=0.2,
        steps_per_epoch=12,
        exploration=dataclasses.replace(cfg.tasks["reach"].exploration, mode="passive"),
    )
    return dataclasses.replace(cfg, tasks={**cfg.tasks, "fast": fast})


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("reference") / "run"
    session(load_experiment(PLANAR, SMALL), out, resume=False)
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    ("stop", "stored", "again"),
    [
        ({"at_step": K + 4}, K + 3, "reach 3 steps of epoch 2 taken again"),  # mid-epoch: epoch 2, step 3
        ({"at_step": K + 1}, K, "reach 0 steps of epoch 2 taken again"),  # after the checkpoint of epoch 1
        ({"at_epoch": 2}, 2 * K, "reach 8 steps of epoch 2 taken again"),  # epoch 2 explored, not checkpointed
    ],
    ids=["mid-epoch", "after-checkpoint", "before-checkpoint"],
)
def test_a_planar_run_interrupted_and_resumed_with_its_world_is_the_same_run(
    reference, tmp_path, capsys, stop, stored, again
):
    cfg = load_experiment(PLANAR, SMALL)
    out = tmp_path / "run"
    with pytest.raises(Interrupted):
        session(cfg, out, resume=False, **stop)
    assert len(samples(out)) == stored
    assert world_file(out, 1).exists()
    session(cfg, out, resume=True)
    assert again in capsys.readouterr().err
    assert samples(out) == samples(reference)
    assert metrics(out) == metrics(reference)


@pytest.mark.slow
def test_a_run_of_two_task_threads_interrupted_mid_epoch_is_the_same_run(tmp_path, capsys):
    cfg = two_tasks()
    session(cfg, tmp_path / "reference", resume=False)
    out = tmp_path / "run"
    with pytest.raises(Interrupted):
        session(cfg, out, resume=False, at_step=K + 4)
    session(cfg, out, resume=True)
    assert "reach 3 steps of epoch 2 taken again, fast 12 steps of epoch 2 taken again" in capsys.readouterr().err
    assert samples(out) == samples(tmp_path / "reference")
    assert metrics(out) == metrics(tmp_path / "reference")


def test_without_its_world_a_resume_keeps_every_sample_and_says_it_is_not_the_same_run(reference, tmp_path, capsys):
    cfg = load_experiment(PLANAR, SMALL)
    out = tmp_path / "run"
    with pytest.raises(Interrupted):
        session(cfg, out, resume=False, at_step=K + 4)
    before = samples(out)
    session(cfg, out, resume=True, load=False)
    err = capsys.readouterr().err
    assert "reach 3 steps of epoch 2 replayed" in err and "not step for step the same run" in err
    after = samples(out)
    assert after[: K + 3] == before and len(after) == 3 * K  # nothing lost, nothing duplicated
    assert after != samples(reference)  # the arm and its noise went on from elsewhere


def test_a_world_not_as_it_was_is_one_line_naming_the_step(tmp_path):
    cfg = load_experiment(PLANAR, SMALL)
    out = tmp_path / "run"
    with pytest.raises(Interrupted):
        session(cfg, out, resume=False, at_step=K + 4)
    arms = make_planar_envs(cfg)
    world = ArmsWorld(arms)
    world.load(saved_world(out))
    arms["reach"].move_to(np.array([10.0, 50.0]))  # the world moved after its state was taken
    with pytest.raises(RunFolderError, match=r"task reach, epoch 2 step 0 taken again is not the stored step") as e:
        run_experiment(cfg, arms, out, resume=True, progress=False, evaluators=[evaluator(None)], world=world)
    assert "\n" not in str(e.value)


def test_a_world_that_gave_its_state_and_gives_none_is_lost_not_a_robot_without_one():
    """A robot side without the capability gives None at every checkpoint; one whose world answered and
    then does not is gone: a checkpoint without its state would resume as another run."""
    session = open_session(ZenohConfig())
    try:
        world = SimWorld(session, "james")
        assert world.fetch() is None and world.fetch() is None  # a real robot: no `<robot>/sim/state`
        answer = session.declare_queryable(state_key("james"), lambda q: q.reply(state_key("james"), b"state"))
        assert world.fetch() == b"state"
        answer.undeclare()
        with pytest.raises(RobotLost, match="robot james lost: its world gave no state at the checkpoint"):
            world.fetch()
    finally:
        session.close()


# --- simulated James in lockstep, through the command line ---------------------------------------------

JAMES = ROOT / "configs/experiments/james_active.yaml"
ROBOT = ROOT / "configs/robots/james.yaml"
EPOCH = 1767225600.0  # robot time at the world's start: every world of these runs starts at the same time
WAIT = 240.0  # generous: two busy cores
JAMES_RUN = [
    f"--set={o}"
    for o in (
        "epochs=2",
        f"steps_per_epoch={K}",
        "iterations=50",
        "tasks.reach.evaluation.targets=2",
        "tasks.reach.evaluation.steps=1",
        "tasks.reach.evaluation.prediction_samples=20",
        "tasks.reach.evaluation.every=1",
        f"robot.sim.epoch={EPOCH}",
    )
]
POINTS = {"mid-epoch": K + 3, "epoch-boundary": K}  # steps stored when the run is interrupted: epoch 2, step 3; 2, 0
SAME_RUN = "the world as it was then: the same run"


def confsm(*args: str) -> helpers.Lines:
    return helpers.confsm(*args, timeout=WAIT)


def stored(run: Path) -> int:
    return len(helpers.store_rows(run / "samples.sqlite", "id"))


def interrupt(run: Path, point: str, proc: helpers.Lines, victim: helpers.Lines, sig: int) -> None:
    """Send `sig` to `victim` once `proc`'s run stored the steps of `point`."""
    deadline = time.monotonic() + WAIT
    while stored(run) < POINTS[point]:
        assert proc.proc.poll() is None, proc.seen[-40:]
        assert time.monotonic() < deadline, f"{POINTS[point]} steps not stored in time"
        time.sleep(0.005)
    victim.proc.send_signal(sig)


def check_stopped(run: Path, point: str) -> None:
    """The interrupted run stopped where `point` says: inside epoch 2, or between epochs 1 and 2."""
    n = stored(run)
    assert K < n < 2 * K if point == "mid-epoch" else n == K, n


def check_same_run(run: Path, reference: Path, instances: int, *sessions: helpers.Lines) -> None:
    """The run's samples and metrics are the reference's, taken by `instances` robot instances; a difference
    names the first step that differs and the warnings of the run's `sessions`."""
    got, want = samples(run), samples(reference)
    first = next((i for i, (a, b) in enumerate(zip(got, want, strict=False)) if a != b), None)
    warned = [line for p in sessions for line in p.seen if "WARNING" in line]
    assert got == want, f"first differing step {got[first][:4] if first is not None else None}; {warned}"
    assert metrics(run) == metrics(reference)
    assert len(set(helpers.store_rows(run / "samples.sqlite", "robot"))) == instances


def start_sim(robot: list[str]) -> helpers.Lines:
    sim = confsm("sim", str(ROBOT), *[f"--set={o}" for o in robot])
    sim.wait_for("confsm sim: james up")
    return sim


def stop_sim(sim: helpers.Lines) -> None:
    if sim.proc.poll() is None:
        sim.proc.send_signal(signal.SIGINT)
    sim.finish(60)


@pytest.fixture(scope="module")
def james_reference(tmp_path_factory) -> Path:
    """The uninterrupted run, embedded (the daemon pair in lockstep stores the same)."""
    out = tmp_path_factory.mktemp("james") / "run"
    run = confsm("run", str(JAMES), "--out", str(out), *JAMES_RUN)
    assert run.finish() == 0, run.seen[-40:]
    return out


@pytest.fixture
def daemon_pair(tmp_path):
    """A lockstep `confsm sim` on a Zenoh CAN bus and the `confsm learn` arguments that reach it."""
    robot = [
        "can.bus.interface=zenoh",
        f"can.bus.channel={free_zenoh_channel('resume')}",
        f"zenoh.listen=[{free_tcp_endpoint()}]",
        "sim.realtime_factor=max",
        "sim.sync=lockstep",
        f"sim.epoch={EPOCH}",
    ]
    learn = ["learn", str(JAMES), "--out", str(tmp_path / "run"), *JAMES_RUN, *[f"--set=robot.{o}" for o in robot]]
    sims = [start_sim(robot)]
    try:
        yield robot, learn, sims
    finally:
        for sim in sims:
            stop_sim(sim)


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_confsm_run_stopped_by_sigint_and_resumed_is_the_same_run(james_reference, tmp_path, point):
    out = tmp_path / "run"
    cmd = ["run", str(JAMES), "--out", str(out), *JAMES_RUN]
    first = confsm(*cmd)
    interrupt(out, point, first, first, signal.SIGINT)
    assert first.finish() == 130, first.seen[-40:]
    check_stopped(out, point)
    again = confsm(*cmd, "--resume")
    again.wait_for(SAME_RUN)
    assert again.finish() == 0, again.seen[-40:]
    check_same_run(out, james_reference, 2, first, again)  # an embedded world per session


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_a_learner_killed_and_resumed_against_its_simulator_is_the_same_run(
    james_reference, tmp_path, daemon_pair, point
):
    _, learn, _ = daemon_pair
    out = tmp_path / "run"
    first = confsm(*learn)
    interrupt(out, point, first, first, signal.SIGKILL)
    first.finish()
    check_stopped(out, point)
    again = confsm(*learn, "--resume")
    again.wait_for(SAME_RUN)
    assert again.finish() == 0, again.seen[-40:]
    check_same_run(out, james_reference, 1, first, again)  # the one simulator


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_a_run_whose_simulator_is_killed_resumed_on_a_new_one_is_the_same_run(
    james_reference, tmp_path, daemon_pair, point
):
    robot, learn, sims = daemon_pair
    out = tmp_path / "run"
    first = confsm(*learn)
    interrupt(out, point, first, sims[0], signal.SIGKILL)
    assert first.finish() == EXIT_ROBOT_LOST, first.seen[-40:]
    check_stopped(out, point)
    sims.append(start_sim(robot))
    again = confsm(*learn, "--resume")
    again.wait_for(SAME_RUN)
    assert again.finish() == 0, again.seen[-40:]
    check_same_run(out, james_reference, 2, first, again)  # the killed simulator, the new one
