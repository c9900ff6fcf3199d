"""The simulated world: MuJoCo physics in robot time, each configured joint as a card backend, eye cameras.

The world knows nothing of CAN or Zenoh: `sim_bridge.daemon` ticks the cards and publishes
what `render` returns. Robot time advances only through `step_ms`, 1 ms at a time (the
cards' control period); physics runs at the model's own dt within that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import mujoco
import numpy as np

from drivers.config import ConfigError, from_dict
from drivers.robot import RobotConfig
from drivers.teardown import Closing
from sim_bridge.models import HIDDEN_FROM_EYES, MARKER, find_model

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
        if not (_ratio(MS, self.timestep) or _ratio(self.timestep, MS)):
            raise ValueError("timestep dividing 1 ms (e.g. 0.0005) or a whole number of ms (e.g. 0.002)")
        if self.realtime_factor != "max" and self.realtime_factor <= 0:
            raise ValueError("positive realtime_factor or 'max'")
        if self.clock_period_ms < 1:
            raise ValueError("clock_period_ms >= 1")
        if self.epoch is not None and not (0 <= self.epoch < 1e11):
            raise ValueError("epoch in seconds since 1970 (e.g. 1767225600.0)")


def _ratio(a: float, b: float) -> int:
    """a / b when it is a whole number >= 1, else 0."""
    n = round(a / b)
    return n if n >= 1 and abs(n * b - a) < 1e-9 * a else 0


def sim_config(robot_cfg: RobotConfig) -> SimConfig:
    """Validate the robot config's opaque `sim` mapping (errors name `sim.<field>`)."""
    return from_dict(SimConfig, robot_cfg.sim, source=f"robot {robot_cfg.name}", path="sim")


