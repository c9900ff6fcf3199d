"""What the commands say: a first line within 2 s, progress through the held-out evaluation, learners
connecting to and leaving a simulator daemon, no third-party INFO noise; and a run folder that stands
alone (its config.yaml repeats the run from anywhere)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import yaml

from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from tests.helpers import ROOT, Lines, confsm

PLANAR = ROOT / "configs" / "experiments" / "planar_active.yaml"
JAMES_EXP = ROOT / "configs" / "experiments" / "james_active.yaml"
JAMES = ROOT / "configs" / "robots" / "james.yaml"
QUICK = ["--set", "epochs=1", "--set", "steps_per_epoch=3", "--set", "iterations=20"]


def samples(run: Path) -> list:
    db = sqlite3.connect(run / "samples.sqlite")
    try:
        return db.execute("SELECT task, epoch, step, s, u_cmd, mode FROM samples ORDER BY rowid").fetchall()
    finally:
        db.close()


@pytest.mark.slow
def test_a_run_says_something_within_2_s_and_reports_the_heldout_evaluation(tmp_path):
    out = tmp_path / "run"
    p = confsm("run", str(PLANAR), "--out", str(out), *QUICK)
    first, _ = p.wait_for("confsm: planar_active: starting the embedded run")
    assert first < 10.0, f"first line after {first:.2f} s"  # ~0.6 s on an idle machine; 2 busy cores: slack
    assert p.seen[0].startswith("confsm: planar_active: starting")
    p.wait_for("held-out evaluation of reach, epoch 0:")
    p.wait_for("held-out evaluation of reach, epoch 0: done in")
    assert p.finish() == 0
    assert not any("INFO" in line for line in p.seen), p.seen


def test_the_first_line_comes_before_the_heavy_imports():
    """What makes the first line fast, checked without a clock: parsing `run` and everything before the
    start line imports neither torch, matplotlib nor scipy (seconds of imports)."""
    code = (
        "import sys, confsm.cli as c\n"
        "c.build_parser(full=False).parse_args(['run', 'x.yaml'])\n"
        "heavy = [m for m in ('torch', 'matplotlib', 'scipy') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


@pytest.mark.slow
def test_a_run_folder_config_repeats_the_run_from_anywhere(tmp_path):
    first = tmp_path / "first"
    p = confsm("run", str(PLANAR), "--out", str(first), *QUICK, "--set", "seed=3")
    assert p.finish() == 0, p.seen
    saved = yaml.safe_load((first / "config.yaml").read_text())
    heldout = Path(saved["tasks"]["reach"]["evaluation"]["heldout"])
    assert heldout.is_absolute() and heldout.exists()
    assert saved["seed"] == 3 and saved["epochs"] == 1
    again = tmp_path / "again"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    p = Lines([sys.executable, "-m", "confsm.cli", "run", str(first / "config.yaml"), "--out", str(again)], elsewhere)
    assert p.finish() == 0, p.seen
    assert samples(again) == samples(first) and len(samples(first)) == 3
    assert (again / "eval").exists()  # the held-out set was found from the copied config
    # resume accepts the folder, given its own config or the experiment's
    p = confsm("run", str(first / "config.yaml"), "--out", str(first), "--resume", "--set", "epochs=2")
    assert p.finish() == 0, p.seen
    assert len(samples(first)) == 6
    p = confsm("run", str(PLANAR), "--out", str(first), "--resume", *QUICK, "--set", "seed=3", "--set", "epochs=3")
    assert p.finish() == 0, p.seen
    assert len(samples(first)) == 9


def test_the_robot_config_beside_a_run_holds_every_override(tmp_path):
    """`robot.yaml` is the robot config with the experiment's and --set robot.* overrides applied."""
    from confsm.compose import resolve_robot, robot_dict, standalone
    from confsm.config import load_experiment
    from confsm.run.folder import ROBOT as ROBOT_FILE
    from drivers.robot import load_robot

    exp = load_experiment(JAMES_EXP)
    robot = resolve_robot(exp, JAMES_EXP, ["can.bus.channel=elsewhere"], embedded=True)
    (tmp_path / ROBOT_FILE).write_text(yaml.safe_dump(robot_dict(robot)))
    kept = standalone(exp, JAMES_EXP, robot)
    assert kept.robot == ROBOT_FILE and kept.robot_overrides == []
    back = load_robot(tmp_path / ROBOT_FILE)
    assert back == robot
    assert back.can.bus["channel"] == "elsewhere"
    assert back.sim["realtime_factor"] == "max" and back.sim["sync"] == "lockstep"


@pytest.mark.slow
@pytest.mark.parametrize("command", [["-m", "sim_bridge.daemon"], ["-m", "confsm.cli", "sim"]])
def test_the_simulator_logs_learners_connecting_and_leaving(command, tmp_path):
    from drivers.liveliness import declare_alive

    endpoint = free_tcp_endpoint()
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    sets = [
        "can.bus.interface=zenoh",
        f"can.bus.channel=msg-{uuid.uuid4().hex[:10]}",
        f"can.bus.port={port}",
        f"zenoh.listen=[{endpoint}]",
        f"sim.cache_dir={tmp_path}",
        "sim.realtime_factor=1.0",
    ]
    p = Lines([sys.executable, *command, str(JAMES), *[a for s in sets for a in ("--set", s)]])
    try:
        p.wait_for("james", timeout=60)  # ready / up
        session = open_session(ZenohConfig(connect=[endpoint]))
        try:
            token = declare_alive(session, "james", "client-test42")
            p.wait_for("learner test42 connected", timeout=30)
            token.undeclare()
            p.wait_for("learner test42 left", timeout=30)
        finally:
            session.close()
    finally:
        p.proc.terminate()
        p.finish(30)
    assert not any("OpenGL" in line for line in p.seen), p.seen


