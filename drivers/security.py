"""Zenoh security from the robot config: TLS on the links, user/password authentication, an ACL.

A robot YAML's top-level `security:` section (all of it optional, off by default)::

    security:
      tls:                          # every link TLS: tcp/ endpoints become tls/, nothing else is accepted
        ca: certs/ca.pem            # the CA that signed every host's certificate
        certificate: certs/robot.pem  # this host's certificate (names its address), and its key
        key: certs/robot.key
        mtls: true                  # listeners also demand a client certificate signed by `ca` (default)
      auth:                         # user/password, checked by the session that accepts a link
        credentials: secrets/users.txt   # `user:password` lines, read by sessions that listen
        user: robot                      # what this host's sessions present when they connect
        password_file: secrets/robot.password   # (or `password:`)
      acl:                          # who may do what; the rest is denied
        grants:
          - {users: [robot], hosts: [robot], publish: [can, camera, clock, liveliness],
             subscribe: [can, camera, clock, liveliness]}
          - {users: [learner], hosts: [learner], publish: [can, liveliness],
             subscribe: [can, camera, clock, liveliness]}
          - {users: [learner2], publish: ["can:3,4", liveliness],   # commands boards 3 and 4 only
             subscribe: [can, camera, clock, liveliness]}

Paths are relative to the YAML file's folder. `load_robot` resolves the section into a `Security`
and hands it to every Zenoh session the robot config opens: `RobotConfig.zenoh` (cameras, clock,
liveliness: `open_session`), the learner's session (`confsm.cli.learner_zenoh`) and the CAN bus
config (`security=` of a `zenoh` bus, also inside a `faulty` one). A bad section fails at load
with a `ConfigError` naming the file, the field and what was expected.

Key groups in a grant: `can` is `can/<channel>/**`, `camera` `<robot>/cam/**`, `clock`
`<robot>/clock`, `liveliness` `<robot>/alive/**`; anything else with a `/` is a Zenoh key
expression. `can:3,4` (publish only) is part of the bus: the host's frames to boards 3 and 4
(`can/<channel>/frames/to/3`, ..., the keys `drivers/can/zenoh_bus.py` puts them on): a learner granted a
part's boards commands that part and no other, and cannot speak as a board (forge its broadcasts or replies);
a card rack's grant is `can`. Subscribe to `can` to read the bus (a bus subscribes to all of it).
`publish` lets the subject put (and delete), answer queries and declare liveliness
tokens there; `subscribe` lets it subscribe, query and watch liveliness there. Subjects: `users`
(user/password names: known to the session that accepted the link) and `hosts` (certificate
common names: known at both ends of a TLS link, at the listener's end only with mTLS).

The ACL is enforced by every session that listens (the robot's daemons, a router, the CAN bus's
own sessions); a session that only connects has no one to keep out. Peers presenting this host's
own certificate get every right (`trust_own_certificate`): they are this host's other processes,
which meet each other over links opened either way.
"""

from __future__ import annotations

import copy
import ssl
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers import config
from drivers.can.protocol import BOARD_ADDRESSES

KEY_GROUPS = {
    "can": "can/{channel}/**",
    "camera": "{robot}/cam/**",
    "clock": "{robot}/clock",
    "liveliness": "{robot}/alive/**",
}
# Zenoh ACL messages: what a producer sends (`PRODUCE`) and what a consumer sends (`CONSUME`).
PRODUCE = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
CONSUME = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
BOARDS_GROUP = "can:"  # `can:3,4`: the host's frames to those boards
TLS_KEY = "transport/link/tls"
_TLS_ENDPOINT = "a tcp/ or tls/ endpoint (security.tls makes tcp/ into tls/)"


@dataclass
class TlsConfig:
    """TLS on every link. The certificate must name the address other hosts connect to (SAN)."""

    ca: str
    certificate: str
    key: str
    mtls: bool = True  # listeners demand a client certificate signed by `ca`
    verify_name: bool = True  # connectors check that the listener's certificate names the address


