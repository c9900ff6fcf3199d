"""The robot config: one YAML per robot, naming its hardware and which drivers serve it."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from drivers import config
from drivers.camera_config import CameraConfig
from drivers.can.config import CanConfig
from drivers.extras import extra_for
from drivers.security import SecurityConfig, apply_to_robot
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
