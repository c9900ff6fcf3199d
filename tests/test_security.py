"""Zenoh security from the robot config: TLS, user/password and the ACL, on loopback with certificates made here.

The robot side and the learner side each have their own robot YAML (as two hosts would): the same
CA, each its own certificate and user; only the robot's listens, so only it holds the credentials
file. Refusals are checked as Zenoh shows them: a session that is refused has no peer, a strict
one (`exit_on_failure`) fails to open, and nothing it sends arrives; ACL denials drop silently, so
each is checked against a marker that the same peer was allowed to send right after.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
import yaml
import zenoh
from transport_rigs import WAIT, free_zenoh_channel, readline, stop_process

pytest.importorskip("cryptography")
from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402

from confsm.compose import learner_zenoh  # noqa: E402
from drivers.camera import image_key, info_key  # noqa: E402
from drivers.can.bus import make_bus  # noqa: E402
from drivers.can.zenoh_bus import frames_key, rendezvous_port  # noqa: E402
from drivers.clock import clock_key  # noqa: E402
from drivers.config import ConfigError  # noqa: E402
from drivers.liveliness import alive_key  # noqa: E402
from drivers.robot import load_robot, unsecured_line  # noqa: E402
from drivers.security import Security, load_security  # noqa: E402
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session, to_zenoh_config  # noqa: E402

pytestmark = pytest.mark.timeout(120)
ROBOT = "secbot"
PASSWORDS = {"robot": "robot-pw", "learner": "learner-pw", "intruder": "intruder-pw"}
ALL = ["can", "camera", "clock", "liveliness"]
GRANTS = [
    {"users": ["robot"], "hosts": ["robot"], "publish": ALL, "subscribe": ALL},
    {"users": ["learner"], "hosts": ["learner"], "publish": ["can", "liveliness"], "subscribe": ALL},
    # authenticated, but only to watch the cameras and to publish its own markers
    {"users": ["intruder"], "publish": ["intruder/**"], "subscribe": ["camera"]},
]
STRICT = {"connect/timeout_ms": 0, "connect/exit_on_failure": True}  # open() fails if it cannot connect
FAST_RETRY = {"connect/retry": {"period_init_ms": 50, "period_max_ms": 100, "period_increase_factor": 1}}


# ---------------------------------------------------------------- certificates, made here


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _write(folder: Path, name: str, key, cert) -> None:
    pem = serialization.Encoding.PEM
    (folder / f"{name}.key").write_bytes(
        key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    (folder / f"{name}.pem").write_bytes(cert.public_bytes(pem))


def make_ca(folder: Path, name: str):
    now = datetime.datetime.now(datetime.timezone.utc)
    key = _key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    usage = x509.KeyUsage(True, False, False, False, False, True, True, False, False)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(usage, critical=True)
        .sign(key, hashes.SHA256())
    )
    _write(folder, name, key, cert)
    return key, cert


def make_host(folder: Path, name: str, ca) -> None:
    """`name`.pem/.key: a host certificate (common name `name`, SAN localhost and 127.0.0.1) signed by `ca`."""
    ca_key, ca_cert = ca
    now = datetime.datetime.now(datetime.timezone.utc)
    key = _key()
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    eku = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(san, critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(eku, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(folder, name, key, cert)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """A site folder: certs/ (CA, robot, learner, intruder; a rogue CA and a host it signed), secrets/."""
    root = tmp_path_factory.mktemp("site")
    certs, secrets = root / "certs", root / "secrets"
    certs.mkdir()
    secrets.mkdir()
    ca = make_ca(certs, "ca")
    for host in ("robot", "learner", "intruder"):
        make_host(certs, host, ca)
    make_host(certs, "rogue", make_ca(certs, "rogue-ca"))
    (secrets / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    for user, pw in PASSWORDS.items():
        (secrets / f"{user}.password").write_text(pw + "\n")
    (secrets / "wrong.password").write_text("not-the-password\n")
    return root


def security_section(host: str, user: str, *, credentials: bool, acl: bool = True, password_file: str = "") -> dict:
    sec = {
        "tls": {"ca": "certs/ca.pem", "certificate": f"certs/{host}.pem", "key": f"certs/{host}.key"},
        "auth": {"user": user, "password_file": password_file or f"secrets/{user}.password"},
    }
    if credentials:
        sec["auth"]["credentials"] = "secrets/users.txt"
    if acl:
        sec["acl"] = {"grants": GRANTS}
    return sec


def write_robot(site: Path, name: str, security: dict | None, *, zenoh_cfg: dict, bus: dict) -> Path:
    """A robot YAML in `site` (so its paths are relative to `site`)."""
    data = {"name": ROBOT, "can": {"bus": bus}, "zenoh": zenoh_cfg}
    if security is not None:
        data["security"] = security
    path = site / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture
def robot_side(site, tmp_path, monkeypatch):
    """(robot config, learner config) for a fresh listen endpoint and CAN channel; loaded from elsewhere."""
    monkeypatch.chdir(tmp_path)  # paths resolve from the YAML's folder, not the working directory
    ep = free_tcp_endpoint()
    bus_ep = free_tcp_endpoint()
    ch = free_zenoh_channel("sec")
    robot = write_robot(
        site,
        f"robot-{ch}",
        security_section("robot", "robot", credentials=True),
        zenoh_cfg={"listen": [ep]},
        bus={"interface": "zenoh", "channel": ch, "listen": bus_ep},
    )
    learner = write_robot(
        site,
        f"learner-{ch}",
        security_section("learner", "learner", credentials=False),
        zenoh_cfg={"listen": [ep]},
        bus={"interface": "zenoh", "channel": ch, "connect": bus_ep},
    )
    return load_robot(robot), load_robot(learner)


def wait_for(cond, timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def endpoint_port(ep: str) -> str:
    return ep.rsplit(":", 1)[1]


# ---------------------------------------------------------------- config


def test_the_section_resolves_from_the_yaml_folder_and_reaches_every_session(robot_side, site):
    robot, learner = robot_side
    sec = robot.zenoh.security
    assert isinstance(sec, Security) and sec.robot == ROBOT and sec.own_name == "robot"
    assert sec.cfg.tls.ca == str((site / "certs" / "ca.pem").resolve())
    assert sec.cfg.auth.credentials == str((site / "secrets" / "users.txt").resolve())
    assert robot.can.bus["security"] is sec  # the zenoh bus config gets it too
    assert learner_zenoh(learner.zenoh).security is learner.zenoh.security
    assert "robot-pw" not in repr(robot.can.bus) and "robot-pw" not in repr(sec)
    conf = to_zenoh_config(robot.zenoh)
    assert json.loads(conf.get_json("listen/endpoints")) == [robot.zenoh.listen[0].replace("tcp/", "tls/")]
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert {f"can/{robot.can.bus['channel']}/**", f"{ROBOT}/cam/**", f"{ROBOT}/clock", f"{ROBOT}/alive/**"} <= keys
    # the learner only connects: no ACL, no credentials file needed
    lconf = to_zenoh_config(learner_zenoh(learner.zenoh))
    assert not json.loads(lconf.get_json("access_control"))["enabled"]
    assert json.loads(lconf.get_json("transport/auth/usrpwd/user")) == "learner"


def test_a_zenoh_bus_inside_a_faulty_one_gets_the_section_too(site):
    bus = {"interface": "faulty", "channel": "wrapped-ch", "drop": 0.1, "wrapped": {"interface": "zenoh"}}
    path = write_robot(site, "faulty", security_section("robot", "robot", credentials=True), zenoh_cfg={}, bus=bus)
    robot = load_robot(path)
    assert robot.can.bus["wrapped"]["security"] is robot.zenoh.security
    assert "security" not in robot.can.bus  # the faulty bus itself opens no Zenoh session
    assert robot.zenoh.security.can_channel == "wrapped-ch"


def test_without_a_security_section_nothing_changes(site):
    path = write_robot(site, "plain", None, zenoh_cfg={"listen": ["tcp/127.0.0.1:7999"]}, bus={"interface": "virtual"})
    robot = load_robot(path)
    assert robot.security is None and robot.zenoh.security is None and "security" not in robot.can.bus
    conf = to_zenoh_config(robot.zenoh)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) is None
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) is None
    assert not json.loads(conf.get_json("access_control"))["enabled"]


def _bad(section: dict, key: str, value) -> dict:
    out = json.loads(json.dumps(section))
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[p]
    if value is None:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value
    return out


@pytest.mark.parametrize(
    ("key", "value", "field", "expected"),
    [
        ("tls.ca", "certs/missing.pem", "security.tls.ca", "an existing file"),
        ("tls.key", "certs/learner.key", "security.tls.key", "private key that matches"),
        ("tls.ca", "secrets/users.txt", "security.tls.ca", "a PEM CA certificate"),
        ("tls.mtls", "yes", "security.tls.mtls", "bool"),
        ("tls.cert", "x", "security.tls.cert", "one of"),
        ("auth.password_file", "secrets/none", "security.auth.password_file", "an existing file"),
        ("auth.credentials", "certs/ca.pem", "security.auth.credentials", "user:password lines"),
        ("auth.password", "inline-too", "security.auth", "exactly one of password or password_file"),
        ("acl.grants", [], "security.acl", "at least one grant"),
        ("acl.grants", [{"users": ["x"], "publish": ["cameras"]}], "security.acl.grants[0]", "key groups"),
        ("acl.grants", [{"publish": ["can"]}], "security.acl.grants[0]", "users and/or hosts"),
        ("auth", None, "security", "an auth section"),
    ],
)
def test_a_bad_section_fails_at_load_with_one_line_naming_file_and_field(site, key, value, field, expected):
    section = _bad(security_section("robot", "robot", credentials=True), key, value)
    path = write_robot(site, "bad", section, zenoh_cfg={}, bus={"interface": "virtual"})
    with pytest.raises(ConfigError) as err:
        load_robot(path)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{path}: field '{field}'") and expected in text, text


def test_endpoints_that_tls_cannot_carry_fail_at_load(site):
    path = write_robot(
        site,
        "udp",
        security_section("robot", "robot", credentials=True),
        zenoh_cfg={"listen": ["udp/127.0.0.1:7447"]},
        bus={"interface": "virtual"},
    )
    with pytest.raises(ConfigError, match=r"field 'zenoh.listen\[0\]': expected a tcp/ or tls/ endpoint"):
        load_robot(path)


def test_a_listening_session_without_the_credentials_file_is_refused(robot_side):
    _, learner = robot_side  # the learner's config has no credentials file: it may connect, not listen
    cfg = ZenohConfig(listen=[free_tcp_endpoint()], security=learner.zenoh.security)
    with pytest.raises(ConfigError, match=r"field 'security.auth.credentials': expected a credentials file"):
        open_session(cfg)


# ---------------------------------------------------------------- with the credentials


def test_an_authorised_learner_gets_camera_clock_and_liveliness_and_sends_can_frames(robot_side):
    robot, learner = robot_side
    rs = open_session(robot.zenoh)
    try:
        ls = open_session(learner_zenoh(learner.zenoh))
        try:
            ch = robot.can.bus["channel"]
            images, ticks, alive, commands = [], [], [], []
            ls.declare_subscriber(image_key(ROBOT, "left"), lambda s: images.append(s.payload.to_bytes()))
            ls.declare_subscriber(clock_key(ROBOT), lambda s: ticks.append(s.payload.to_bytes()))
            ls.liveliness().declare_subscriber(
                f"{alive_key(ROBOT, '')}**", lambda s: alive.append(str(s.key_expr)), history=True
            )
            rs.declare_subscriber(frames_key(ch), lambda s: commands.append(s.payload.to_bytes()))
            rs.declare_queryable(info_key(ROBOT, "left"), lambda q: q.reply(info_key(ROBOT, "left"), b"{}"))
            token = rs.liveliness().declare_token(alive_key(ROBOT, "sim"))
            learner_token = ls.liveliness().declare_token(alive_key(ROBOT, "learner"))
            robot_alive = []
            rs.liveliness().declare_subscriber(
                f"{alive_key(ROBOT, '')}**", lambda s: robot_alive.append(str(s.key_expr)), history=True
            )
            pub_img, pub_clock = rs.declare_publisher(image_key(ROBOT, "left")), rs.declare_publisher(clock_key(ROBOT))
            assert wait_for(lambda: pub_img.matching_status.matching and pub_clock.matching_status.matching)
            for i in range(3):
                pub_img.put(bytes([i]) * 1000)
                pub_clock.put(bytes([i]) * 8)
            cmd = ls.declare_publisher(frames_key(ch))
            assert wait_for(lambda: cmd.matching_status.matching)
            cmd.put(b"command")
            assert wait_for(lambda: len(images) == 3 and len(ticks) == 3 and commands == [b"command"])
            replies = [r.ok.payload.to_bytes() for r in ls.get(info_key(ROBOT, "left"), timeout=WAIT) if r.ok]
            assert replies == [b"{}"]
            assert wait_for(lambda: alive_key(ROBOT, "sim") in alive and alive_key(ROBOT, "learner") in robot_alive)
            token.undeclare()
            learner_token.undeclare()
            peers = list(rs.info.peers_zid())
            assert len(peers) == 1
        finally:
            ls.close()
    finally:
        rs.close()


def test_can_frames_cross_the_secure_zenoh_bus_between_the_two_configs(robot_side):
    robot, learner = robot_side
    cards = make_bus(robot.can.bus)  # listens (TLS, credentials, ACL)
    try:
        host = make_bus(learner.can.bus)  # connects as the learner
        try:
            assert "tls/" in cards.channel_info and "tls/" in host.channel_info
            for i in range(20):
                host.send(can.Message(arbitration_id=0x100 + i, data=[i]))
            got = [cards.recv(timeout=WAIT) for _ in range(20)]
            assert [m.arbitration_id for m in got if m] == [0x100 + i for i in range(20)]
            cards.send(can.Message(arbitration_id=0x7F0, data=b"reply"))
            reply = host.recv(timeout=WAIT)
            assert reply is not None and bytes(reply.data) == b"reply"
        finally:
            host.shutdown()
    finally:
        cards.shutdown()


def peers(bus) -> set[str]:
    return {str(z) for z in bus._session.info.peers_zid()}


def test_buses_of_one_host_meet_on_the_secure_rendezvous(site, robot_side):
    robot, _ = robot_side
    ch = free_zenoh_channel("rdv")
    a = make_bus({"interface": "zenoh", "channel": ch, "security": robot.zenoh.security})
    try:
        # the command-line way: the robot YAML itself (`--bus-kwargs security=ROBOT.yaml`)
        b = can.Bus(interface="zenoh", channel=ch, security=robot.zenoh.security.source)
        c = can.Bus(interface="zenoh", channel=ch, security=robot.zenoh.security.source)
        try:
            assert a.channel_info.endswith(f"(loopback tls/127.0.0.1:{a._rendezvous})")
            # gossip links b and c directly (each presents the robot's certificate, trusted as this host's own)
            zids = {x: str(x._session.info.zid()) for x in (a, b, c)}

            def meshed() -> bool:  # each sees the other two (a process may hold other peers of its own)
                return all({zids[y] for y in (a, b, c) if y is not x} <= peers(x) for x in (a, b, c))

            assert wait_for(meshed), {zids[x]: sorted(peers(x)) for x in (a, b, c)}
            b.send(can.Message(arbitration_id=1, data=b"b"))
            assert a.recv(timeout=WAIT).arbitration_id == 1
            assert c.recv(timeout=WAIT).arbitration_id == 1
            c.send(can.Message(arbitration_id=2, data=b"c"))  # over the mesh that gossip built
            assert a.recv(timeout=WAIT).arbitration_id == 2
            assert b.recv(timeout=WAIT).arbitration_id == 2
        finally:
            c.shutdown()
            b.shutdown()
    finally:
        a.shutdown()


# ---------------------------------------------------------------- without them


def _bad_sessions(site: Path, robot_ep: str) -> dict[str, ZenohConfig]:
    """Sessions that lack something the robot demands, each given as a ZenohConfig connecting to `robot_ep`."""
    tls_ep = robot_ep.replace("tcp/", "tls/")

    def sec(host: str, user: str, password_file: str = "") -> Security:
        section = security_section(host, user, credentials=False, acl=False, password_file=password_file)
        return load_security(section_file(site, f"{host}-{user}-{Path(password_file or 'ok').stem}", section))

    no_client_cert = sec("learner", "learner")
    no_client_cert.cfg.tls.mtls = False  # presents no certificate
    return {
        "plain tcp": ZenohConfig(connect=[robot_ep]),
        "tls, no client certificate": ZenohConfig(connect=[tls_ep], security=no_client_cert),
        "certificate of another CA": ZenohConfig(connect=[tls_ep], security=sec("rogue", "learner")),
        "wrong password": ZenohConfig(connect=[tls_ep], security=sec("learner", "learner", "secrets/wrong.password")),
        "no user": ZenohConfig(connect=[tls_ep], security=_without_user(sec("learner", "learner"))),
    }


def _without_user(sec: Security) -> Security:
    sec.cfg.auth.user = None
    return sec


def section_file(site: Path, name: str, section: dict) -> Path:
    path = site / f"section-{name}.yaml"
    path.write_text(yaml.safe_dump(section))
    return path


@pytest.mark.slow
def test_sessions_without_the_credentials_cannot_connect_publish_or_subscribe(site, robot_side):
    robot, learner = robot_side
    robot_ep = robot.zenoh.listen[0]
    bad_cfgs = _bad_sessions(site, robot_ep)
    rs = open_session(robot.zenoh)
    opened: list[zenoh.Session] = []
    try:
        heard: list[bytes] = []
        rs.declare_subscriber(
            frames_key("**"), lambda s: heard.append(s.payload.to_bytes()), allowed_origin=zenoh.Locality.REMOTE
        )
        rs.declare_subscriber(
            image_key(ROBOT, "**"), lambda s: heard.append(s.payload.to_bytes()), allowed_origin=zenoh.Locality.REMOTE
        )
        # strict: open() itself fails, as nothing would take the connection
        for name, cfg in bad_cfgs.items():
            strict = ZenohConfig(connect=cfg.connect, security=cfg.security, extra=STRICT)
            with pytest.raises(zenoh.ZError):
                opened.append(open_session(strict))
                pytest.fail(f"{name}: opened")
        # lenient (a peer that keeps retrying): it publishes and subscribes into the void
        bad_images: dict[str, list] = {}
        lenient: dict[str, zenoh.Session] = {}
        for name, cfg in bad_cfgs.items():
            s = lenient[name] = open_session(ZenohConfig(connect=cfg.connect, security=cfg.security, extra=FAST_RETRY))
            opened.append(s)
            bad_images[name] = []
            s.declare_subscriber(
                image_key(ROBOT, "left"),
                lambda smp, n=name: bad_images[n].append(smp),
                allowed_origin=zenoh.Locality.REMOTE,
            )
            s.put(frames_key(robot.can.bus["channel"]), f"command from {name}".encode())
            s.put(image_key(ROBOT, "left"), f"image from {name}".encode())
        # meanwhile an authorised learner connects and gets the robot's images
        ls = open_session(learner_zenoh(learner.zenoh))
        opened.append(ls)
        good: list = []
        ls.declare_subscriber(image_key(ROBOT, "left"), good.append)
        pub = rs.declare_publisher(image_key(ROBOT, "left"), allowed_destination=zenoh.Locality.REMOTE)
        assert wait_for(lambda: pub.matching_status.matching)
        for _ in range(5):
            pub.put(b"image from the robot")
        assert wait_for(lambda: len(good) == 5)
        # the bad sessions have retried many times by now (every 0.1 s at most)
        for name, s in lenient.items():
            assert list(s.info.peers_zid()) == [], name
            for _ in range(3):
                s.put(image_key(ROBOT, "left"), f"image from {name}".encode())
        assert heard == []
        assert all(v == [] for v in bad_images.values()), {k: len(v) for k, v in bad_images.items()}
        assert len(list(rs.info.peers_zid())) == 1  # the learner only
    finally:
        for s in opened:
            s.close()
        rs.close()


@pytest.mark.slow
def test_a_bus_without_the_credentials_cannot_join_a_secure_rendezvous(site, robot_side):
    robot, _ = robot_side
    ch = free_zenoh_channel("rdv")
    a = make_bus({"interface": "zenoh", "channel": ch, "security": robot.zenoh.security})
    try:
        wrong = _bad(security_section("learner", "learner", credentials=True), "auth.password_file", None)
        wrong["auth"]["password"] = "guess"
        for name, security in {"no security": None, "wrong password": wrong}.items():
            kwargs = {"interface": "zenoh", "channel": ch, "join_timeout": 1.0}
            if security is not None:
                kwargs["security"] = str(section_file(site, f"join-{name.replace(' ', '-')}", security))
            with pytest.raises(can.CanInitializationError, match="no Zenoh bus answers there"):
                can.Bus(**kwargs)
        assert a.recv(timeout=0) is None
    finally:
        a.shutdown()


def test_the_acl_keeps_an_authenticated_user_off_the_can_key(site, robot_side):
    robot, learner = robot_side
    ch = robot.can.bus["channel"]
    intruder_sec = load_security(
        section_file(site, "intruder", security_section("intruder", "intruder", credentials=False, acl=False)),
        can_channel=ch,
    ).bind(robot=ROBOT)
    bus_ep = robot.can.bus["listen"].replace("tcp/", "tls/")
    cards = make_bus(robot.can.bus)
    rs = open_session(robot.zenoh)
    intruder = zenoh_intruder = None
    try:
        host = make_bus(learner.can.bus)
        try:
            # on the bus's own session: the intruder joins (authenticated) but its frames go nowhere
            zenoh_intruder = open_session(ZenohConfig(connect=[bus_ep], security=intruder_sec, extra=STRICT))
            marker: list = []
            cards._session.declare_subscriber("intruder/marker", marker.append)
            mark = zenoh_intruder.declare_publisher("intruder/marker")
            assert wait_for(lambda: mark.matching_status.matching)  # the robot's declarations have come
            forged = zenoh_intruder.declare_publisher(frames_key(ch))
            for _ in range(5):
                forged.put(b"\x01" + bytes(8) + b"forged")
            mark.put(b"done")  # allowed: proves it is connected and heard, after the forged frames
            assert wait_for(lambda: marker)
            assert not forged.matching_status.matching  # the robot never told it of its CAN subscriber
            stolen: list = []
            zenoh_intruder.declare_subscriber(frames_key(ch), stolen.append, allowed_origin=zenoh.Locality.REMOTE)
            host.send(can.Message(arbitration_id=0x123, data=b"legit"))
            got = cards.recv(timeout=WAIT)
            assert got is not None and got.arbitration_id == 0x123
            cards.send(can.Message(arbitration_id=0x321, data=b"reply"))
            assert host.recv(timeout=WAIT).arbitration_id == 0x321
            assert cards.recv(timeout=0.2) is None  # nothing forged came in
            assert cards.malformed == 0 and stolen == []  # and it heard no frames either

            # on the robot's session: it may watch the cameras, not publish them nor read the clock
            intruder = open_session(ZenohConfig(connect=[robot.zenoh.listen[0]], security=intruder_sec, extra=STRICT))
            heard, images, ticks, marks = [], [], [], []
            rs.declare_subscriber(image_key(ROBOT, "**"), heard.append, allowed_origin=zenoh.Locality.REMOTE)
            rs.declare_subscriber("intruder/marker", marks.append)
            intruder.declare_subscriber(image_key(ROBOT, "left"), images.append)
            intruder.declare_subscriber(clock_key(ROBOT), ticks.append)
            pub = rs.declare_publisher(image_key(ROBOT, "left"), allowed_destination=zenoh.Locality.REMOTE)
            clock = rs.declare_publisher(clock_key(ROBOT))
            assert wait_for(lambda: pub.matching_status.matching)
            mark = intruder.declare_publisher("intruder/marker")
            assert wait_for(lambda: mark.matching_status.matching)
            intruder.put(image_key(ROBOT, "right"), b"fake image")
            mark.put(b"done")
            assert wait_for(lambda: marks)
            pub.put(b"image")
            clock.put(bytes(8))
            assert wait_for(lambda: images)
            assert heard == [] and ticks == [] and not clock.matching_status.matching
        finally:
            host.shutdown()
    finally:
        for s in (intruder, zenoh_intruder):
            if s is not None:
                s.close()
        rs.close()
        cards.shutdown()


# ---------------------------------------------------------------- a router


@pytest.mark.slow
def test_a_router_with_the_robot_security_routes_the_authorised_and_refuses_the_rest(site, robot_side):
    robot, learner = robot_side
    router_ep = free_tcp_endpoint()
    tls_ep = router_ep.replace("tcp/", "tls/")
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.router", robot.zenoh.security.source, "--router", router_ep],
        stdout=subprocess.PIPE,
        text=True,
    )
    sessions: list[zenoh.Session] = []
    try:
        line = readline(proc)
        assert line.startswith(f"zenoh router: {ROBOT} on {router_ep}") and line.strip().endswith("ready"), line
        # the robot's daemons and the learner are clients of the router
        rs = open_session(ZenohConfig(mode="client", connect=[tls_ep], security=robot.zenoh.security))
        sessions.append(rs)
        ls = open_session(ZenohConfig(mode="client", connect=[tls_ep], security=learner.zenoh.security))
        sessions.append(ls)
        images: list = []
        ls.declare_subscriber(image_key(ROBOT, "left"), images.append)
        pub = rs.declare_publisher(image_key(ROBOT, "left"))
        assert wait_for(lambda: pub.matching_status.matching)
        pub.put(b"image")
        assert wait_for(lambda: images)
        intruder_sec = load_security(
            section_file(site, "intruder-r", security_section("intruder", "intruder", credentials=False, acl=False))
        ).bind(robot=ROBOT)
        intruder = open_session(ZenohConfig(mode="client", connect=[tls_ep], security=intruder_sec))
        sessions.append(intruder)
        commands: list = []
        rs.declare_subscriber(frames_key(robot.can.bus["channel"]), commands.append)
        marks: list = []
        rs.declare_subscriber("intruder/marker", marks.append)
        mark = intruder.declare_publisher("intruder/marker")
        assert wait_for(lambda: mark.matching_status.matching)
        intruder.put(frames_key(robot.can.bus["channel"]), b"forged")
        mark.put(b"done")
        assert wait_for(lambda: marks)
        assert commands == []
        with pytest.raises(zenoh.ZError):
            sessions.append(open_session(ZenohConfig(mode="client", connect=[router_ep])))  # plain tcp
        # the CAN bus as a client of the router too (a whole zenoh_config, secured on top)
        client = json.dumps({"mode": "client", "connect": {"endpoints": [router_ep]}})
        ch = robot.can.bus["channel"]
        cards = can.Bus(interface="zenoh", channel=ch, zenoh_config=client, security=robot.zenoh.security)
        try:
            host = can.Bus(interface="zenoh", channel=ch, zenoh_config=client, security=learner.zenoh.security)
            try:
                host.send(can.Message(arbitration_id=0x42, data=b"cmd"))
                assert cards.recv(timeout=WAIT).arbitration_id == 0x42
            finally:
                host.shutdown()
        finally:
            cards.shutdown()
        assert stop_process(proc) == 0
    finally:
        for s in sessions:
            s.close()
        stop_process(proc)


# ---------------------------------------------------------------- an unsecured robot says so (issue 25 point 2)


def test_an_unsecured_robot_config_names_what_reaches_it(site):
    plain = write_robot(site, "open", None, zenoh_cfg={"listen": ["tcp/127.0.0.1:7999"]}, bus={"interface": "local"})
    line = unsecured_line(load_robot(plain))
    assert line.startswith(f"{ROBOT} is not secured: any process that reaches tcp/127.0.0.1:7999 can command it")
    assert "security:" in line and "docs/security.md" in line and "\n" not in line
    assert unsecured_line(load_robot(plain), own_session=False) is None  # a session passed in: not its to say
    bus = {"interface": "faulty", "channel": "cards-ch", "drop": 0.1, "wrapped": {"interface": "zenoh"}}
    cards = write_robot(site, "open-can", None, zenoh_cfg={}, bus=bus)
    port = rendezvous_port("cards-ch")
    assert f"reaches tcp/127.0.0.1:{port} (CAN) can command its joints" in unsecured_line(load_robot(cards))
    alone = write_robot(site, "in-process", None, zenoh_cfg={}, bus={"interface": "local"})
    assert unsecured_line(load_robot(alone)) is None  # nothing outside this process reaches it


def _unsecured_records(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if "is not secured" in r.getMessage()]


def test_confsm_robot_on_an_unsecured_config_warns_once_at_start_and_a_secured_one_does_not(site, robot_side, caplog):
    """Old code: `confsm robot` on a config without `security:` served any local process without a word."""
    from drivers.real import RealRobot  # OpenCV, imported where needed

    ep = free_tcp_endpoint()
    plain = write_robot(site, f"open-{endpoint_port(ep)}", None, zenoh_cfg={"listen": [ep]}, bus={"interface": "local"})
    caplog.set_level(logging.INFO)
    with RealRobot(load_robot(plain)):
        pass
    (record,) = _unsecured_records(caplog)
    assert record.levelno == logging.WARNING and f"reaches {ep} can command it" in record.getMessage()
    caplog.clear()
    with RealRobot(robot_side[0]):
        pass
    assert _unsecured_records(caplog) == []


def test_confsm_sim_on_an_unsecured_config_warns_once_at_start(caplog):
    """Old code: the simulator daemon on the default james.yaml served any local process without a word."""
    pytest.importorskip("mujoco")
    from sim_bridge.daemon import SimBridge

    ep = free_tcp_endpoint()
    robot = load_robot(Path(__file__).parents[1] / "configs/robots/james.yaml", [f"zenoh.listen=[{ep}]"])
    caplog.set_level(logging.INFO)
    with SimBridge(robot):
        pass
    (record,) = _unsecured_records(caplog)
    assert record.levelno == logging.WARNING
    assert record.getMessage().startswith(f"james is not secured: any process that reaches {ep} can command it")


def test_a_router_on_an_unsecured_config_refuses_to_start_in_one_line(site):
    plain = write_robot(site, "open-router", None, zenoh_cfg={}, bus={"interface": "local"})
    done = subprocess.run(
        [sys.executable, "-m", "drivers.router", str(plain), "--router", free_tcp_endpoint()],
        capture_output=True,
        text=True,
        timeout=WAIT * 3,
    )
    assert done.returncode == 2 and done.stdout == ""
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("zenoh router: ") and "security" in line and "open" in line