@dataclass
class AuthConfig:
    """User/password authentication: a listener checks `credentials`; a connector presents `user`."""

    credentials: str | None = None  # file of `user:password` lines (listening sessions)
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    password_file: str | None = None  # the password alone (one line): keeps it out of the YAML

    def validate(self) -> None:
        if self.credentials is None and self.user is None:
            raise ValueError("credentials (a listener's user:password file) and/or user (what a connector presents)")
        if self.user is not None:
            if not self.user or ":" in self.user:
                raise ValueError("a user name without ':'")
            if (self.password is None) == (self.password_file is None):
                raise ValueError(f"exactly one of password or password_file for user {self.user!r}")
        elif self.password is not None or self.password_file is not None:
            raise ValueError("user next to password/password_file")


def board_list(key: str) -> list[int]:
    """The boards of a `can:3,4` key group; ValueError saying what is expected."""
    try:
        boards = [int(b) for b in key[len(BOARDS_GROUP) :].split(",")]
    except ValueError:
        boards = []
    if not boards or any(b not in BOARD_ADDRESSES for b in boards):
        lo, hi = BOARD_ADDRESSES[0], BOARD_ADDRESSES[-1]
        raise ValueError(f"{BOARDS_GROUP}<board>[,<board>...] with board addresses {lo}-{hi} (not {key!r})")
    return boards


@dataclass
class GrantConfig:
    """What `users` (user/password names) and `hosts` (certificate common names) may do."""

    users: list[str] = field(default_factory=list)
    hosts: list[str] = field(default_factory=list)
    publish: list[str] = field(default_factory=list)
    subscribe: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if not self.users and not self.hosts:
            raise ValueError("users and/or hosts to grant rights to")
        if not self.publish and not self.subscribe:
            raise ValueError("publish and/or subscribe keys")
        for key in self.subscribe:
            if key.startswith(BOARDS_GROUP):
                raise ValueError(f"{key!r} in publish only (subscribe to can: a bus subscribes to the whole channel)")
        for key in (*self.publish, *self.subscribe):
            if key.startswith(BOARDS_GROUP):
                board_list(key)
            elif key not in KEY_GROUPS and ("/" not in key or not key.strip() or " " in key):
                groups = ", ".join(KEY_GROUPS)
                raise ValueError(f"key groups ({groups}) or key expressions with '/' (not {key!r})")


@dataclass
class AclConfig:
    grants: list[GrantConfig]
    trust_own_certificate: bool = True  # peers presenting this host's certificate get every right

    def validate(self) -> None:
        if not self.grants:
            raise ValueError("at least one grant (an ACL without grants denies everything)")


# The sections default to None (off) but are annotated without `| None`: drivers.config then
# reports a bad value inside one by its own field (a union reports only the section as a whole).


@dataclass
class SecurityConfig:
    tls: TlsConfig = None  # type: ignore[assignment]
    auth: AuthConfig = None  # type: ignore[assignment]
    acl: AclConfig = None  # type: ignore[assignment]

    def validate(self) -> None:
        if self.tls is None and self.auth is None and self.acl is None:
            raise ValueError("tls, auth and/or acl (leave security out to turn it off)")
        if self.acl is not None:
            if any(g.users for g in self.acl.grants) and self.auth is None:
                raise ValueError("an auth section: the ACL names users, which only user/password tells apart")
            if any(g.hosts for g in self.acl.grants) and (self.tls is None or not self.tls.mtls):
                raise ValueError("tls with mtls: true: the ACL names hosts, which only client certificates tell apart")


