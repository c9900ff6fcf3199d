"""The robot to other ecosystems' tools, by config: ROS 2 over rmw_zenoh (`drivers/ros2.py`) and a live
Foxglove server (`drivers/foxglove_live.py`), started by the robot side beside its own topics.

    ros2: {enabled: true}             # a robot YAML's sections (both off by default)
    foxglove: {enabled: true, port: 8765}

This module holds their config only, so that a robot config loads without `rosbags` or `foxglove-sdk`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal


@dataclass
class Ros2Config:
    """The robot's ROS 2 face (`ros2:` of a robot config); off unless `enabled`."""

    enabled: bool = False
    domain_id: int = 0  # ROS_DOMAIN_ID
    # The distribution whose message definitions (CDR layout, RIHS01 type hashes) the bridge uses: rosbags'
    # type store of it. The standard messages the bridge sends hash the same in all three.
    distro: Literal["jazzy", "kilted", "lyrical"] = "jazzy"
    node: str = "confsm_bridge"
    joint_rate_hz: float = 50.0  # JointState messages per robot second
    cameras: bool = True
    commands: bool = True

    def validate(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ValueError("domain_id between 0 and 232 (ROS_DOMAIN_ID)")
        if not self.joint_rate_hz > 0:
            raise ValueError("joint_rate_hz above 0")
        if not self.node or not self.node.replace("_", "a").isalnum():
            raise ValueError("node: a ROS 2 node name (letters, digits, '_')")


@dataclass
class FoxgloveConfig:
    """The live Foxglove server (`foxglove:` of a robot config); off unless `enabled`."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port
    cameras: bool = True

    def validate(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError("port between 0 and 65535")
        if not self.host:
            raise ValueError("host: an address to listen on, e.g. 127.0.0.1")


def stamp_ns(t: float) -> int:
    """Robot time `t` (s since 1970) in ns: whole seconds apart, since `t * 1e9` rounds to 256 ns there."""
    sec = math.floor(t)
    return max(0, sec * 1_000_000_000 + round((t - sec) * 1e9))
