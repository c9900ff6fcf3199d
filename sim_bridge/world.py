"""The simulated world: MuJoCo physics in robot time, each configured joint as a card backend, eye cameras.

The world knows nothing of CAN or Zenoh: `sim_bridge.daemon` ticks the cards and publishes
what `render` returns. Robot time advances only through `step_ms`, 1 ms at a time (the
cards' control period); physics runs at the model's own dt within that.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from drivers.config import ConfigError
from drivers.robot import RobotConfig
from drivers.teardown import Closing
from sim_bridge.models import HIDDEN_FROM_EYES, MARKER, find_model
from sim_bridge.sim_config import MS, sim_config, whole_ratio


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
        self._substeps = whole_ratio(MS, self.sim.timestep)  # physics steps per ms, or 0
        self._every_ms = whole_ratio(self.sim.timestep, MS)  # ms per physics step when dt >= 1 ms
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