class Security:
    """A resolved security section: absolute paths, the password read, key groups expanded.

    Built by `resolve`; `settings(listening)` is what a Zenoh session inserts into its config.
    """

    def __init__(
        self,
        cfg: SecurityConfig,
        *,
        source: str = "",
        robot: str | None = None,
        can_channel: str | None = None,
        password: str | None = None,
        own_name: str | None = None,
    ):
        self.cfg = cfg
        self.source = source
        self.robot = robot
        self.can_channel = can_channel
        self._password = password
        self.own_name = own_name  # this host's certificate common name

    def __repr__(self) -> str:  # printed with bus configs: no secrets
        parts = []
        if self.cfg.tls:
            parts.append("tls" + (" mtls" if self.cfg.tls.mtls else ""))
        if self.cfg.auth:
            parts.append(f"auth user={self.cfg.auth.user}" if self.cfg.auth.user else "auth")
        if self.cfg.acl:
            parts.append(f"acl {len(self.cfg.acl.grants)} grants")
        return f"Security({self.source or 'inline'}: {', '.join(parts)})"

    def bind(self, *, can_channel: str | None = None, robot: str | None = None) -> Security:
        """The same security for another CAN channel (or robot name)."""
        out = copy.copy(self)
        if can_channel is not None:
            out.can_channel = can_channel
        if robot is not None:
            out.robot = robot
        return out

    @property
    def tls(self) -> bool:
        return self.cfg.tls is not None

    def endpoint(self, ep: str) -> str:
        """`ep` as this security wants it: with TLS on, `tcp/...` becomes `tls/...`; other protocols fail."""
        if not self.tls:
            return ep
        proto, sep, rest = ep.partition("/")
        if sep and proto == "tcp":
            return f"tls/{rest}"
        if sep and proto == "tls":
            return ep
        raise ValueError(f"with security.tls, tcp/ or tls/ endpoints (made tls/), not {ep!r}")

    def keys(self, names: list[str]) -> list[str]:
        robot = self.robot or "*"
        channel = self.can_channel or "*"
        out: list[str] = []
        for n in names:
            if n.startswith(BOARDS_GROUP):
                frames = f"can/{channel}/frames"
                for b in board_list(n):
                    out.append(f"{frames}/to/{b:x}")
                out.append(f"can/{channel}/sync/**")  # each bus's drain queryable (zenoh_bus.sync_key)
            else:
                out.append(KEY_GROUPS[n].format(robot=robot, channel=channel) if n in KEY_GROUPS else n)
        return list(dict.fromkeys(out))

    def acl(self) -> dict[str, Any]:
        """The Zenoh `access_control` config of this section's ACL."""
        acl = self.cfg.acl
        assert acl is not None
        rules: list[dict[str, Any]] = []
        subjects: list[dict[str, Any]] = []
        policies: list[dict[str, Any]] = []

        def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> str:
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys})
            return rid

        for i, g in enumerate(acl.grants):
            ids = []
            if g.users:
                subjects.append({"id": f"grant{i}-users", "usernames": list(g.users)})
                ids.append(f"grant{i}-users")
            if g.hosts:
                subjects.append({"id": f"grant{i}-hosts", "cert_common_names": list(g.hosts)})
                ids.append(f"grant{i}-hosts")
            mine = []
            if g.publish:
                # the subject's data comes in; our interest in it (subscribers, queries) goes out to it: for
                # some boards' keys, the bus's one subscriber to the whole channel (a rule holds what it includes)
                interest = ["can" if n.startswith(BOARDS_GROUP) else n for n in g.publish]
                mine.append(rule(f"grant{i}-publish-in", "ingress", PRODUCE, self.keys(g.publish)))
                mine.append(rule(f"grant{i}-publish-out", "egress", CONSUME, self.keys(interest)))
            if g.subscribe:
                keys = self.keys(g.subscribe)
                mine.append(rule(f"grant{i}-subscribe-in", "ingress", CONSUME, keys))
                mine.append(rule(f"grant{i}-subscribe-out", "egress", PRODUCE, keys))
            policies.append({"rules": mine, "subjects": ids})
        if acl.trust_own_certificate and self.own_name:
            subjects.append({"id": "own-certificate", "cert_common_names": [self.own_name]})
            rule("own-certificate", "ingress", PRODUCE + CONSUME, ["**"])
            rule("own-certificate-out", "egress", PRODUCE + CONSUME, ["**"])
            policies.append({"rules": ["own-certificate", "own-certificate-out"], "subjects": ["own-certificate"]})
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }

    def settings(self, listening: bool, where: str = "") -> dict[str, Any]:
        """Zenoh config keys (path -> JSON value) for a session; `listening`: it has listen endpoints."""
        out: dict[str, Any] = {}
        tls, auth = self.cfg.tls, self.cfg.auth
        if tls is not None:
            out["transport/link/protocols"] = ["tls"]
            out[f"{TLS_KEY}/root_ca_certificate"] = tls.ca
            out[f"{TLS_KEY}/listen_certificate"] = tls.certificate
            out[f"{TLS_KEY}/listen_private_key"] = tls.key
            out[f"{TLS_KEY}/enable_mtls"] = tls.mtls
            out[f"{TLS_KEY}/verify_name_on_connect"] = tls.verify_name
            if tls.mtls:
                out[f"{TLS_KEY}/connect_certificate"] = tls.certificate
                out[f"{TLS_KEY}/connect_private_key"] = tls.key
        if auth is not None:
            if listening and auth.credentials is None:
                raise config.ConfigError(
                    self.source,
                    "security.auth.credentials",
                    f"a credentials file ({where or 'a session that listens'} would let anyone in without one)",
                    None,
                )
            if auth.credentials is not None:
                out["transport/auth/usrpwd/dictionary_file"] = auth.credentials
            if auth.user is not None:
                out["transport/auth/usrpwd/user"] = auth.user
                out["transport/auth/usrpwd/password"] = self._password
        if listening and self.cfg.acl is not None:
            out["access_control"] = self.acl()
        return out


