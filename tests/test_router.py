"""A routed deployment on loopback: a Zenoh router (`python -m drivers.router ROUTER.yaml --router EP`),
the simulator (`confsm sim`) and the learner (`confsm learn`) each a client of it, TLS, user/password and
the ACL on. One robot and its learner; then two robots and two learners on one router, each learner
granted only its own robot's keys.

Every host has its own YAML (certificate, user), as on a site; the router alone holds the credentials
file and enforces the ACL. Certificates are made here (`test_security.make_ca`, `make_host`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

pytest.importorskip("cryptography")

from test_security import make_ca, make_host  # noqa: E402
from transport_rigs import readline, stop_process  # noqa: E402

from drivers.camera import image_key  # noqa: E402
from drivers.can.zenoh_bus import frames_key  # noqa: E402
from drivers.robot import load_robot  # noqa: E402
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[1]
JAMES_ROBOT = ROOT / "configs/robots/james.yaml"
JAMES_EXP = ROOT / "configs/experiments/james_active.yaml"
WAIT = 180.0  # a whole sim + learn run on two busy cores
PAIRS = {"a": ("james_a", "cha"), "b": ("james_b", "chb")}  # pair -> (robot name, CAN channel)
SMALL = [
    "epochs=1",
    "steps_per_epoch=6",
    "iterations=50",
    "tasks.reach.evaluation.targets=2",
    "tasks.reach.evaluation.steps=1",
    "tasks.reach.evaluation.prediction_samples=20",
    "tasks.reach.evaluation.heldout=heldout/james_reach.npz",
]
STRICT = {"connect/timeout_ms": 2000, "connect/exit_on_failure": True}


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """certs/ (one CA; router, robot_X, learner_X), secrets/ (users.txt for the router, one password each)."""
    root = tmp_path_factory.mktemp("routed")
    (root / "certs").mkdir()
    (root / "secrets").mkdir()
    (root / "heldout").mkdir()
    ca = make_ca(root / "certs", "ca")
    users = ["router"] + [f"{role}_{p}" for p in PAIRS for role in ("robot", "learner")]
    for u in users:
        make_host(root / "certs", u, ca)
        (root / "secrets" / f"{u}.password").write_text(f"{u}-pw\n")
    (root / "secrets" / "users.txt").write_text("".join(f"{u}:{u}-pw\n" for u in users))
    (root / "heldout" / "james_reach.npz").write_bytes(
        (ROOT / "configs/experiments/heldout/james_reach.npz").read_bytes()
    )
    return root


def _security(host: str, *, credentials: bool = False, grants: list | None = None) -> dict:
    sec: dict = {
        "tls": {"ca": "certs/ca.pem", "certificate": f"certs/{host}.pem", "key": f"certs/{host}.key"},
        "auth": {"user": host, "password_file": f"secrets/{host}.password"},
    }
    if credentials:
        sec["auth"]["credentials"] = "secrets/users.txt"
    if grants is not None:
        sec["acl"] = {"grants": grants}
    return sec


def _pair_grants(pairs) -> list[dict]:
    """Per pair: the robot and its learner on that robot's keys (`<robot>/**`, `can/<channel>/**`) only."""
    out = []
    for p in pairs:
        name, ch = PAIRS[p]
        keys = [f"{name}/**", f"can/{ch}/**"]
        out.append({"users": [f"robot_{p}", f"learner_{p}"], "publish": keys, "subscribe": keys})
    return out


def write_host(site: Path, host: str, pair: str, router_ep: str) -> Path:
    """The James robot YAML as host `host` of pair `pair` has it: a client of the router, everything through it."""
    name, ch = PAIRS[pair]
    data = yaml.safe_load(JAMES_ROBOT.read_text())
    data["name"] = name
    client = {"mode": "client", "connect": {"endpoints": [router_ep]}}
    data["can"]["bus"] = {"interface": "zenoh", "channel": ch, "zenoh_config": json.dumps(client)}
    data["zenoh"] = {"mode": "client", "connect": [router_ep]}
    data["sim"]["realtime_factor"] = "max"
    data["security"] = _security(host)
    path = site / f"{host}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def write_router(site: Path, pairs: str, tag: str) -> Path:
    name, ch = PAIRS[pairs[0]]
    data = {
        "name": name,
        "can": {"bus": {"interface": "zenoh", "channel": ch}},
        "security": _security("router", credentials=True, grants=_pair_grants(pairs)),
    }
    path = site / f"router_{tag}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def write_experiment(site: Path, pair: str) -> Path:
    data = yaml.safe_load(JAMES_EXP.read_text())
    data["name"] = f"james_routed_{pair}"
    data["robot"] = f"learner_{pair}.yaml"
    path = site / f"exp_{pair}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def start(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    with open(log, "wb") as f:
        return subprocess.Popen(
            [sys.executable, *args], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )


def start_router(site: Path, pairs: str, tag: str) -> tuple[subprocess.Popen, str]:
    ep = free_tcp_endpoint()
    router = write_router(site, pairs, tag)
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.router", str(router), "--router", ep], stdout=subprocess.PIPE, text=True
    )
    line = readline(proc, 30)
    assert line.strip().endswith("ready"), line
    return proc, ep


def finish(proc: subprocess.Popen, log: Path, timeout: float = WAIT) -> None:
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"{proc.args} did not finish in {timeout} s:\n{log.read_text()[-3000:]}")
    assert proc.returncode == 0, log.read_text()[-3000:]


def metrics(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def client(site: Path, host_yaml: Path, router_ep: str, **extra) -> zenoh.Session:
    sec = load_robot(host_yaml).zenoh.security
    return open_session(ZenohConfig(mode="client", connect=[router_ep], security=sec, extra=extra))


def wait_for(cond, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_the_learner_drives_the_simulator_through_a_secure_router(site, tmp_path):
    router, ep = start_router(site, "a", "one")
    procs: list[subprocess.Popen] = []
    try:
        robot_yaml = write_host(site, "robot_a", "a", ep)
        write_host(site, "learner_a", "a", ep)
        exp = write_experiment(site, "a")
        sim = start(["-m", "confsm.cli", "sim", str(robot_yaml)], tmp_path / "sim.log")
        procs.append(sim)
        out = tmp_path / "run"
        learn = start(
            ["-m", "confsm.cli", "learn", str(exp), "--out", str(out), *[f"--set={o}" for o in SMALL]],
            tmp_path / "learn.log",
        )
        procs.append(learn)
        finish(learn, tmp_path / "learn.log")
        lines = metrics(out)
        assert lines[-1]["epoch"] == 1 and lines[-1]["tasks"]["reach"]["samples"] == 6
        assert "heldout_reach_error" in lines[-1]["tasks"]["reach"]
        assert sim.poll() is None, (tmp_path / "sim.log").read_text()[-3000:]

        # Refused: a client over plain TCP, one with TLS but no user, one with a wrong password.
        with pytest.raises(zenoh.ZError):
            open_session(ZenohConfig(mode="client", connect=[ep], extra=STRICT))
        sec = _security("learner_a")
        del sec["auth"]
        (site / "nouser.yaml").write_text(yaml.safe_dump({**yaml.safe_load(robot_yaml.read_text()), "security": sec}))
        with pytest.raises(zenoh.ZError):
            client(site, site / "nouser.yaml", ep, **STRICT).close()
        (site / "secrets" / "wrong.password").write_text("not-it\n")
        sec = _security("learner_a")
        sec["auth"]["password_file"] = "secrets/wrong.password"
        (site / "wrongpw.yaml").write_text(yaml.safe_dump({**yaml.safe_load(robot_yaml.read_text()), "security": sec}))
        with pytest.raises(zenoh.ZError):
            client(site, site / "wrongpw.yaml", ep, **STRICT).close()
        # ... while the learner's credentials still get the camera through the router
        s = client(site, site / "learner_a.yaml", ep, **STRICT)
        try:
            images: list = []
            s.declare_subscriber(image_key("james_a", "eye"), images.append)
            assert wait_for(lambda: images), "no camera frame through the router"
        finally:
            s.close()
    finally:
        for p in procs:
            stop_process(p)
        assert stop_process(router) == 0


def test_two_robots_and_two_learners_on_one_router_each_reach_only_their_own(site, tmp_path):
    router, ep = start_router(site, "ab", "two")
    procs: list[subprocess.Popen] = []
    try:
        learns = {}
        for p in PAIRS:
            robot_yaml = write_host(site, f"robot_{p}", p, ep)
            write_host(site, f"learner_{p}", p, ep)
            procs.append(start(["-m", "confsm.cli", "sim", str(robot_yaml)], tmp_path / f"sim_{p}.log"))
        for p in PAIRS:
            out = tmp_path / f"run_{p}"
            args = ["-m", "confsm.cli", "learn", str(write_experiment(site, p)), "--out", str(out)]
            learns[p] = (start([*args, *[f"--set={o}" for o in SMALL]], tmp_path / f"learn_{p}.log"), out)
            procs.append(learns[p][0])
        for p, (proc, out) in learns.items():
            finish(proc, tmp_path / f"learn_{p}.log")
            assert metrics(out)[-1]["tasks"]["reach"]["samples"] == 6
        # The ACL per user: learner_b sees robot a's camera and reaches its CAN bus no more than a stranger.
        own = client(site, site / "learner_a.yaml", ep, **STRICT)
        other = client(site, site / "learner_b.yaml", ep, **STRICT)
        watch = client(site, site / "robot_a.yaml", ep, **STRICT)
        try:
            mine: list = []
            theirs: list = []
            own.declare_subscriber(image_key("james_a", "eye"), mine.append)
            other.declare_subscriber(image_key("james_a", "eye"), theirs.append)
            other_b: list = []
            other.declare_subscriber(image_key("james_b", "eye"), other_b.append)
            assert wait_for(lambda: mine and other_b), "no camera frame for the authorised learners"
            time.sleep(0.5)
            assert theirs == [], "learner_b got robot a's camera"
            key = frames_key(PAIRS["a"][1])
            got: list = []
            watch.declare_subscriber(key, lambda s: got.append(bytes(s.payload)))
            time.sleep(0.3)
            other.put(key, b"forged")
            mark = own.declare_publisher(key)
            assert wait_for(lambda: mark.matching_status.matching)
            mark.put(b"marker")
            assert wait_for(lambda: b"marker" in got)
            assert b"forged" not in got
        finally:
            for s in (own, other, watch):
                s.close()
    finally:
        for p in procs:
            stop_process(p)
        assert stop_process(router) == 0


def test_the_example_routed_configs_load_and_connect_through_their_router(tmp_path):
    """configs/routed/: the router's, the robot host's and the learner host's YAML, with certificates made here."""
    (tmp_path / "certs").mkdir()
    (tmp_path / "secrets").mkdir()
    ca = make_ca(tmp_path / "certs", "ca")
    for u in ("router", "robot", "learner"):
        make_host(tmp_path / "certs", u, ca)
        (tmp_path / "secrets" / f"{u}.password").write_text(f"{u}-pw\n")
    (tmp_path / "secrets" / "users.txt").write_text("".join(f"{u}:{u}-pw\n" for u in ("router", "robot", "learner")))
    for f in (ROOT / "configs/routed").glob("*.yaml"):
        (tmp_path / f.name).write_text(f.read_text())
    ep = free_tcp_endpoint()
    hosts = {h: load_robot(tmp_path / f"{h}.yaml", [f"zenoh.connect=[{ep}]"]) for h in ("robot", "learner")}
    for h, cfg in hosts.items():
        assert cfg.zenoh.mode == "client" and cfg.zenoh.listen == [] and cfg.zenoh.security.cfg.auth.user == h
        assert "127.0.0.1:7447" in cfg.can.bus["zenoh_config"]  # the example's loopback router
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.router", str(tmp_path / "router.yaml"), "--router", ep],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert readline(proc, 30).strip().endswith("ready")
        robot = open_session(dataclasses.replace(hosts["robot"].zenoh, extra=STRICT))
        learner = open_session(dataclasses.replace(hosts["learner"].zenoh, extra=STRICT))
        try:
            got: list = []
            learner.declare_subscriber(image_key("james", "eye"), got.append)
            pub = robot.declare_publisher(image_key("james", "eye"))
            assert wait_for(lambda: pub.matching_status.matching)
            pub.put(b"frame")
            assert wait_for(lambda: got)
        finally:
            robot.close()
            learner.close()
    finally:
        assert stop_process(proc) == 0