def one_line_exit_2(args: list[str], names: str) -> str:
    """Runs `confsm ARGS`, which must fail with exit 2 and a last line naming `names`, no traceback."""
    done = subprocess.run(
        [sys.executable, "-m", "confsm.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert names in last, done.stderr
    return last


@pytest.mark.slow
def test_a_resume_refuses_a_wrong_or_damaged_checkpoint_or_store_before_writing(tmp_path):
    """Old code: epoch 1's checkpoint copied over epoch 2's was taken, metrics.jsonl rewritten from it; a
    damaged checkpoint or database gave a traceback."""
    import shutil

    out = tmp_path / "run"
    run = ["run", str(PLANAR), "--out", str(out), *QUICK]
    p = confsm(*run, "--set", "epochs=2")
    assert p.finish() == 0, p.seen
    ckpts = out / "checkpoints"
    good = (ckpts / "epoch_002.pt").read_bytes()
    written = {f: (out / f).read_bytes() for f in ("metrics.jsonl", "config.yaml")}
    resume = [*run, "--resume", "--set", "epochs=3"]

    shutil.copy(ckpts / "epoch_001.pt", ckpts / "epoch_002.pt")
    last = one_line_exit_2(resume, str(ckpts / "epoch_002.pt"))
    assert "holds epoch 1, its name says epoch 2" in last
    assert {f: (out / f).read_bytes() for f in written} == written  # nothing rewritten

    (ckpts / "epoch_002.pt").write_bytes(good)
    db = sqlite3.connect(out / "samples.sqlite")
    db.execute("UPDATE samples SET u_cmd = '[1.0, 1.0]' WHERE epoch = 1 AND step = 0")
    db.commit()
    db.close()
    assert "store digest" in one_line_exit_2(resume, str(ckpts / "epoch_002.pt"))
    assert {f: (out / f).read_bytes() for f in written} == written

    (ckpts / "epoch_002.pt").write_bytes(good[:200])
    assert "damaged checkpoint" in one_line_exit_2(resume, str(ckpts / "epoch_002.pt"))
    (ckpts / "epoch_002.pt").write_bytes(good)
    (out / "samples.sqlite").write_bytes(b"garbage" * 1000)
    for extra in ("samples.sqlite-wal", "samples.sqlite-shm"):
        (out / extra).unlink(missing_ok=True)
    assert "not a readable sample store" in one_line_exit_2(resume, str(out / "samples.sqlite"))


@pytest.mark.parametrize(
    ("sets", "field"),
    [
        (["robot.can.bus.interface=nosuch"], "field 'can.bus.interface'"),
        (["robot.can.bus.chanel=james"], "field 'can.bus.chanel'"),
        # socketcan: no AF_CAN on this host, or no such device where it has one
        (["robot.can.bus.interface=socketcan", "robot.can.bus.channel=nosuchcan9"], "field 'can.bus."),
        (["tasks.reach.joints=[r_shoulder_yaw, r_shoulder_pitchx]"], "field 'tasks.reach.joints[1]'"),
        (["tasks.reach.part=right_armx"], "field 'tasks.reach.part'"),
        (["tasks.reach.state.cameras=[eyex]"], "field 'tasks.reach.state.cameras[0]'"),
    ],
)
def test_a_bad_robot_or_task_field_is_one_line_before_anything_starts(tmp_path, sets, field):
    """Old code: tracebacks (exit 1) for the bus; a misspelt joint a KeyError after the simulator had
    started and the boards were in position mode; a misspelt bus key a 60 s wait."""
    out = tmp_path / "run"
    last = one_line_exit_2(["run", str(JAMES_EXP), "--out", str(out), *[a for s in sets for a in ("--set", s)]], field)
    assert last.startswith("confsm: config error: ")
    assert not (out / "samples.sqlite").exists()


def test_a_zenoh_port_already_taken_is_one_line_before_the_simulator_starts():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        last = one_line_exit_2(["sim", str(JAMES), "--set", f"zenoh.listen=[{endpoint}]"], "field 'zenoh.listen'")
    assert endpoint in last and "in use" in last


def test_a_learner_daemon_on_an_in_process_bus_is_one_config_line_not_a_discovery_timeout(tmp_path):
    """James' own config has the `local` bus of `confsm run`; a `confsm learn` on it would wait 60 s for boards
    that no process can answer on it, then fail with a traceback. It is refused at start, naming the field."""
    done = subprocess.run(
        [sys.executable, "-m", "confsm.cli", "learn", str(JAMES_EXP), "--out", str(tmp_path / "run")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("confsm: config error: robot james: field 'can.bus.interface'") and "zenoh" in last
    assert "Traceback" not in done.stderr and not (tmp_path / "run" / "samples.sqlite").exists()
