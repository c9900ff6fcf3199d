"""A pan-tilt camera head: two joints, one camera, a green target in front of it (the example of
docs/adding-a-robot.md).

Joints: `pan` turns the head about the vertical axis (> 0 looks left, so the scene moves right in the
image), `tilt` about its horizontal axis (> 0 looks up, the scene moves down). Position actuators,
kp 5 N m/rad, kv 0.3 N m s/rad, on light bodies with armature: a 20 deg step of the set point is
within 0.5 deg in 0.27 s (1 deg overshoot).
The camera sits on the tilting head (mount `head`, `sim.cameras.<name>.pos` in the head frame, default
`LENS`) and looks along the head's forward axis (image right = the head's right, image up = its up).
The marker is a sphere in the scene (`sim.model_options`, `Options`): fixed in the world at `target`,
or, with `sway` > 0, swaying left and right about it (a frictionless spring-mass on a slide joint,
`sway` m either side, one swing in `sway_period` s of robot time). Plain black background, no
contacts, no shadows, as James.

Frame: x forward, y left, z up, origin at the foot of the stand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from drivers.config import ConfigError
from sim_bridge.models import (
    HIDDEN_FROM_EYES,
    MARKER,
    camera_mount,
    check_mount,
    fovy_deg,
    mjcf_prologue,
    model_options,
)

if TYPE_CHECKING:
    from drivers.robot import RobotConfig
    from sim_bridge.sim_config import SimConfig

PAN_AXIS = np.array([0.0, 0.0, 0.30])  # top of the stand, where the pan and tilt axes meet
LENS = np.array([0.05, 0.0, 0.03])  # camera, head frame: ahead of and above the tilt axis
KP, KV = 5.0, 0.3
MOUNTS = ["head"]
TARGET_MASS = 0.1  # kg, of the swaying target


@dataclass
class Options:
    """`sim.model_options` of the pan-tilt head."""

    target: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.33])  # m, world frame
    sway: float = 0.0  # m either side of `target` along y; 0: the target stays put
    sway_period: float = 4.0  # s of robot time for one swing there and back

    def validate(self) -> None:
        if len(self.target) != 3:
            raise ValueError("target as [x, y, z]")
        if self.sway < 0 or self.sway_period <= 0:
            raise ValueError("sway >= 0 and a positive sway_period")


def _fmt(v: np.ndarray | list[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def mjcf(robot_cfg: RobotConfig, sim: SimConfig) -> str:
    """The model's MJCF text."""
    opts = model_options(Options, robot_cfg, sim.model_options)
    cameras = []
    for name, cam in robot_cfg.cameras.items():
        mount = camera_mount(robot_cfg, sim, name, "head")
        check_mount(robot_cfg, name, mount, MOUNTS, placed=True)
        if mount.look_at is not None:  # the head turns the camera: it looks where the head does
            where = f"robot {robot_cfg.name}"
            raise ConfigError(
                where, f"sim.cameras.{name}.look_at", "no look_at (the camera looks along the head)", mount.look_at
            )
        pos = LENS if mount.pos is None else mount.pos
        cameras.append(
            f'<camera name="{name}" pos="{_fmt(pos)}" xyaxes="0 -1 0 0 0 1" fovy="{fovy_deg(cam.fy, cam.height):.6f}"/>'
        )
    width = max([640, *(c.width for c in robot_cfg.cameras.values())])
    height = max([480, *(c.height for c in robot_cfg.cameras.values())])
    r, g, b, a = sim.marker.rgba
    start = np.asarray(opts.target, float) - [0.0, opts.sway, 0.0]
    # A spring pulling toward `target` from a start `sway` to its right: it swings to `sway` on its left.
    stiffness = TARGET_MASS * (2 * math.pi / opts.sway_period) ** 2
    slide = (
        f'<joint name="target_sway" type="slide" axis="0 1 0" stiffness="{stiffness:.6g}" springref="{opts.sway}"/>'
        if opts.sway > 0
        else ""
    )
    newline = "\n        "
    return f"""
{mjcf_prologue("pantilt", width, height)}
    <geom name="stand" type="cylinder" fromto="0 0 0 0 0 {PAN_AXIS[2] - 0.04}" size="0.02"/>
    <body name="pan_link" pos="{_fmt(PAN_AXIS)}" gravcomp="1">
      <joint name="pan" axis="0 0 1" range="-90 90" armature="0.01" damping="0.02"/>
      <geom type="cylinder" fromto="0 0 -0.04 0 0 -0.01" size="0.03" mass="0.2"/>
      <body name="head" gravcomp="1">
        <joint name="tilt" axis="0 -1 0" range="-60 60" armature="0.01" damping="0.02"/>
        <geom name="head" type="box" pos="0.01 0 0.03" size="0.04 0.05 0.03" mass="0.3"
              group="{HIDDEN_FROM_EYES}" rgba="0.85 0.85 0.85 1"/>
        {newline.join(cameras)}
      </body>
    </body>
    <body name="target" pos="{_fmt(start)}">
      {slide}
      <geom name="{MARKER}" type="sphere" size="{sim.marker.radius}" rgba="{r} {g} {b} {a}" mass="{TARGET_MASS}"/>
    </body>
  </worldbody>
  <actuator>
    <position name="pan" joint="pan" kp="{KP}" kv="{KV}"/>
    <position name="tilt" joint="tilt" kp="{KP}" kv="{KV}"/>
  </actuator>
</mujoco>
"""


def build(robot_cfg: RobotConfig, sim: SimConfig) -> mujoco.MjModel:
    """Compile the head for this robot config (camera intrinsics, target and marker from it)."""
    return mujoco.MjModel.from_xml_string(mjcf(robot_cfg, sim))