class MujocoJoint:
    """`JointBackend` on a MuJoCo joint, or on a fixed tendon coupling several (iCub eye version, vergence).

    Degrees in and out; the set point goes to the position actuator of the same name.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, name: str):
        self.name = name
        self._qpos = data.qpos
        self._ctrl = data.ctrl
        self._act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if self._act < 0:
            raise ValueError(f"model has no actuator {name!r}")
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid >= 0:
            self.qpos_adr = np.array([model.jnt_qposadr[jid]])
            self.coef = np.ones(1)
        else:
            tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, name)
            if tid < 0:
                raise ValueError(f"model has no joint or tendon {name!r}")
            wraps = range(model.tendon_adr[tid], model.tendon_adr[tid] + model.tendon_num[tid])
            if any(model.wrap_type[w] != mujoco.mjtWrap.mjWRAP_JOINT for w in wraps):
                raise ValueError(f"tendon {name!r} is not a fixed (joint) tendon")
            self.qpos_adr = np.array([model.jnt_qposadr[model.wrap_objid[w]] for w in wraps])
            self.coef = np.array([model.wrap_prm[w] for w in wraps])
        self._single = int(self.qpos_adr[0]) if len(self.qpos_adr) == 1 else None

    def read_position(self) -> float:
        if self._single is not None:
            return math.degrees(self._qpos[self._single])
        return math.degrees(float(self.coef @ self._qpos[self.qpos_adr]))

    def set_desired_position(self, deg: float) -> None:
        self._ctrl[self._act] = math.radians(deg)

    @property
    def desired_position(self) -> float:
        return math.degrees(self._ctrl[self._act])


class World(Closing):
    """A robot config's MuJoCo model, stepped 1 ms of robot time at a time.

    Joints start at their configured `home` (others at `sim.rest`, else the model's zero
    clamped into range), and their actuators hold there until a card moves them.
    `render` and `close` must be called from one thread (the OpenGL context is bound to it).
    """

    def __init__(self, robot_cfg: RobotConfig):
        self.cfg = robot_cfg
        self.sim = sim_config(robot_cfg)
        _check_cameras(robot_cfg)
        for name in self.sim.cameras:
            if name not in robot_cfg.cameras:
                raise ConfigError(
                    f"robot {robot_cfg.name}", f"sim.cameras.{name}", f"one of {sorted(robot_cfg.cameras)}", name
                )
        self.model = find_model(self.sim.model, f"robot {robot_cfg.name}")(robot_cfg, self.sim)
        self.model.opt.timestep = self.sim.timestep
        self.data = mujoco.MjData(self.model)
        self._substeps = _ratio(MS, self.sim.timestep)  # physics steps per ms, or 0
        self._every_ms = _ratio(self.sim.timestep, MS)  # ms per physics step when dt >= 1 ms
        self._ms = 0
        names = [j.name for part in robot_cfg.can.parts.values() for j in part.joints]
        try:
            self.joints = {n: MujocoJoint(self.model, self.data, n) for n in names}
        except ValueError as e:
            where = f"robot {robot_cfg.name}"
            raise ConfigError(where, "can.parts", f"joints of the {self.sim.model} model", str(e)) from None
        self._initial_pose()
        self._cam_ids = {name: self._camera_id(name) for name in robot_cfg.cameras}
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[HIDDEN_FROM_EYES] = 0
        self._renderers: dict[tuple[int, int], _Renderer] = {}

    def _camera_id(self, name: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            where = f"robot {self.cfg.name}"
            raise ConfigError(where, f"cameras.{name}", f"a camera of the {self.sim.model} model", name)
        return cid

    def _initial_pose(self) -> None:
        m, d = self.model, self.data
        targets = {j.name: j.home for part in self.cfg.can.parts.values() for j in part.joints}
        for name, deg in self.sim.rest.items():
            if name in targets:
                raise ConfigError(f"robot {self.cfg.name}", f"sim.rest.{name}", "a joint no card drives", deg)
            targets[name] = deg
        for jid in range(m.njnt):
            if m.jnt_limited[jid]:
                lo, hi = m.jnt_range[jid]
                d.qpos[m.jnt_qposadr[jid]] = min(max(0.0, lo), hi)
        # Actuated tendons couple several joints: solve the home pose of their joints jointly.
        rows, rhs = [], []
        for name, deg in targets.items():
            if name in self.joints:
                joint = self.joints[name]
            else:
                try:
                    joint = MujocoJoint(m, d, name)
                except ValueError as e:
                    where = f"robot {self.cfg.name}"
                    raise ConfigError(where, f"sim.rest.{name}", "an actuated model joint", str(e)) from None
            row = np.zeros(m.nq)
            row[joint.qpos_adr] = joint.coef
            rows.append(row)
            rhs.append(math.radians(deg))
            joint.set_desired_position(deg)
        if rows:
            a = np.array(rows)
            cols = np.flatnonzero(np.any(a != 0, axis=0))
            sol, *_ = np.linalg.lstsq(a[:, cols], np.array(rhs), rcond=None)
            d.qpos[cols] = sol
        for aid in range(m.nu):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, aid)
            if name not in targets:  # unconfigured actuators hold the starting pose
                d.ctrl[aid] = MujocoJoint(m, d, name).read_position() * math.pi / 180
        mujoco.mj_forward(m, d)

    @property
    def time(self) -> float:
        """Seconds since the world started (exact multiples of 1 ms); robot time is the epoch plus this."""
        return self._ms * MS

    @property
    def ms(self) -> int:
        return self._ms

    def step_ms(self, n: int = 1) -> None:
        """Advance physics by `n` ms of robot time (the same steps as `n` calls of one ms: the controls stay
        as they are, so a caller steps several ms at once only where nobody changes them)."""
        if self._substeps:
            mujoco.mj_step(self.model, self.data, self._substeps * n)
        else:
            steps = (self._ms + n) // self._every_ms - self._ms // self._every_ms
            if steps:
                mujoco.mj_step(self.model, self.data, steps)
        self._ms += n

    def get_state(self) -> dict:
        """Physics as plain values: MuJoCo's full integration state (positions, velocities, controls,
        warm start: what makes the next steps bit-identical) and the world's ms."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, buf, spec)
        return {"ms": self._ms, "physics": buf.tobytes()}

    def check_state(self, state: dict) -> None:
        """ValueError unless `state` is a `get_state` of this model."""
        size = len(state["physics"]) // 8
        if len(state["physics"]) % 8 or size != mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION):
            raise ValueError(f"a physics state of {size} values for a {self.sim.model} model")
        if not isinstance(state["ms"], int) or state["ms"] < 0:
            raise ValueError(f"world ms {state['ms']!r}")

    def set_state(self, state: dict) -> None:
        """Bring back a `get_state` of the same model (ValueError otherwise)."""
        self.check_state(state)
        buf = np.frombuffer(state["physics"], dtype=np.float64)
        mujoco.mj_setState(self.model, self.data, buf, mujoco.mjtState.mjSTATE_INTEGRATION)
        self._ms = state["ms"]

    def render(self, camera: str, out: np.ndarray | None = None) -> np.ndarray:
        """The camera's current view, HxWx3 uint8: into `out` if given (C-contiguous), else a new array."""
        cfg = self.cfg.cameras[camera]
        key = (cfg.width, cfg.height)
        if key not in self._renderers:
            self._renderers[key] = _Renderer(self.model, cfg.width, cfg.height)
        # mj_step leaves body poses at the start of the step: bring them to the current state.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        return self._renderers[key].render(self.data, self._cam_ids[camera], self._scene_option, out)

    def marker_position(self) -> np.ndarray:
        """World position of the hand marker's centre (tests and tools: where the marker really is)."""
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.geom(MARKER).xpos.copy()

    def project(self, camera: str, point: np.ndarray) -> tuple[float, float]:
        """Pixel (x right, y down) where `point` (world frame) appears in `camera` (pinhole of its config)."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        cid = self._cam_ids[camera]
        rot = self.data.cam_xmat[cid].reshape(3, 3)
        p = rot.T @ (np.asarray(point) - self.data.cam_xpos[cid])  # camera looks along -z, y up
        cfg = self.cfg.cameras[camera]
        cx, cy = cfg.principal_point
        return cx + cfg.fx * p[0] / -p[2], cy - cfg.fy * p[1] / -p[2]

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


class _Renderer:
    """One offscreen OpenGL context and scene, reused for every frame of a given size."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        self._r = mujoco.Renderer(model, height=height, width=width)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._aspect = width / height

    def render(
        self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption, out: np.ndarray | None
    ) -> np.ndarray:
        self._cam.fixedcamid = camera_id
        self._r.update_scene(data, self._cam, option)
        cull_outside_view(self._r.scene, self._aspect)
        return self._r.render(out=out)

    def close(self) -> None:
        self._r.close()


