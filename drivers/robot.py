"""The robot config: one YAML per robot, naming its hardware and which drivers serve it."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from drivers import config
from drivers.camera_config import CameraConfig
from drivers.can.config import CanConfig
from drivers.can.zenoh_bus import rendezvous_port
from drivers.extras import extra_for
from drivers.outlets import FoxgloveConfig, Ros2Config
from drivers.security import SecurityConfig, apply_to_robot
from drivers.teardown import Closing
from drivers.zenoh_session import ZenohConfig


@dataclass
class RobotConfig:
    """Everything a learner needs to reach a robot, and what starts the robot side.

    `driver` names the object that brings the robot side up (`module:attr`), loaded by name
    the way python-can loads an interface: a simulator for `confsm sim`/`confsm run`, or
    nothing for a real robot whose cards and cameras are already on the network.
    `sim` is opaque here; the driver validates it.
    """

    name: str
    driver: str | None = None
    can: CanConfig = field(default_factory=CanConfig)
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    sim: dict[str, Any] = field(default_factory=dict)
    # TLS, user/password, ACL for every Zenoh session (drivers/security.py); off when left out
    # (annotated without `| None` so that a bad value inside is reported by its own field).
    security: SecurityConfig = None  # type: ignore[assignment]
    # The robot to other ecosystems' tools, started by the robot side (simulator, `confsm robot`): ROS 2 over
    # rmw_zenoh (drivers/ros2.py) and a live Foxglove server (drivers/foxglove_live.py); both off by default.
    ros2: Ros2Config = field(default_factory=Ros2Config)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)

    def validate(self) -> None:
        if not self.name or "/" in self.name or "*" in self.name:
            raise ValueError("a robot name usable as a Zenoh key prefix (no '/' or '*')")


class RobotSide(Protocol):
    """What a robot driver (`driver:` of a robot config: a simulator, `drivers.real.RealRobot`) offers the
    command that runs it: `confsm sim` and `confsm robot` start it, wait until a signal or until its own
    loop ends (`wait` true; `error` says why), then stop it."""

    session: Any  # the Zenoh session it serves on

    error: BaseException | None  # what ended it, if it failed

    def start(self) -> RobotSide: ...

    def wait(self, timeout: float | None = None) -> bool: ...

    def stop(self) -> None: ...


def start_outlets(robot_cfg: RobotConfig, session: Any) -> list[Closing]:
    """What a robot side starts beside itself on its `session`, by config: the ROS 2 bridge (`ros2.enabled`)
    and the live Foxglove server (`foxglove.enabled`). Close them, last first (`close_outlets`), before the
    session."""
    out: list[Closing] = []
    try:
        if robot_cfg.ros2.enabled:
            from drivers.ros2 import Ros2Bridge

            out.append(Ros2Bridge(robot_cfg, session))
        if robot_cfg.foxglove.enabled:
            from drivers.foxglove_live import FoxgloveLive

            fox = robot_cfg.foxglove
            try:
                out.append(FoxgloveLive(robot_cfg, session))
            except RuntimeError as e:  # the port is taken, or the host is not this machine's
                what = f"ws://{fox.host}:{fox.port} free to listen on ({e})"
                raise config.ConfigError(robot_cfg.name, "foxglove.port", what, fox.port) from None
    except BaseException:
        close_outlets(out)
        raise
    return out


def close_outlets(outlets: list[Closing]) -> None:
    while outlets:
        outlets.pop().close()


def _can_endpoints(bus: Any) -> list[str]:
    """Where other processes reach a CAN bus over Zenoh (itself, or wrapped in `faulty` buses); [] for others."""
    channel = None
    while isinstance(bus, dict) and bus.get("interface") == "faulty":
        channel, bus = bus.get("channel", channel), bus.get("wrapped")
    if not isinstance(bus, dict) or bus.get("interface") != "zenoh":
        return []
    if bus.get("zenoh_config"):
        return ["the endpoints of its CAN bus's zenoh_config"]
    eps: list[str] = []
    for name in ("listen", "connect"):
        value = bus.get(name)
        eps += [value] if isinstance(value, str) else value or []
    if eps:
        return eps
    channel = bus.get("channel", channel)
    return [f"tcp/127.0.0.1:{bus.get('port') or rendezvous_port('can0' if channel is None else str(channel))}"]


def unsecured_line(robot_cfg: RobotConfig, own_session: bool = True) -> str | None:
    """What a robot side says at start when its config has no `security:` section and another process can
    reach it (its own session's endpoints when `own_session`, its CAN bus over Zenoh), else None."""
    if robot_cfg.security is not None or robot_cfg.zenoh.security is not None:
        return None
    can_eps = _can_endpoints(robot_cfg.can.bus)
    eps = [*robot_cfg.zenoh.listen, *robot_cfg.zenoh.connect] if own_session else []
    if not eps and not can_eps:
        return None  # in-process only: no other process reaches it
    what = "its joints" if can_eps else "it"
    where = " or ".join([*eps, *(f"{e} (CAN)" for e in can_eps)])
    return (
        f"{robot_cfg.name} is not secured: any process that reaches {where} can command {what} "
        "(add a security: section to its robot config; docs/security.md)"
    )


def load_robot(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> RobotConfig:
    cfg = config.load(RobotConfig, path, overrides)
    apply_to_robot(cfg, path)  # security: paths from the YAML's folder, into zenoh and the CAN bus config
    return cfg


def load_object(spec: str) -> Any:
    """Import `package.module:attr` (or `package.module.attr`)."""
    module, sep, attr = spec.partition(":")
    if not sep:
        module, _, attr = spec.rpartition(".")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        if extra_for(e):
            raise  # the name is right, an extra it needs is not installed: the command names the extra
        raise config.ConfigError("", "driver", "an importable 'module:attr'", spec) from e
