"""One robot time and lockstep: the world advances only while its clients wait, and the same seed gives the same run.

The first tests drive a lockstep `SimBridge` with a `Clock` client in this process; the others run
`confsm run` twice (James, and iCub staged) and `confsm sim` + `confsm learn` against the embedded
run, and compare the sample stores and metrics.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import threading
from datetime import datetime
from pathlib import Path

import pytest
from test_e2e import confsm, finish
from transport_rigs import free_zenoh_channel, readline

from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl
from drivers.clock import Clock
from drivers.robot import load_robot
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from sim_bridge.daemon import SimBridge

ROOT = Path(__file__).resolve().parents[1]
JAMES_ROBOT = ROOT / "configs/robots/james.yaml"
JAMES = ROOT / "configs/experiments/james_least_confident_fixed.yaml"
ICUB = ROOT / "configs/experiments/icub_fixation_reaching.yaml"
EPOCH = 1767225600.0  # 2026-01-01 00:00:00 UTC
WAIT = 60.0
WALL_FIELDS = ("wall_time", "explore_s", "learn_s", "eval_s")


@pytest.fixture
def world(monkeypatch):
    """A lockstep James on a virtual bus with its own session listening on loopback: (bridge, session, endpoint)."""
    monkeypatch.setenv("MUJOCO_GL", "egl")
    channel = free_zenoh_channel("lock")
    robot = load_robot(JAMES_ROBOT, ["sim.sync=lockstep", f"sim.epoch={EPOCH}", f"can.bus.channel={channel}"])
    endpoint = free_tcp_endpoint()
    session = open_session(ZenohConfig(listen=[endpoint], connect=[]))
    bridge = SimBridge(robot, session=session).start()
    try:
        yield bridge, session, endpoint
    finally:
        bridge.stop()
        session.close()


def test_robot_time_starts_at_the_epoch_and_moves_only_while_the_client_waits(world):
    bridge, session, endpoint = world
    with Clock(session, "james", first_timeout=WAIT) as clock:
        assert clock.now() == EPOCH and clock.lockstep
        t = clock.sleep_until(EPOCH + 0.25, timeout=WAIT)
        assert t == pytest.approx(EPOCH + 0.25, abs=1e-9) and bridge.world.ms == 250
        # The client computes (it waits for nothing in robot time): the world holds still.
        threading.Event().wait(0.3)
        assert bridge.world.ms == 250 and clock.now() == t
        assert clock.wait(0.01, timeout=WAIT) == pytest.approx(EPOCH + 0.26, abs=1e-9)


def test_queries_are_answered_at_the_current_robot_time_and_frames_carry_it(world):
    bridge, session, endpoint = world
    robot = bridge.cfg
    bus = make_bus(robot.can.bus)
    seen: list = []
    with Clock(session, "james", first_timeout=WAIT) as clock:
        tap = make_bus(robot.can.bus)  # a plain python-can node on the same bus, as a logger would be
        try:
            with MotionControl("right_arm", robot.can.parts["right_arm"].joints, bus, clock=clock) as mc:
                ms = bridge.world.ms
                modes = mc.control_modes()
                assert len(modes) == 4 and bridge.world.ms == ms  # answered without advancing the world
                mc.set_control_mode("position")
                pos, stamps = mc.encoders()
                assert (stamps <= clock.now()).all() and (stamps >= EPOCH).all()
            while (msg := tap.recv(0.2)) is not None:
                seen.append(msg)
        finally:
            tap.shutdown()
            bus.shutdown()
    host = [m for m in seen if (m.arbitration_id >> 4) & 0xF == 0]
    boards = [m for m in seen if (m.arbitration_id >> 4) & 0xF != 0]
    assert host and boards
    assert all(EPOCH <= m.timestamp < EPOCH + 10 for m in seen), "a frame is not stamped in robot time"


def test_a_client_that_vanishes_no_longer_holds_the_world(world):
    bridge, session, endpoint = world
    other = open_session(ZenohConfig(listen=[], connect=[endpoint]))
    with Clock(session, "james", first_timeout=WAIT) as waiter:
        busy = Clock(other, "james", first_timeout=WAIT)
        busy.now()  # joined; it never waits, so the world holds for it
        done = threading.Event()
        result: list[float] = []

        def sleeper() -> None:
            result.append(waiter.sleep_until(EPOCH + 0.1, timeout=WAIT))
            done.set()

        # The waiter's main thread hands its turn to the sleeper thread for the duration.
        with waiter.fork(1):
            thread = threading.Thread(target=lambda: _as_participant(waiter, sleeper))
            thread.start()
            assert not done.wait(0.5) and bridge.world.ms == 0
            other.close()  # the busy client's session ends: its liveliness token vanishes
            assert done.wait(WAIT)
            thread.join(WAIT)
        assert result == [pytest.approx(EPOCH + 0.1, abs=1e-9)]


def _as_participant(clock: Clock, fn) -> None:
    with clock.participant("worker"):
        fn()


# ---------------------------------------------------------------- a lossy bus (issue 25)


@pytest.fixture
def lossy_world(monkeypatch):
    """A lockstep James whose bus is `faulty` on what it sends (no loss until `lose_next`): (bridge, session, the
    bus config for the host, without its `apply_to`)."""
    monkeypatch.setenv("MUJOCO_GL", "egl")
    bus = {"interface": "faulty", "wrapped": {"interface": "local", "channel": free_zenoh_channel("lossy")}}
    sets = ["sim.sync=lockstep", f"sim.epoch={EPOCH}", f"can.bus={ {**bus, 'apply_to': 'send'} }"]
    robot = load_robot(JAMES_ROBOT, sets)
    session = open_session(ZenohConfig(listen=[free_tcp_endpoint()], connect=[]))
    bridge = SimBridge(robot, session=session).start()
    try:
        yield bridge, session, bus
    finally:
        bridge.stop()
        session.close()


def lose_next(bus) -> None:
    """The next frame `bus` (a FaultBus) sends or receives, as its `apply_to` says, is lost; then none."""
    (faults,) = bus._faults.values()
    apply = faults.apply

    def once(msg, now):
        faults.apply = apply
        faults.counts.frames += 1
        faults.counts.dropped += 1
        return []

    faults.apply = once


@pytest.mark.parametrize("side", ["host", "world"])
def test_a_query_or_reply_the_bus_loses_costs_one_retry_of_robot_time_and_the_world_goes_on(lossy_world, side):
    """Old code: a query the host's bus lost was counted as sent, so the world waited for it for good (the
    query then raised ReplyTimeout); a reply the world's bus lost held the world for a share of the reply
    timeout in wall time. Now the world goes on, and the lost frame costs one `retry_after` of robot time."""
    bridge, session, bus = lossy_world
    host = make_bus({**bus, "apply_to": "send"})
    try:
        with Clock(session, "james", first_timeout=WAIT) as clock:
            joints = bridge.cfg.can.parts["right_arm"].joints
            with MotionControl("right_arm", joints, host, clock=clock, reply_timeout=10.0) as mc:
                t0 = clock.now()
                lose_next(host if side == "host" else bridge.bus)
                assert len(mc.control_modes()) == 4
                assert mc.retried == {"GET_CONTROL_MODE": 1}
                assert clock.now() - t0 == pytest.approx(mc.retry_after, abs=1.5e-3)
                assert clock.wait(0.1, timeout=WAIT) == pytest.approx(clock.now())  # and on it goes
                assert clock.barrier_timeouts == 0
    finally:
        host.shutdown()


def test_a_broadcast_the_hosts_bus_loses_on_arrival_costs_no_barrier_timeout(lossy_world):
    """Old code: the tick barrier waited for a POSITION broadcast the host's bus had dropped on arrival, a
    second of wall time each (`barrier_timeouts`). Now a frame lost on its way in counts as received."""
    bridge, session, bus = lossy_world
    host = make_bus({**bus, "apply_to": "recv"})
    try:
        with Clock(session, "james", first_timeout=WAIT) as clock:
            joints = bridge.cfg.can.parts["right_arm"].joints
            with MotionControl("right_arm", joints, host, clock=clock) as mc:
                mc.encoders()
                lose_next(host)  # the world holds: the next frame is a broadcast of the advance below
                clock.wait(0.1, timeout=WAIT)
                assert host.stats.recv.dropped == 1 and clock.barrier_timeouts == 0
                mc.encoders()  # fresh: the broadcasts after the lost one arrived
    finally:
        host.shutdown()


# ---------------------------------------------------------------- same seed, same run


def samples(run: Path) -> list[tuple]:
    con = sqlite3.connect(f"file:{run / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        # every column but the row id and the robot instance (each run has its own simulator)
        cols = [r[1] for r in con.execute("PRAGMA table_info(samples)") if r[1] not in ("id", "robot")]
        return con.execute(f"SELECT {', '.join(cols)} FROM samples ORDER BY task, epoch, step").fetchall()
    finally:
        con.close()


def metrics(run: Path) -> list[dict]:
    """metrics.jsonl without its wall-time fields."""
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        m = {k: v for k, v in json.loads(line).items() if k not in WALL_FIELDS}
        for t in m["tasks"].values():
            t.pop("us_per_iteration", None)
        out.append(m)
    return out


JAMES_SMALL = [
    "--set=epochs=3",
    "--set=steps_per_epoch=10",
    "--set=iterations=100",
    "--set=tasks.reach.evaluation.every=3",
    "--set=tasks.reach.evaluation.targets=2",
    "--set=tasks.reach.evaluation.steps=2",
    "--set=tasks.reach.evaluation.prediction_samples=10",
    f"--set=robot.sim.epoch={EPOCH}",
]


@pytest.mark.slow
def test_james_same_seed_same_run_and_another_seed_another(tmp_path):
    runs = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        runs[name] = tmp_path / name
        finish(confsm("run", str(JAMES), "--out", str(runs[name]), f"--set=seed={seed}", *JAMES_SMALL))
    a, b, c = (samples(runs[n]) for n in "abc")
    assert len(a) == 30 and a == b
    assert metrics(runs["a"]) == metrics(runs["b"])
    assert a != c


@pytest.mark.slow
def test_icub_staged_same_seed_same_run(tmp_path):
    small = ["epochs=1", "iterations=50", "tasks.fixation.steps_per_epoch=6", "tasks.reaching.steps_per_epoch=3"]
    for t in ("fixation", "reaching"):
        small += [f"tasks.{t}.evaluation.{k}" for k in ("targets=2", "steps=1", "prediction_samples=10")]
    small += ["tasks.reaching.evaluation.settle_steps=1", f"robot.sim.epoch={EPOCH}"]
    for name in "ab":
        finish(confsm("run", str(ICUB), "--out", str(tmp_path / name), *[f"--set={o}" for o in small]))
    a, b = samples(tmp_path / "a"), samples(tmp_path / "b")
    assert [r[0] for r in a] == ["fixation"] * 6 + ["reaching"] * 3
    assert a == b
    assert metrics(tmp_path / "a") == metrics(tmp_path / "b")


@pytest.mark.slow
def test_daemons_in_lockstep_give_the_embedded_samples(tmp_path):
    small = [*JAMES_SMALL, "--set=epochs=1"]
    finish(confsm("run", str(JAMES), "--out", str(tmp_path / "embedded"), *small))
    channel = free_zenoh_channel("daemons")
    robot = [
        "can.bus.interface=zenoh",
        f"can.bus.channel={channel}",
        f"zenoh.listen=[{free_tcp_endpoint()}]",
        "sim.sync=lockstep",
        f"sim.epoch={EPOCH}",
    ]
    sim = confsm("sim", str(JAMES_ROBOT), *[f"--set={o}" for o in robot])
    try:
        learn = ["learn", str(JAMES), "--out", str(tmp_path / "daemons"), *small]
        finish(confsm(*learn, *[f"--set=robot.{o}" for o in robot]))
    finally:
        sim.terminate()
        sim.communicate(timeout=WAIT)
    assert samples(tmp_path / "daemons") == samples(tmp_path / "embedded")


# ---------------------------------------------------------------- logs in one clock


@pytest.mark.slow
def test_can_logger_writes_blf_and_asc_in_robot_time(tmp_path):
    import can

    channel = free_zenoh_channel("log")
    robot_over = ["can.bus.interface=zenoh", f"can.bus.channel={channel}", f"sim.epoch={EPOCH}"]
    robot_over += [f"zenoh.listen=[{free_tcp_endpoint()}]", "sim.sync=lockstep"]
    sim = confsm("sim", str(JAMES_ROBOT), *[f"--set={o}" for o in robot_over])
    loggers = []
    try:
        while " up " not in (line := readline(sim, WAIT)):
            assert line, "confsm sim did not come up"
        for ext in ("blf", "asc"):
            cmd = [sys.executable, "-m", "can.logger", "-i", "zenoh", "-c", channel, "-f", str(tmp_path / f"run.{ext}")]
            loggers.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        for lg in loggers:
            assert "Connected to" in readline(lg, WAIT)
        robot = load_robot(JAMES_ROBOT, robot_over)
        session = open_session(ZenohConfig(listen=[], connect=list(robot.zenoh.listen)))
        bus = make_bus(robot.can.bus)
        try:
            joints = robot.can.parts["right_arm"].joints
            with (
                Clock(session, "james", first_timeout=WAIT) as clock,
                MotionControl("right_arm", joints, bus, clock=clock) as mc,
            ):
                for _ in range(5):
                    mc.control_modes()
                mc.encoders()
        finally:
            bus.shutdown()
            session.close()
    finally:
        for lg in loggers:
            lg.send_signal(2)
            lg.communicate(timeout=WAIT)
        sim.terminate()
        sim.communicate(timeout=WAIT)
    # ASC stamps are relative to the first frame, whose date heads the trigger block.
    lines = (tmp_path / "run.asc").read_text().splitlines()
    block = [x for x in lines if x.lower().startswith("begin triggerblock")]
    start = datetime.fromtimestamp(EPOCH)
    assert len(block) == 1 and f"{start:%a %b %d %H:%M:%S}" in block[0] and block[0].endswith(f"{start:%Y}")
    for reader, start in ((can.BLFReader(tmp_path / "run.blf"), EPOCH), (can.ASCReader(tmp_path / "run.asc"), 0.0)):
        msgs = list(reader)
        if isinstance(reader, can.BLFReader):
            assert EPOCH <= reader.start_timestamp < EPOCH + 60  # the file starts in the simulator's clock
        assert msgs and all(start <= m.timestamp < start + 60 for m in msgs)
        # GET_CONTROL_MODE (7) requests from the host, and the boards' replies echoing data[0]
        requests = [m for m in msgs if m.arbitration_id >> 8 == 0 and (m.arbitration_id >> 4) & 0xF == 0]
        replies = [m for m in msgs if m.arbitration_id >> 8 == 0 and m.arbitration_id & 0xF == 0]
        latencies = []
        for q in requests:
            if q.data[0] & 0x7F != 7:
                continue
            board = q.arbitration_id & 0xF
            answer = next(r for r in replies if (r.arbitration_id >> 4) & 0xF == board and r.data[0] == q.data[0]
                          and r.timestamp >= q.timestamp)  # fmt: skip
            latencies.append(answer.timestamp - q.timestamp)
        # In lockstep a card answers at the robot time of the query: latency 0 in robot time.
        assert len(latencies) >= 10 and all(0 <= x < 1e-6 for x in latencies)