def cull_outside_view(scene: mujoco.MjvScene, aspect: float) -> int:
    """Drop from `scene` the geoms whose bounding sphere lies wholly outside the camera's view frustum (they
    become `mjGEOM_NONE`, which `mjr_render` skips); returns how many. Such a geom draws no pixel, so the
    image is the same to the bit, but Mesa's llvmpipe would still transform every vertex: from iCub's eyes
    most of its 60k mesh faces (legs, waist, the other arm) are out of view, and culling them makes a frame
    2-3x cheaper. Only perspective cameras are culled."""
    cam, other = scene.camera[0], scene.camera[1]
    if cam.orthographic or scene.ngeom == 0:
        return 0
    # A mono render looks from the mean of the scene camera's two eye poses (`mjv_averageCamera`).
    eye = (np.asarray(cam.pos, float) + np.asarray(other.pos, float)) / 2
    (f0, f1, f2), (u0, u1, u2) = cam.forward, cam.up
    axes = np.array([[f1 * u2 - f2 * u1, f2 * u0 - f0 * u2, f0 * u1 - f1 * u0], [u0, u1, u2], [f0, f1, f2]])
    near, top, bottom, centre = cam.frustum_near, cam.frustum_top, cam.frustum_bottom, cam.frustum_center
    half = cam.frustum_width or 0.5 * aspect * (top - bottom)
    # Outward unit normals, in camera axes (x right, y up, z along the view), of the four side planes through
    # the eye and of the near plane (at z = near).
    normals = np.array(
        [[near, 0, -(centre + half)], [-near, 0, centre - half], [0, near, -top], [0, -near, bottom], [0, 0, -1]]
    )
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    geoms = scene.geoms[: scene.ngeom]
    radius = np.array([g.modelrbound for g in geoms])
    dist = (np.array([g.pos for g in geoms], float) - eye) @ (normals @ axes).T
    dist[:, 4] += near
    margin = 1.01 * radius + 1e-3  # float32 poses: keep anything near an edge
    outside = (dist > margin[:, None]).any(axis=1) & (radius > 0)  # planes and decor have no bounding sphere
    culled = np.flatnonzero(outside)
    for i in culled:
        geoms[i].type = mujoco.mjtGeom.mjGEOM_NONE
    return len(culled)


def _check_cameras(robot_cfg: RobotConfig) -> None:
    """The simulator renders pinholes with square pixels and a centred principal point."""
    for name, cam in robot_cfg.cameras.items():
        where = f"robot {robot_cfg.name}"
        if abs(cam.fx - cam.fy) > 1e-6 * cam.fy:
            raise ConfigError(where, f"cameras.{name}.fx", f"fx == fy ({cam.fy}) in the simulator", cam.fx)
        centre = ((cam.width - 1) / 2, (cam.height - 1) / 2)
        if any(abs(a - b) > 1e-6 for a, b in zip(cam.principal_point, centre, strict=True)):
            raise ConfigError(where, f"cameras.{name}.cx", f"the image centre {centre} in the simulator", cam.cx)
