"""Every failure a user can cause is one line (issue #23 point 5; the table is docs/failures.md): a missing
extra names the extra, a missing file names the file, `record` with nothing to record fails, and a learner
waiting for a robot names the robots that are up. The old code: ModuleNotFoundError and FileNotFoundError
tracebacks, "expected an importable 'module:attr'" for a simulator without mujoco, a record of 0 messages
with exit 0, a learner waiting 60 s for a misspelt robot without naming the one that is there."""

from __future__ import annotations

import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from confsm.run.robot_watch import RobotLost, RobotWatch
from drivers.liveliness import declare_alive
from drivers.zenoh_session import free_tcp_endpoint
from tests.helpers import ROOT, confsm

JAMES = ROOT / "configs" / "robots" / "james.yaml"
JAMES_EXP = ROOT / "configs" / "experiments" / "james_active.yaml"
PLANAR = ROOT / "configs" / "experiments" / "planar_active.yaml"

# `confsm ARGS` in an install without some modules: a finder first on sys.meta_path fails their import as
# Python does for a module that is not installed (argv[1]: the modules, comma-separated).
WITHOUT = """
import sys

class Missing:
    def __init__(self, names):
        self.names = names

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in self.names:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Missing(set(sys.argv.pop(1).split(","))))
from confsm.cli import main
sys.exit(main())
"""


def fails(args: list[str], without: str = "", status: int = 2) -> str:
    """Runs `confsm ARGS` (without the modules `without` names), which must exit with `status` and no
    traceback; returns its last line on stderr."""
    cmd = [sys.executable, "-c", WITHOUT, without, *args] if without else [sys.executable, "-m", "confsm.cli", *args]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == status, done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    return done.stderr.strip().splitlines()[-1]


def free(prefix: str = "") -> list[str]:
    """`--set`s of a robot config of the test's own: a free Zenoh endpoint, a CAN channel of its own."""
    sets = [f"zenoh.listen=[{free_tcp_endpoint()}]", f"can.bus.channel=fail-{uuid.uuid4().hex[:8]}"]
    return [a for s in sets for a in ("--set", prefix + s)]


EXTRA_CASES = [
    ("mujoco", "sim", lambda tmp: ["sim", str(JAMES), *free()]),
    ("mujoco", "sim", lambda tmp: ["run", str(JAMES_EXP), "--out", str(tmp / "run"), *free("robot.")]),
    ("torch", "learn", lambda tmp: ["run", str(PLANAR), "--out", str(tmp / "run")]),
    ("matplotlib", "learn", lambda tmp: ["report", str(tmp)]),
    ("mcap", "tools", lambda tmp: ["record", str(JAMES), "--out", str(tmp / "x.mcap"), "--duration", "1", *free()]),
    ("mcap", "tools", lambda tmp: ["replay", str(tmp / "x.mcap")]),
    ("rerun", "tools", lambda tmp: ["view", str(JAMES), "--save", str(tmp / "x.rrd"), "--duration", "1", *free()]),
    ("distributed", "cluster", lambda tmp: ["compare", str(PLANAR), "--out", str(tmp), "--scheduler", "tcp://x:1"]),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("module", "extra", "args"),
    EXTRA_CASES,
    ids=["sim", "run-james", "run-planar", "report", "record", "replay", "view", "compare-scheduler"],
)
def test_a_missing_extra_is_one_line_naming_the_extra(tmp_path, module, extra, args):
    argv = args(tmp_path)
    last = fails(argv, without=module)
    want = f"confsm: {argv[0]} needs the [{extra}] extra (No module named '{module}'): pip install 'confsm[{extra}]'"
    assert last == want
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "run" / "samples.sqlite").exists()


def test_a_wrong_driver_name_is_still_a_config_error_naming_it():
    last = fails(["sim", str(JAMES), *free(), "--set", "driver=sim_bridge.nosuch:SimBridge"])
    assert last.startswith("confsm: config error: field 'driver': expected an importable 'module:attr'")
    assert "sim_bridge.nosuch:SimBridge" in last


def _junk(tmp: Path) -> Path:
    (tmp / "junk.mcap").write_bytes(b"not an mcap file")
    return tmp / "junk.mcap"


