"""The `sim` section of a robot config, typed (`SimConfig`): what the simulator needs beyond the hardware
description. The world (`sim_bridge.world`) and the models (`sim_bridge.models`) both read it; it imports
neither, nor MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from drivers.config import from_dict
from drivers.robot import RobotConfig

MS = 1e-3


@dataclass
class MarkerSpec:
    """The visual marker on the hand (a sphere)."""

    radius: float = 0.015  # m
    rgba: tuple[float, float, float, float] = (0.1, 0.8, 0.1, 1.0)

    def validate(self) -> None:
        if self.radius <= 0 or not all(0 <= c <= 1 for c in self.rgba):
            raise ValueError("positive radius and rgba in [0, 1]")


@dataclass
class CameraMount:
    """Where the simulator puts one of the robot config's cameras: on a mount point the model names (None:
    the model's default), at `pos` (m, in the mount's frame) looking at `look_at` (m, world frame) where
    the model places cameras freely (None: the model's defaults)."""

    mount: str | None = None
    pos: list[float] | None = None
    look_at: list[float] | None = None

    def validate(self) -> None:
        if any(v is not None and len(v) != 3 for v in (self.pos, self.look_at)):
            raise ValueError("pos and look_at as [x, y, z]")


@dataclass
class SimConfig:
    """The `sim` section of a robot config: what the simulator daemon needs beyond the hardware description."""

    # The model, by name (`sim_bridge.models.find_model`): an entry point of `confsm.sim_models` (james,
    # icub, pantilt), a registered name, or `package.module:build`.
    model: str
    # Physics step, s. It divides 1 ms (several physics steps per card tick) or is a whole
    # number of ms (one physics step every few card ticks).
    timestep: float = 0.001
    realtime_factor: float | Literal["max"] = 1.0  # robot seconds per wall second; "max": unpaced (free only)
    # lockstep: robot time advances only while every learner client waits in it (the same seed gives
    # the same run); free: the world runs on at `realtime_factor`, as hardware does; auto (`confsm sim`'s
    # default): free while no lockstep client is attached, lockstep while one is.
    sync: Literal["lockstep", "free", "auto"] = "free"
    epoch: float | None = None  # robot time at start, s since 1970; None: the wall time then
    clock_period_ms: int = 10  # free: how often the robot clock is published, robot time
    marker: MarkerSpec = field(default_factory=MarkerSpec)
    rest: dict[str, float] = field(default_factory=dict)  # deg, model joints that no card drives
    # Render and publish a camera only while someone subscribes to it (Zenoh matching status).
    render_on_demand: bool = True
    cameras: dict[str, CameraMount] = field(default_factory=dict)  # per camera of the robot config
    model_options: dict[str, Any] = field(default_factory=dict)  # the model's own, validated by the model
    cache_dir: str | None = None  # built-model cache; None: ~/.cache/confsm/models

    def validate(self) -> None:
        if not self.model:
            raise ValueError("a model name")
        if self.timestep <= 0:
            raise ValueError("positive timestep")
        if not (whole_ratio(MS, self.timestep) or whole_ratio(self.timestep, MS)):
            raise ValueError("timestep dividing 1 ms (e.g. 0.0005) or a whole number of ms (e.g. 0.002)")
        if self.realtime_factor != "max" and self.realtime_factor <= 0:
            raise ValueError("positive realtime_factor or 'max'")
        if self.clock_period_ms < 1:
            raise ValueError("clock_period_ms >= 1")
        if self.epoch is not None and not (0 <= self.epoch < 1e11):
            raise ValueError("epoch in seconds since 1970 (e.g. 1767225600.0)")


def whole_ratio(a: float, b: float) -> int:
    """a / b when it is a whole number >= 1, else 0."""
    n = round(a / b)
    return n if n >= 1 and abs(n * b - a) < 1e-9 * a else 0


def sim_config(robot_cfg: RobotConfig) -> SimConfig:
    """Validate the robot config's opaque `sim` mapping (errors name `sim.<field>`)."""
    return from_dict(SimConfig, robot_cfg.sim, source=f"robot {robot_cfg.name}", path="sim")
