"""The learner watches the robot side's liveliness (issue #13 point 4), HIL: a `confsm learn` daemon against
a `confsm sim` daemon that is killed mid-run. The learner says so in one line, then exits (status 3,
resumable) or waits for a new simulator and goes on; every stored step names the robot instance that
took it. Waits are bounded wall timeouts; nothing asserts a duration."""

from __future__ import annotations

import signal
import time
import uuid
from pathlib import Path

import pytest
from test_clock_liveliness import routed

from confsm.run.robot_watch import EXIT_ROBOT_LOST, RobotLost, RobotWatch
from drivers.clock import Clock, ClockPublisher
from drivers.liveliness import declare_alive
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from tests import helpers
from tests.helpers import Lines, store_rows

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs/experiments/james_active.yaml"
ROBOT = ROOT / "configs/robots/james.yaml"
WAIT = 240.0  # generous: two busy cores
SMALL = [
    "--set=epochs=4",
    "--set=steps_per_epoch=6",
    "--set=iterations=50",
    "--set=tasks.reach.evaluation.targets=2",
    "--set=tasks.reach.evaluation.steps=1",
    "--set=tasks.reach.evaluation.prediction_samples=20",
]
LOST = "confsm: robot james lost: james/alive/sim vanished"


def confsm(*args: str) -> Lines:
    """A `confsm` command and its merged output, line by line (waits bounded by WAIT)."""
    return helpers.confsm(*args, timeout=WAIT)


def rows(store: Path) -> list[tuple]:
    """(epoch, step, robot) of every stored step."""
    return store_rows(store, "epoch, step, robot")


def robot_sets(tmp_path: Path) -> list[str]:
    return [
        "can.bus.interface=zenoh",
        f"can.bus.channel=lost{uuid.uuid4().hex[:8]}",
        f"zenoh.listen=[{free_tcp_endpoint()}]",
        "sim.realtime_factor=max",
        f"sim.cache_dir={tmp_path}",
    ]


def start_sim(robot: list[str]) -> Lines:
    sim = confsm("sim", str(ROBOT), *[f"--set={o}" for o in robot])
    sim.wait_for("confsm sim: james up")
    return sim


def wait_rows(store: Path, n: int, learner: Lines) -> list[tuple]:
    deadline = time.monotonic() + WAIT
    while len(got := rows(store)) < n:
        assert learner.proc.poll() is None, learner.seen[-40:]
        assert time.monotonic() < deadline, "the learner took too few steps in time"
        time.sleep(0.05)
    return got


@pytest.mark.slow
def test_a_learner_whose_simulator_is_killed_exits_in_one_line_and_resumes_onto_a_new_one(tmp_path):
    robot = robot_sets(tmp_path)
    out = tmp_path / "run"
    learn = ["learn", str(JAMES), "--out", str(out), *SMALL, *[f"--set=robot.{o}" for o in robot]]
    sim = start_sim(robot)
    try:
        learner = confsm(*learn)
        wait_rows(out / "samples.sqlite", 3, learner)
        sim.kill()
        _, line = learner.wait_for(LOST, timeout=60)
        assert "exiting (on_robot_lost: exit)" in line and "--resume" in line
        assert learner.finish(60) == EXIT_ROBOT_LOST
        assert not any("Traceback" in x for x in learner.seen), learner.seen[-40:]
        before = rows(out / "samples.sqlite")
        first = {r[2] for r in before}
        assert len(first) == 1 and None not in first  # every step names the one instance that took it

        sim = start_sim(robot)
        again = confsm(*learn, "--resume")
        again.wait_for("resumed onto a new instance of robot james")
        assert again.finish() == 0, again.seen[-40:]
    finally:
        sim.kill()
    after = rows(out / "samples.sqlite")
    assert after[: len(before)] == before
    assert [(e, s) for e, s, _ in after] == [(e, s) for e in range(1, 5) for s in range(6)]
    instances = list(dict.fromkeys(r[2] for r in after))
    assert len(instances) == 2 and None not in instances  # the two simulators' samples are told apart


