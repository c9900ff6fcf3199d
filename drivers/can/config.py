"""Config of a robot's CAN side: the bus and, per part, which board and channel drive each joint."""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field
from typing import Any

from drivers.config import ConfigError

# What python-can takes for every interface beside its bus class's own parameters (`can.util.load_config`
# and `BusABC.__init__`).
COMMON_BUS_KEYS = frozenset(
    {"interface", "channel", "can_filters", "bitrate", "data_bitrate", "fd", "timing", "auto_reset", "state"}
)


def bus_keys(interface: str) -> frozenset[str] | None:
    """The `can.bus` keys `interface` takes: its bus class's named parameters and `COMMON_BUS_KEYS`; None
    when its class does not import here (a missing driver: `make_bus` says so when it opens the bus).
    An interface python-can does not know raises ValueError."""
    import can
    from can.interfaces import BACKENDS  # python-can's table: built-ins and `can.interface` entry points

    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"one of python-can's interfaces {sorted(can.VALID_INTERFACES)}")
    module, name = BACKENDS[interface]
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, can.CanInterfaceNotImplementedError):
        return None
    params = inspect.signature(cls.__init__).parameters.values()
    named = {p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)} - {"self"}
    return COMMON_BUS_KEYS | named


@dataclass
class JointConfig:
    """One joint behind a control card. Angles in degrees, speeds in degrees per second."""

    name: str
    board: int  # CAN address 1..14
    channel: int  # 0 or 1: two joints per board
    ticks_per_deg: float = 11.375  # sign included (a reversed encoder is negative)
    min: float = -180.0
    max: float = 180.0
    ref_speed: float = 50.0
    home: float = 0.0  # where the simulator starts the joint
    max_speed: float = 200.0  # the firmware caps every move at this speed (a POSITION_MOVE asking more gets this)
    overtravel: float = 2.0  # the firmware faults the joint once its measured angle is this far past a limit
    tolerance: float = 1.0  # the host confirms a move once the encoder is this close to the target

    def validate(self) -> None:
        if not 1 <= self.board <= 14:
            raise ValueError(f"board address 1..14 for joint {self.name}")
        if self.channel not in (0, 1):
            raise ValueError(f"channel 0 or 1 for joint {self.name}")
        if self.ticks_per_deg == 0:
            raise ValueError(f"non-zero ticks_per_deg for joint {self.name}")
        if not self.min <= self.home <= self.max:
            raise ValueError(f"min <= home <= max for joint {self.name}")
        if self.ref_speed <= 0:
            raise ValueError(f"positive ref_speed for joint {self.name}")
        if not self.max_speed >= self.ref_speed:
            raise ValueError(f"max_speed >= ref_speed for joint {self.name}")
        if not self.overtravel > 0 or not self.tolerance > 0:
            raise ValueError(f"positive overtravel and tolerance for joint {self.name}")


@dataclass
class CoupledLimit:
    """A limit on a weighted sum of a part's joints (degrees), which no card's own box knows: iCub's eyes are
    commanded as version and vergence, and each eye's pan (version +- vergence / 2) stops at +-50 deg."""

    weights: dict[str, float]  # joint name -> weight
    min: float
    max: float

    def validate(self) -> None:
        if not self.weights or not self.min < self.max:
            raise ValueError("weights of one joint or more, and min < max")

    def value(self, q: dict[str, float]) -> float:
        return sum(w * q[n] for n, w in self.weights.items())


@dataclass
class PartConfig:
    """A group of joints addressed together (e.g. `right_arm`, `head`), like a YARP part."""

    joints: list[JointConfig]
    coupled_limits: list[CoupledLimit] = field(default_factory=list)

    def validate(self) -> None:
        seen = set()
        for j in self.joints:
            if (j.board, j.channel) in seen:
                raise ValueError(f"one joint per board/channel, {j.name} repeats ({j.board}, {j.channel})")
            seen.add((j.board, j.channel))
        names = {j.name for j in self.joints}
        for i, lim in enumerate(self.coupled_limits):
            if not set(lim.weights) <= names:
                raise ValueError(f"coupled_limits[{i}]: joints of this part {sorted(names)}, not {sorted(lim.weights)}")


@dataclass
class CanConfig:
    """`bus` goes to python-can unchanged (`can.Bus(**bus)`), so any interface python-can knows works."""

    bus: dict[str, Any] = field(default_factory=lambda: {"interface": "virtual", "channel": "confsm"})
    parts: dict[str, PartConfig] = field(default_factory=dict)

    def validate(self) -> None:
        if "interface" not in self.bus:
            raise ValueError("bus.interface (virtual, socketcan, udp_multicast, zenoh, ...)")
        interface = self.bus["interface"]
        try:
            keys = bus_keys(interface)
        except ValueError as e:
            raise ConfigError("", "bus.interface", str(e), interface) from None
        unknown = sorted(set(self.bus) - keys) if keys is not None else []
        if unknown:  # python-can would pass it on unread: a misspelt channel meant a bus nobody else is on
            key = unknown[0]
            raise ConfigError("", f"bus.{key}", f"a key of the {interface} interface {sorted(keys)}", self.bus[key])
        seen: dict[tuple[int, int], str] = {}
        for part in self.parts.values():
            for j in part.joints:
                if (j.board, j.channel) in seen:
                    raise ValueError(f"{j.name} and {seen[(j.board, j.channel)]} share board/channel")
                seen[(j.board, j.channel)] = j.name

    def joint(self, name: str) -> JointConfig:
        for part in self.parts.values():
            for j in part.joints:
                if j.name == name:
                    return j
        raise KeyError(name)