# ---------------------------------------------------------------------------- loading


def _file(source: str, name: str, base: Path, value: str) -> str:
    path = Path(value).expanduser()
    path = path if path.is_absolute() else base / path
    if not path.is_file():
        raise config.ConfigError(source, name, "an existing file (relative to the YAML file's folder)", value)
    return str(path.resolve())


def _common_name(path: str) -> str | None:
    """The subject common name of the PEM certificate at `path` (None: none, or not a certificate)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError):
        return None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else None


def resolve(
    cfg: SecurityConfig,
    base: str | Path,
    source: str = "",
    *,
    robot: str | None = None,
    can_channel: str | None = None,
    field_prefix: str = "security",
) -> Security:
    """Check `cfg`'s files (relative to `base`), read the password, and bind the key groups."""
    base = Path(base)
    cfg = copy.deepcopy(cfg)
    own_name = None
    if cfg.tls is not None:
        f = f"{field_prefix}.tls"
        cfg.tls.ca = _file(source, f"{f}.ca", base, cfg.tls.ca)
        cfg.tls.certificate = _file(source, f"{f}.certificate", base, cfg.tls.certificate)
        cfg.tls.key = _file(source, f"{f}.key", base, cfg.tls.key)
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        try:
            ctx.load_verify_locations(cafile=cfg.tls.ca)
        except (ssl.SSLError, ValueError) as e:
            raise config.ConfigError(source, f"{f}.ca", f"a PEM CA certificate ({e})", cfg.tls.ca) from None
        try:
            ctx.load_cert_chain(cfg.tls.certificate, cfg.tls.key)
        except (ssl.SSLError, ValueError) as e:
            raise config.ConfigError(
                source, f"{f}.key", f"a PEM certificate and the private key that matches it ({e})", cfg.tls.key
            ) from None
        own_name = _common_name(cfg.tls.certificate)
    password = None
    if cfg.auth is not None:
        f = f"{field_prefix}.auth"
        auth = cfg.auth
        if auth.credentials is not None:
            auth.credentials = _file(source, f"{f}.credentials", base, auth.credentials)
            lines = [ln for ln in Path(auth.credentials).read_text().splitlines() if ln.strip()]
            bad = [ln for ln in lines if ":" not in ln or ln.startswith(":")]
            if not lines or bad:
                raise config.ConfigError(
                    source, f"{f}.credentials", "a file of user:password lines", auth.credentials
                ) from None
        if auth.password_file is not None:
            auth.password_file = _file(source, f"{f}.password_file", base, auth.password_file)
            password = Path(auth.password_file).read_text().strip("\r\n")
            if not password:
                raise config.ConfigError(
                    source, f"{f}.password_file", "a file holding the password", auth.password_file
                )
        else:
            password = auth.password
    return Security(cfg, source=source, robot=robot, can_channel=can_channel, password=password, own_name=own_name)


