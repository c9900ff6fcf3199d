"""MuJoCo models of James and iCub, built at run time.

Conventions every model follows, so that `sim_bridge.world` needs no per-robot code:
- each joint a robot config drives has a position actuator of the same name; the angle it reads
  back is the model joint of that name, or else the fixed tendon of that name (iCub's eye
  version and vergence, coupled over the two eye pan joints);
- each configured camera is a model camera of the same name, with the configured intrinsics;
- the hand marker is the geom `MARKER`;
- geoms in `HIDDEN_FROM_EYES` (e.g. the head shell, which has no eye holes) are not drawn
  when rendering from the robot's own cameras.
"""

from __future__ import annotations

import math

HIDDEN_FROM_EYES = 3  # geom group
MARKER = "marker"  # geom name


def fovy_deg(fy: float, height: int) -> float:
    """MuJoCo's vertical field of view for a pinhole of focal length `fy` pixels."""
    return math.degrees(2.0 * math.atan(height / (2.0 * fy)))
