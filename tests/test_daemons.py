"""The two daemons as a user runs them: README's commands store the embedded run's samples, a world with no
learner serves loggers (python-can's `can.logger`), a world loop that dies takes its liveliness token and
its daemon with it, and a world's state (`drivers.sim_state`) fetched and loaded gives the same motion."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from test_e2e import confsm, finish
from test_lockstep import EPOCH, JAMES, JAMES_ROBOT, JAMES_SMALL, metrics
from transport_rigs import free_zenoh_channel, readline

from confsm.run.folder import STORE
from confsm.run.store import comparable_rows
from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl
from drivers.clock import Clock
from drivers.liveliness import LivelinessWatcher
from drivers.robot import load_robot
from drivers.sim_state import SimStateError, fetch_state, load_state
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from sim_bridge.daemon import SimBridge

ROOT = Path(__file__).resolve().parents[1]
WAIT = 120.0


def readme_commands(section: str) -> list[str]:
    """The indented `confsm ...` lines of a README section, as written."""
    text = (ROOT / "README.md").read_text()
    body = text.split(f"\n{section}\n", 1)[1].split("\n#", 1)[0]
    return [line.strip() for line in body.splitlines() if re.match(r"    confsm ", line)]


def relative_samples(run: Path) -> list[tuple]:
    return comparable_rows(run / STORE)


@pytest.mark.slow
def test_readme_two_daemons_store_the_embedded_samples(tmp_path):
    sim_line, learn_line = readme_commands("### Two daemons")
    finish(confsm("run", str(JAMES), "--out", str(tmp_path / "embedded"), *JAMES_SMALL))
    # As written, on a channel and port of this test's own, with the small run's settings.
    own = [f"can.bus.channel={free_zenoh_channel('pair')}", f"zenoh.listen=[{free_tcp_endpoint()}]"]
    sim = confsm(*shlex.split(sim_line)[1:], *[f"--set={o}" for o in own])
    try:
        learn = shlex.split(learn_line)[1:]
        learn[learn.index("--out") + 1] = str(tmp_path / "daemons")
        small = [o for o in JAMES_SMALL if "sim.epoch" not in o]  # the daemon's epoch is its own start
        finish(confsm(*learn, *small, *[f"--set=robot.{o}" for o in own]))
    finally:
        sim.send_signal(subprocess.signal.SIGINT)
        out, _ = sim.communicate(timeout=WAIT)
    assert sim.returncode == 130 and "Traceback" not in out, out[-2000:]
    assert relative_samples(tmp_path / "daemons") == relative_samples(tmp_path / "embedded")
    assert metrics(tmp_path / "daemons") == metrics(tmp_path / "embedded")


@pytest.mark.slow
def test_readme_logger_example_records_a_world_with_no_learner(tmp_path):
    """README "How time works": `confsm sim ... &` then python-can's logger, with no learner, as written (on a
    channel and port of the test's own): the cards' broadcasts in robot time."""
    text = (ROOT / "README.md").read_text().split("\n## How time works\n", 1)[1].split("\n## ", 1)[0]
    sim_line, logger_line = (
        ln.split("#")[0].strip().rstrip("&").strip() for ln in text.splitlines() if ln[:6] == " " * 6
    )
    channel = free_zenoh_channel("idle")
    own = [f"can.bus.channel={channel}", f"zenoh.listen=[{free_tcp_endpoint()}]", f"sim.epoch={EPOCH}"]
    sim = confsm(*shlex.split(sim_line)[1:], *[f"--set={o}" for o in own])
    log = tmp_path / "idle.asc"
    try:
        while " up " not in (line := readline(sim, WAIT)):
            assert line, "confsm sim did not come up"
        cmd = shlex.split(logger_line)
        cmd[0], cmd[cmd.index("-c") + 1], cmd[cmd.index("-f") + 1] = sys.executable, channel, str(log)
        logger = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert "Connected to" in readline(logger, WAIT)
            threading.Event().wait(1.0)  # the world runs paced at real time: ~200 broadcasts a second
        finally:
            logger.send_signal(subprocess.signal.SIGINT)
            logger.communicate(timeout=WAIT)
    finally:
        sim.send_signal(subprocess.signal.SIGTERM)
        out, _ = sim.communicate(timeout=WAIT)
    assert sim.returncode == 143, out[-2000:]
    frames = re.findall(r"^\s*(\d+\.\d+)\s+\d+\s+[0-9A-Fa-f]+x?\s+Rx", log.read_text(), re.M)
    assert len(frames) > 20, log.read_text()[:2000]
    assert all(0 <= float(t) < 3600 for t in frames)  # relative to the file's start, the simulator's epoch


def lockstep_world(sync: str = "lockstep"):
    channel = free_zenoh_channel("state")
    robot = load_robot(JAMES_ROBOT, [f"sim.sync={sync}", f"sim.epoch={EPOCH}", f"can.bus.channel={channel}"])
    session = open_session(ZenohConfig(listen=[free_tcp_endpoint()], connect=[]))
    return robot, session, SimBridge(robot, session=session).start()


@pytest.mark.slow
def test_a_world_loop_that_dies_takes_its_token_at_once():
    robot, session, bridge = lockstep_world()
    failed, gone = threading.Event(), threading.Event()
    watcher = LivelinessWatcher(session, robot.name, lambda d, alive: d == "sim" and not alive and gone.set())
    in_time: list[bool] = []
    judge = threading.Thread(target=lambda: failed.wait(WAIT) and in_time.append(gone.wait(1.0)))
    judge.start()
    try:
        with Clock(session, robot.name, first_timeout=WAIT) as clock:
            clock.now()

            def broken(n: int = 1) -> None:
                failed.set()
                raise RuntimeError("injected: physics diverged")

            bridge.world.step_ms = broken
            assert not clock.wait_for(lambda: False, 3.0, until=EPOCH + 1.0)  # the world never gets there
        judge.join()
        assert in_time == [True], "the robot's token outlived its world loop by over 1 s"
        assert bridge.wait(WAIT) and "injected" in str(bridge.error)
    finally:
        failed.set()
        watcher.close()
        bridge.stop()
        session.close()


def test_confsm_sim_whose_world_loop_dies_exits_1_with_one_line(tmp_path):
    """A failure injected into the world loop (a module of the test's, not of the project) ends `confsm sim`."""
    (tmp_path / "inject.py").write_text(
        "from sim_bridge.world import World\n"
        "step = World.step_ms\n"
        "def failing(self, n=1):\n"
        "    if self.ms > 200:\n"
        "        raise RuntimeError('injected: physics diverged')\n"
        "    step(self, n)\n"
        "World.step_ms = failing\n"
    )
    own = [f"can.bus.channel={free_zenoh_channel('dies')}", f"zenoh.listen=[{free_tcp_endpoint()}]"]
    code = "import sys, inject; from confsm.cli import main; sys.exit(main(sys.argv[1:]))"
    args = [sys.executable, "-c", code, "sim", str(JAMES_ROBOT), *[f"--set={o}" for o in own]]
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=WAIT)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback" not in done.stderr + done.stdout
    failed = [ln for ln in done.stderr.splitlines() if "robot side failed" in ln]
    assert len(failed) == 1 and "injected: physics diverged" in failed[0] and "james" in failed[0], done.stderr


