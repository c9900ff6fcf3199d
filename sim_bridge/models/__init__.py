"""Simulator models, found by name (`sim.model` in a robot config) as python-can finds interfaces.

A model is a function `build(robot_cfg, sim) -> mujoco.MjModel`. `find_model` looks a name up in
`register`ed models, then in the entry points of the group `confsm.sim_models` (James, iCub and the
pan-tilt head are declared in pyproject.toml; another package declares its own), and takes a
`package.module:attr` as it is, so a model file that is not installed still loads.

Conventions every model follows, so that `sim_bridge.world` needs no per-robot code:
- each joint a robot config drives has a position actuator of the same name; the angle it reads
  back is the model joint of that name, or else the fixed tendon of that name (iCub's eye
  version and vergence, coupled over the two eye pan joints);
- each configured camera is a model camera of the same name, with the configured intrinsics,
  placed where `sim.cameras.<name>` mounts it (`camera_mount`);
- options only one model has live in `sim.model_options` (`model_options` validates them);
- the marker is the geom `MARKER`;
- geoms in `HIDDEN_FROM_EYES` (e.g. the head shell, which has no eye holes) are not drawn
  when rendering from the robot's own cameras.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, TypeVar

from drivers.config import ConfigError, from_dict

if TYPE_CHECKING:
    import mujoco

    from drivers.robot import RobotConfig
    from sim_bridge.sim_config import CameraMount, SimConfig

HIDDEN_FROM_EYES = 3  # geom group
MARKER = "marker"  # geom name
MODEL_GROUP = "confsm.sim_models"  # entry points: name = "package.module:build"

ModelBuilder = Callable[["RobotConfig", "SimConfig"], "mujoco.MjModel"]
T = TypeVar("T")
_registered: dict[str, ModelBuilder] = {}


def register(name: str, build: ModelBuilder) -> None:
    """Make `build` the model `sim.model: name` in this process (a plugin or a test; installed packages
    declare an entry point instead)."""
    _registered[name] = build


def model_names() -> list[str]:
    """The names `find_model` knows: registered ones and the `confsm.sim_models` entry points."""
    return sorted({*_registered, *(ep.name for ep in entry_points(group=MODEL_GROUP))})


def find_model(name: str, where: str) -> ModelBuilder:
    """The builder of model `name`; an unknown name is a ConfigError on `sim.model` listing the known ones."""
    from drivers.robot import load_object

    if name in _registered:
        return _registered[name]
    found = [ep for ep in entry_points(group=MODEL_GROUP) if ep.name == name]
    if found:
        return found[0].load()
    if ":" in name:
        try:
            return load_object(name)
        except ConfigError:
            pass
    expected = f"a simulator model: one of {model_names()} (entry points {MODEL_GROUP}) or 'package.module:build'"
    raise ConfigError(where, "sim.model", expected, name)


def model_options(cls: type[T], robot_cfg: RobotConfig, options: dict[str, Any]) -> T:
    """`sim.model_options` as the model's own dataclass (errors name `sim.model_options.<field>`)."""
    return from_dict(cls, options, source=f"robot {robot_cfg.name}", path="sim.model_options")


def camera_mount(robot_cfg: RobotConfig, sim: SimConfig, camera: str, default: str | None) -> CameraMount:
    """Where `sim.cameras` mounts `camera` (its `mount` filled in with the model's `default`); a camera
    with no entry and no default is a ConfigError naming `sim.cameras.<camera>`."""
    from sim_bridge.sim_config import CameraMount

    mount = sim.cameras.get(camera, CameraMount())
    if mount.mount is None:
        if default is None:
            where = f"robot {robot_cfg.name}"
            raise ConfigError(where, f"sim.cameras.{camera}", f"a mount on the {sim.model} model", None)
        mount = CameraMount(default, mount.pos, mount.look_at)
    return mount


def check_mount(robot_cfg: RobotConfig, camera: str, mount: CameraMount, mounts: list[str], *, placed: bool) -> None:
    """A mount the model has, and `pos`/`look_at` only on a model that places its cameras (`placed`)."""
    where = f"robot {robot_cfg.name}"
    if mount.mount not in mounts:
        raise ConfigError(where, f"sim.cameras.{camera}.mount", f"one of {mounts}", mount.mount)
    for key in ("pos", "look_at"):
        if not placed and getattr(mount, key) is not None:
            expected = "no pos or look_at (the mount fixes the camera)"
            raise ConfigError(where, f"sim.cameras.{camera}.{key}", expected, getattr(mount, key))


def fovy_deg(fy: float, height: int) -> float:
    """MuJoCo's vertical field of view for a pinhole of focal length `fy` pixels."""
    return math.degrees(2.0 * math.atan(height / (2.0 * fy)))


def mjcf_prologue(model: str, width: int, height: int) -> str:
    """The MJCF every model starts with, up to its first body: no contacts, an offscreen buffer of the
    cameras' size, no shadows (llvmpipe renders on CPU-only hosts), one light; `<worldbody>` left open."""
    return f"""<mujoco model="{model}">
  <compiler angle="degree" autolimits="true"/>
  <option integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.72 0.72 0.75 1"/>
  </default>
  <worldbody>
    <light name="top" directional="true" pos="0 0 2" dir="0.2 0.1 -1" castshadow="false"
           diffuse="0.5 0.5 0.5" specular="0 0 0"/>"""