@pytest.mark.slow
def test_a_waiting_learner_goes_on_with_a_new_simulator(tmp_path):
    robot = robot_sets(tmp_path)
    out = tmp_path / "run"
    learn = ["learn", str(JAMES), "--out", str(out), *SMALL, "--set=on_robot_lost=wait"]
    sim = start_sim(robot)
    try:
        learner = confsm(*learn, *[f"--set=robot.{o}" for o in robot])
        wait_rows(out / "samples.sqlite", 3, learner)
        sim.kill()
        assert "waiting for it to return" in learner.wait_for(LOST, timeout=60)[1]
        sim = start_sim(robot)
        learner.wait_for("resumed onto a new instance of robot james")
        assert learner.finish() == 0, learner.seen[-40:]
    finally:
        sim.kill()
    stored = rows(out / "samples.sqlite")
    assert [(e, s) for e, s, _ in stored] == [(e, s) for e in range(1, 5) for s in range(6)]
    assert len({r[2] for r in stored}) == 2


@pytest.mark.slow
def test_a_learner_stopped_past_its_lease_says_so_in_one_line_and_exits_resumable(tmp_path):
    """Old code (issue 25): a learner stopped (SIGSTOP) longer than its Zenoh lease is dropped by the simulator,
    then said "robot james lost: james/alive/sim vanished" although the simulator was up. Now the line says
    that this learner was stopped, and the run exits resumable."""
    robot = [*robot_sets(tmp_path), "zenoh.lease_ms=1000"]  # dropped after 1 s without a word from it
    out = tmp_path / "run"
    sim = start_sim(robot)
    try:
        learner = confsm("learn", str(JAMES), "--out", str(out), *SMALL, *[f"--set=robot.{o}" for o in robot])
        wait_rows(out / "samples.sqlite", 2, learner)
        learner.proc.send_signal(signal.SIGSTOP)
        time.sleep(4.0)  # four leases: the simulator drops it
        learner.proc.send_signal(signal.SIGCONT)
        _, line = learner.wait_for("confsm: robot james lost:", timeout=60)
        assert "this learner was stopped for" in line and "the robot may still be up" in line, line
        assert "--resume" in line
        assert learner.finish(60) == EXIT_ROBOT_LOST
        assert not any("Traceback" in x for x in learner.seen), learner.seen[-40:]
        assert sim.proc.poll() is None  # the simulator was up all along
    finally:
        sim.kill()


def test_the_watch_cancels_the_waits_in_the_time_of_a_robot_that_vanished(session, zenoh_endpoint):
    """No signal: the wait itself raises RobotLost (said) once the token is gone, before its 30 s timeout."""
    peer = open_session(ZenohConfig(connect=[zenoh_endpoint]))
    said: list[str] = []
    watch = RobotWatch(session, "james", "exiting", say=said.append)
    try:
        token = declare_alive(peer, "james", "sim")
        watch.find(20)
        with Clock(session, "james", first_timeout=0.05) as clock, ClockPublisher(peer, "james") as pub:
            routed(clock, pub)
            watch.cancels(clock)
            token.undeclare()
            with pytest.raises(RobotLost) as lost:
                clock.sleep_until(5.0, timeout=30)  # the robot's time stopped at 1.0
        assert lost.value.said and str(lost.value) == f"{LOST}; exiting" and said == [str(lost.value)]
    finally:
        watch.close()
        peer.close()


@pytest.mark.slow
def test_a_learner_without_a_robot_says_so_in_one_line(tmp_path):
    robot = ["can.bus.interface=zenoh", f"can.bus.channel=none{uuid.uuid4().hex[:8]}"]
    robot += [f"zenoh.listen=[{free_tcp_endpoint()}]"]
    learner = confsm("learn", str(JAMES), "--out", str(tmp_path / "run"), *[f"--set=robot.{o}" for o in robot])
    try:
        _, line = learner.wait_for("confsm: waiting for robot james:", timeout=60)
        assert "james/alive/sim or james/alive/robot" in line and "tcp/127.0.0.1:" in line
    finally:
        learner.kill()
