"""James (IIT, 2006-2008) as an MJCF model built in code.

No public model of James exists. This is an approximation: a fixed upper body with one right
arm of capsules, using the iCub's link lengths (upper arm 0.152 m, forearm 0.137 m, hand
0.0625 m; James was built by the same group with similar kinematics) and the iCub's joint
names, joint order (shoulder pitch -> roll -> yaw (upper-arm roll) -> elbow) and sign
conventions:
- `r_shoulder_pitch` < 0 raises the arm forward;
- `r_shoulder_roll` > 0 abducts it (out to the right);
- `r_shoulder_yaw` > 0 rotates the upper arm inward (the flexed forearm swings toward the body);
- `r_elbow` > 0 flexes the forearm forward.
The wrist is rigid. Each camera of the robot config is fixed in the head (mount `head`), by default
at `EYE` looking down at `GAZE`, the hand's workspace (`sim.cameras.<name>.pos`, torso frame, and
`.look_at` move it); no `sim.model_options`. A green sphere on the hand is the visual marker, seen
against a plain black background (no table or wall: on a CPU renderer every covered pixel costs, and the paper-sized
run renders thousands of frames). No contacts, gravity compensated bodies, position actuators
(kp 30 N m/rad, kv 2 N m s/rad), no shadows, no anti-aliasing, coarse tessellation.

Frame: x forward, y left, z up, origin at the waist.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from drivers.config import ConfigError
from sim_bridge.models import HIDDEN_FROM_EYES, MARKER, camera_mount, check_mount, fovy_deg, mjcf_prologue

if TYPE_CHECKING:
    from drivers.robot import RobotConfig
    from sim_bridge.sim_config import SimConfig

UPPER_ARM, FOREARM, HAND = 0.152, 0.137, 0.0625
SHOULDER = np.array([0.0, -0.13, 0.25])  # right shoulder, waist frame
EYE = np.array([0.035, -0.06, 0.435])  # the right eye, in the head
# Where the eye looks, chosen (with EYE, inside the head) so that the hand's sweep over the
# configured joint box of shoulder pitch x upper-arm roll stays in view and touches as many
# cells of an 8x8 image grid as a camera in the head can (about half: from the head, the
# sweep is a curved band).
GAZE = np.array([0.33, -0.205, 0.015])
ARM_KP, ARM_KV = 30.0, 2.0
JOINT_RANGES = {  # the iCub's, degrees
    "r_shoulder_pitch": (-95.5, 10.0),
    "r_shoulder_roll": (0.0, 160.8),
    "r_shoulder_yaw": (-37.0, 80.0),
    "r_elbow": (15.0, 106.0),
}
MOUNTS = ["head"]  # camera mount points


def _xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    """MuJoCo camera axes (image right, image up) for a camera at `pos` looking at `target`."""
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def mjcf(robot_cfg: RobotConfig, sim: SimConfig) -> str:
    """The model's MJCF text."""
    if sim.model_options:
        raise ConfigError(f"robot {robot_cfg.name}", "sim.model_options", "no options for james", sim.model_options)
    cameras = []
    for name, cam in robot_cfg.cameras.items():
        mount = camera_mount(robot_cfg, sim, name, "head")
        check_mount(robot_cfg, name, mount, MOUNTS, placed=True)
        pos = EYE if mount.pos is None else np.asarray(mount.pos, float)
        gaze = GAZE if mount.look_at is None else np.asarray(mount.look_at, float)
        cameras.append(
            f'<camera name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}" xyaxes="{_xyaxes(pos, gaze)}"\n'
            f'              fovy="{fovy_deg(cam.fy, cam.height):.6f}"/>'
        )
    camera_xml = "\n      ".join(cameras)
    width = max([640, *(c.width for c in robot_cfg.cameras.values())])
    height = max([480, *(c.height for c in robot_cfg.cameras.values())])
    r, g, b, a = sim.marker.rgba
    sx, sy, sz = SHOULDER
    joints = {
        name: f'<joint name="{name}" axis="{axis}" range="{lo} {hi}" armature="0.01" damping="0.05"/>'
        for (name, (lo, hi)), axis in zip(JOINT_RANGES.items(), ("0 1 0", "-1 0 0", "0 0 1", "0 -1 0"), strict=True)
    }
    actuators = "\n".join(f'<position name="{n}" joint="{n}" kp="{ARM_KP}" kv="{ARM_KV}"/>' for n in JOINT_RANGES)
    return f"""
{mjcf_prologue("james", width, height)}
    <body name="torso">
      <geom name="torso" type="box" pos="0 0 0.12" size="0.06 0.1 0.14"/>
      <geom name="neck" type="capsule" fromto="0 0 0.26 0 0 0.33" size="0.025"/>
      <geom name="head" type="sphere" pos="0 -0.02 0.41" size="0.075" group="{HIDDEN_FROM_EYES}"
            rgba="0.85 0.85 0.85 1"/>
      {camera_xml}
    </body>
    <body name="r_shoulder_1" pos="{sx} {sy} {sz}" gravcomp="1">
      {joints["r_shoulder_pitch"]}
      <geom type="sphere" size="0.035" mass="0.3"/>
      <body name="r_shoulder_2" gravcomp="1">
        {joints["r_shoulder_roll"]}
        <geom type="sphere" size="0.01" mass="0.05"/>
        <body name="r_upper_arm" gravcomp="1">
          {joints["r_shoulder_yaw"]}
          <geom type="capsule" fromto="0 0 0 0 0 {-UPPER_ARM}" size="0.028" mass="0.6"/>
          <body name="r_forearm" pos="0 0 {-UPPER_ARM}" gravcomp="1">
            {joints["r_elbow"]}
            <geom type="capsule" fromto="0 0 0 0 0 {-FOREARM}" size="0.024" mass="0.4"/>
            <body name="r_hand" pos="0 0 {-FOREARM}" gravcomp="1">
              <geom type="capsule" fromto="0 0 0 0 0 -0.03" size="0.018" mass="0.2"/>
              <geom name="{MARKER}" type="sphere" pos="0 0 {-HAND}" size="{sim.marker.radius}"
                    rgba="{r} {g} {b} {a}" mass="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""


def build(robot_cfg: RobotConfig, sim: SimConfig) -> mujoco.MjModel:
    """Compile James for this robot config (camera intrinsics and physics settings from it)."""
    return mujoco.MjModel.from_xml_string(mjcf(robot_cfg, sim))