def _moves(clock: Clock, mc: MotionControl, targets: list[tuple[float, float]]) -> list[tuple[float, ...]]:
    """Each target in turn, 0.3 s of robot time apart: where the joints are then (exact floats)."""
    seen = []
    for q in targets:
        mc.position_move(list(q), joints=[0, 1])
        clock.sleep_until(clock.now() + 0.3, timeout=WAIT)
        angles, stamps = mc.encoders()
        seen.append((clock.now(), *angles.tolist(), *stamps.tolist()))
    return seen


def test_a_fetched_state_loaded_into_a_new_world_gives_the_same_motion():
    """Fetch a world's state between moves, go on; a second world armed with the state repeats the moves
    bit for bit (as a resumed run repeats its steps), and a world refuses a state while a learner is attached."""
    first = [(-20.0, 10.0), (-40.0, 25.0)]
    then = [(-10.0, 35.0), (-55.0, 5.0), (-30.0, 30.0)]
    runs = []
    state = None
    for arm in (False, True):
        robot, session, bridge = lockstep_world(sync="auto")
        bus = make_bus(robot.can.bus)
        try:
            if arm:
                load_state(session, robot.name, state, timeout=WAIT)
            joints = robot.can.parts["right_arm"].joints
            with (
                Clock(session, robot.name, first_timeout=WAIT) as clock,
                MotionControl("right_arm", joints, bus, clock=clock) as mc,
            ):
                mc.set_control_mode("position")
                if not arm:
                    _moves(clock, mc, first)
                    state = fetch_state(session, robot.name, timeout=WAIT)
                else:
                    with pytest.raises(SimStateError, match="attached"):
                        load_state(session, robot.name, state, timeout=WAIT)
                runs.append(_moves(clock, mc, then))
        finally:
            bus.shutdown()
            bridge.stop()
            session.close()
    assert state is not None
    assert runs[0] == runs[1]