def load_security(spec: Any, *, can_channel: str | None = None) -> Security:
    """A `Security` from what a CAN bus is given as `security=`.

    `spec`: a `Security` (as `load_robot` puts in the bus config); a YAML file path, either a robot
    config (its `security:` section, robot name from `name:`) or the section alone, paths relative
    to the file; or the section as a mapping, paths relative to the working directory.
    """
    if isinstance(spec, Security):
        return spec.bind(can_channel=can_channel)
    if isinstance(spec, Mapping):
        cfg = config.from_dict(SecurityConfig, spec, source="security=", path="security")
        return resolve(cfg, Path.cwd(), "security=", can_channel=can_channel)
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        data = config.read_yaml(path)
        robot = data.get("name") if isinstance(data.get("name"), str) else None
        if "security" in data:
            data = data["security"]
            if not isinstance(data, Mapping):
                raise config.ConfigError(str(path), "security", "a mapping (SecurityConfig)", data)
        cfg = config.from_dict(SecurityConfig, data, source=str(path), path="security")
        return resolve(cfg, path.parent, str(path), robot=robot, can_channel=can_channel)
    raise config.ConfigError("", "security", "a Security, a YAML file path or a mapping", spec)


def _zenoh_buses(bus: Any, channel: Any = None):
    """(config, channel) of the `zenoh` buses in a CAN bus config: itself, or wrapped in `faulty` buses."""
    while isinstance(bus, dict):
        channel = bus.get("channel", channel)
        if bus.get("interface") == "zenoh":
            yield bus, channel
            return
        if bus.get("interface") != "faulty":
            return
        bus = bus.get("wrapped")


def _absolute(sec: SecurityConfig, base: Path) -> None:
    """Make the section's file names absolute (they are relative to the YAML), so a copy of the config
    written elsewhere (a run folder) still finds them."""
    for part, names in ((sec.tls, ("ca", "certificate", "key")), (sec.auth, ("credentials", "password_file"))):
        for name in names if part is not None else ():
            value = getattr(part, name)
            if value is not None and not Path(value).is_absolute():
                setattr(part, name, str(base / value))


def apply_to_robot(cfg: Any, path: str | Path) -> None:
    """Resolve `cfg.security` (a `RobotConfig`'s, read from `path`) and hand it to its Zenoh sessions."""
    if cfg.security is None:
        return
    source = str(path)
    _absolute(cfg.security, Path(path).resolve().parent)
    buses = list(_zenoh_buses(cfg.can.bus))
    channel = str(buses[0][1]) if buses and buses[0][1] is not None else None
    sec = resolve(cfg.security, Path(path).parent, source, robot=cfg.name, can_channel=channel)
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.zenoh, name)):
            try:
                sec.endpoint(ep)
            except ValueError:
                raise config.ConfigError(source, f"zenoh.{name}[{i}]", _TLS_ENDPOINT, ep) from None
    cfg.zenoh.security = sec
    for bus, _ in buses:
        for name in ("listen", "connect"):
            eps = bus.get(name)
            for ep in [eps] if isinstance(eps, str) else eps or []:
                try:
                    sec.endpoint(ep)
                except ValueError:
                    raise config.ConfigError(source, f"can.bus.{name}", _TLS_ENDPOINT, ep) from None
        bus.setdefault("security", sec)