FILE_CASES = [  # (the command, the start of its one line), given the test's tmp_path
    lambda t: (["replay", str(t / "missing.mcap")], f"confsm replay: no such file: {t / 'missing.mcap'}"),
    lambda t: (["replay", str(_junk(t))], f"confsm replay: {t / 'junk.mcap'}: not a readable MCAP file (InvalidMagic"),
    lambda t: (["report", str(t / "nosuch")], f"confsm: {t / 'nosuch'}: no such run folder"),
    lambda t: (["report", str(t)], f"confsm: {t}: not a run folder (no config.yaml)"),
    lambda t: (
        ["compare", str(PLANAR), "--arms", f"passive,{t / 'arm.yaml'}", "--out", str(t / "cmp")],
        f"confsm: config error: {t / 'arm.yaml'}: field '<root>': expected a readable YAML file",
    ),
    lambda t: (
        ["compare", str(PLANAR), "--arms", "passive,pasive", "--out", str(t / "cmp")],
        "confsm: config error: field '--arms': expected arm names ['active', ",
    ),
    lambda t: (
        ["run", str(t / "exp.yaml"), "--out", str(t / "run")],
        f"confsm: config error: {t / 'exp.yaml'}: field '<root>': expected a readable YAML file",
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "case", FILE_CASES, ids=["replay-missing", "replay-junk", "report-missing", "report-no-run", "compare-arm-file",
                             "compare-arm-name", "run-missing"]
)  # fmt: skip
def test_a_missing_or_wrong_file_is_one_line_naming_it(tmp_path, case):
    args, line = case(tmp_path)
    assert fails(args).startswith(line)
    assert not (tmp_path / "cmp").exists() and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_record_with_no_robot_up_fails_naming_where_it_listened(tmp_path):
    out = tmp_path / "x.mcap"
    sets = free()
    endpoint, channel = sets[1].removeprefix("zenoh.listen=[").rstrip("]"), sets[3].removeprefix("can.bus.channel=")
    last = fails(["record", str(JAMES), "--out", str(out), "--duration", "2", *sets], status=3)
    assert last == (
        f"confsm record: nothing received from robot james on {endpoint} and CAN bus local {channel} within 2 s "
        "(is its side up?); no file written"
    )
    assert not out.exists()


def test_a_learner_that_gives_up_on_its_robot_names_the_robots_up(session):
    """The line of the wait's end (after 60 s in `confsm learn`), here after 0.5 s."""
    token = declare_alive(session, "james", "sim")
    watch = RobotWatch(session, "jame", say=lambda line: None)
    try:
        with pytest.raises(RobotLost) as lost:
            watch.find(0.5)
    finally:
        watch.close()
        token.undeclare()
    assert (
        str(lost.value) == "confsm: no robot jame: no jame/alive/sim or jame/alive/robot within 0.5 s; robots up: james"
    )


@pytest.mark.slow
def test_a_learner_waiting_for_a_misspelt_robot_names_the_robot_up(tmp_path):
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    robot = [
        "can.bus.interface=zenoh",
        f"can.bus.channel=fail-{uuid.uuid4().hex[:8]}",
        f"can.bus.port={port}",
        f"zenoh.listen=[{free_tcp_endpoint()}]",
        f"sim.cache_dir={tmp_path}",
        "sim.realtime_factor=1.0",
    ]
    endpoint = robot[3].removeprefix("zenoh.listen=[").rstrip("]")
    sim = confsm("sim", str(JAMES), *[f"--set={o}" for o in robot], timeout=240)
    learner = None
    try:
        sim.wait_for("confsm sim: james up")
        out = tmp_path / "run"
        sets = [f"--set=robot.{o}" for o in robot]
        learner = confsm("learn", str(JAMES_EXP), "--out", str(out), *sets, "--set=robot.name=jame", timeout=240)
        _, line = learner.wait_for("confsm: waiting for robot jame:")
        assert line == (
            f"confsm: waiting for robot jame: no jame/alive/sim or jame/alive/robot at {endpoint} (is its side up?); "
            "robots up: james"
        )
        learner.proc.send_signal(signal.SIGTERM)
        assert learner.finish() == 143, learner.seen
        assert not [x for x in learner.seen if "Traceback" in x], learner.seen
    finally:
        if learner is not None and learner.proc.poll() is None:
            learner.kill()
        sim.proc.send_signal(signal.SIGINT)
        sim.finish(60)


def test_a_replay_onto_a_port_in_use_is_one_line_naming_it(tmp_path):
    """The replay listens where the recorded robot did: a robot still up there is named, not a Zenoh error."""
    import socket

    from confsm.robot_tools.record import McapLog, robot_metadata
    from drivers.robot import load_robot

    path = tmp_path / "rec.mcap"
    with McapLog(path, robot_metadata(load_robot(JAMES))):
        pass
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        last = fails(["replay", str(path), "--set", f"zenoh.listen=[{endpoint}]"])
    assert last == (
        f"confsm: config error: robot james: field 'zenoh.listen': expected a free port (Address already in use), "
        f"got '{endpoint}'"
    )


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_keeps_every_stored_step(tmp_path):
    """The file-size limit stands in for a full disk (the sample store's write fails): one line naming the store,
    exit 2, and every step committed before it still readable."""
    import resource
    import sqlite3

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))

    sets = ["epochs=3", "steps_per_epoch=40", "iterations=5"]
    done = subprocess.run(
        [sys.executable, "-m", "confsm.cli", "run", str(PLANAR), "--out", str(tmp_path / "run")]
        + [f"--set={s}" for s in sets],
        preexec_fn=limited,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("confsm: run: the sample store: ")
    con = sqlite3.connect(f"file:{tmp_path / 'run' / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        assert con.execute("SELECT COUNT(*) FROM samples").fetchone()[0] > 0
    finally:
        con.close()