def test_a_state_of_another_robot_is_refused_in_one_line():
    robot, session, bridge = lockstep_world()
    try:
        with pytest.raises(SimStateError, match=r"not a state of this world"):
            load_state(session, robot.name, b"\x81\xa7version\x01", timeout=WAIT)
    finally:
        bridge.stop()
        session.close()


def test_two_learners_share_an_auto_world_each_in_lockstep():
    """Two clients on one `auto` world, each moving its own joints: both get there; the world advances only
    while both wait (each one's robot time moved only by its own waits and the other's)."""
    robot, session, bridge = lockstep_world(sync="auto")
    joints = robot.can.parts["right_arm"].joints
    results: dict[int, object] = {}

    def learner(which: list[int], targets: list[tuple[float, float]]) -> None:
        bus = make_bus(robot.can.bus)
        try:
            with (
                Clock(session, robot.name, first_timeout=WAIT) as clock,
                MotionControl("right_arm", joints, bus, clock=clock) as mc,
            ):
                mc.set_control_mode("position", joints=which)
                for q in targets:
                    mc.position_move(list(q), joints=which)
                    clock.sleep_until(clock.now() + 1.0, timeout=WAIT)
                results[which[0]] = mc.encoders(joints=which)[0]
        except Exception as e:  # reported by the assertion below
            results[which[0]] = e
        finally:
            bus.shutdown()

    try:
        threads = [
            threading.Thread(target=learner, args=([0, 1], [(-20.0, 10.0), (-40.0, 25.0)])),
            threading.Thread(target=learner, args=([2, 3], [(30.0, 50.0), (10.0, 70.0)])),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT)
        assert sorted(results) == [0, 2], results
        assert all(not isinstance(r, Exception) for r in results.values()), results
        assert results[0] == pytest.approx([-40.0, 25.0], abs=1.0) and results[2] == pytest.approx(
            [10.0, 70.0], abs=1.0
        )
    finally:
        bridge.stop()
        session.close()


def test_joining_a_running_lockstep_world_waits_out_no_barrier():
    """A client joining a world whose cards have sent frames before its bus opened waits for none of them:
    a tick's barrier counts only the frames of the advance to it (stamped after the stop before)."""
    robot, session, bridge = lockstep_world(sync="auto")
    joints = robot.can.parts["right_arm"].joints
    first_moved, done = threading.Event(), threading.Event()
    clocks: dict[str, Clock] = {}

    def first() -> None:
        bus = make_bus(robot.can.bus)
        try:
            with (
                Clock(session, robot.name, first_timeout=WAIT) as clock,
                MotionControl("right_arm", joints, bus, clock=clock) as mc,
            ):
                clocks["first"] = clock
                mc.set_control_mode("position", joints=[0, 1])
                mc.position_move([-30.0, 20.0], joints=[0, 1])
                clock.sleep_until(clock.now() + 1.0, timeout=WAIT)
                first_moved.set()
                while not done.is_set():  # keeps the world going while the second joins
                    clock.sleep_until(clock.now() + 0.1, timeout=WAIT)
        finally:
            bus.shutdown()

    runner = threading.Thread(target=first)
    runner.start()
    try:
        assert first_moved.wait(WAIT)
        bus = make_bus(robot.can.bus)
        try:
            with (
                Clock(session, robot.name, first_timeout=WAIT) as clock,
                MotionControl("right_arm", joints, bus, clock=clock) as mc,
            ):
                for _ in range(5):
                    clock.sleep_until(clock.now() + 0.2, timeout=WAIT)
                    angles = mc.encoders(joints=[0, 1])[0]
                assert angles == pytest.approx([-30.0, 20.0], abs=1.0)
                assert clock.barrier_timeouts == 0
        finally:
            bus.shutdown()
    finally:
        done.set()
        runner.join(WAIT)
        bridge.stop()
        session.close()
    assert clocks["first"].barrier_timeouts == 0
