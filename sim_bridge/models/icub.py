"""iCub upper body built at run time from the official URDF of the `icub-models` package, plus eyes.

Recipe (`notes/mujoco-icub.md`): the URDF of `sim.model_options.robot` (default iCubGazeboV2_5) loses
its legs and its frame-only leaf links, gets a `<mujoco><compiler .../>` element so MuJoCo's
URDF importer finds the meshes, and is compiled once; the saved MJCF is then edited:
- collision copies of the meshes dropped, no contacts, every body gravity compensated;
- eyes added from the iCub eye kinematics (icub-main iKinFwd, iCubEye v2): a common `eyes_tilt`
  hinge and per-eye pan hinges `l_eye_pan`, `r_eye_pan`, 68 mm baseline, eyes 0.347 m above
  the root and 0.056 m in front of the neck axis;
- position actuators (named after the joints) on torso, neck, arms and eyes; the eyes are
  driven as on the real robot through `eyes_tilt` and two fixed tendons
  `eyes_version` = (l + r) / 2 and `eyes_vergence` = l - r (pan > 0 turns an eye to the
  robot's right, so vergence > 0 converges, tilt > 0 looks up);
- the robot config's cameras in the eyes, looking forward (image up = head up) with the configured
  intrinsics: `sim.cameras.<name>.mount` is `l_eye` or `r_eye` (cameras named `left` and `right`
  default to those), the head shell in geom group `HIDDEN_FROM_EYES` (it has no eye holes);
- a green marker sphere on the right palm (`r_hand_dh_frame`), a table and a wall, lights without shadows.

Meshes are read from the installed package at build time and inlined, the large ones simplified
(vertex clustering, 5 mm: the eye renders cost half as much on a CPU renderer). The compiled
model is cached (`~/.cache/confsm/models/icub-<key>.mjb`, key = icub-models and MuJoCo
versions, this file's text and the build inputs); no mesh is committed.
iCub root frame: x backward, y right, z up; the robot faces -x.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import icub_models
import mujoco
import numpy as np

from sim_bridge.models import HIDDEN_FROM_EYES, MARKER, camera_mount, check_mount, fovy_deg, model_options

if TYPE_CHECKING:
    from drivers.robot import RobotConfig
    from sim_bridge.sim_config import SimConfig

DEFAULT_MOUNTS = {"left": "l_eye", "right": "r_eye"}  # camera name -> eye, where sim.cameras says nothing
MOUNTS = ["l_eye", "r_eye"]
EYE_CENTRE = np.array([-0.0108 - 0.056, 0.0, 0.347])  # root frame, zero pose: 56 mm in front of the neck yaw axis
EYE_BASELINE = 0.068
EYE_RANGES = {"eyes_tilt": (-35.0, 15.0), "l_eye_pan": (-50.0, 50.0), "r_eye_pan": (-50.0, 50.0)}
# Position-actuator gains per joint-name prefix (N m / rad, N m s / rad): stiff torso, arms as in
# the notes (a 50 deg step settles to < 0.5 deg in 0.5 s), light eyes with armature.
GAINS = {"torso": (300.0, 30.0), "neck": (30.0, 2.0), "eyes": (2.0, 0.08), "l_": (30.0, 2.0), "r_": (30.0, 2.0)}
EYE_ARMATURE = 2e-3
# Meshes with more triangles than this are simplified to vertex clusters of MESH_CELL (m).
MESH_SIMPLIFY_ABOVE, MESH_CELL = 3000, 0.005
MARKER_OFFSET = (0.0, 0.0, 0.012)  # in r_hand_dh_frame: on the palm (its normal is +z)


@dataclass
class Options:
    """`sim.model_options` of the iCub."""

    robot: str = "iCubGazeboV2_5"  # the icub-models robot the model is built from


def _mounts(robot_cfg: RobotConfig, sim: SimConfig) -> dict[str, str]:
    """{camera: the eye it sits in}."""
    out = {}
    for name in robot_cfg.cameras:
        mount = camera_mount(robot_cfg, sim, name, DEFAULT_MOUNTS.get(name))
        check_mount(robot_cfg, name, mount, MOUNTS, placed=False)
        out[name] = mount.mount
    return out


def _cache_key(robot_cfg: RobotConfig, sim: SimConfig) -> str:
    inputs = {
        "icub_models": metadata.version("icub-models"),
        "mujoco": mujoco.__version__,
        "builder": hashlib.sha256(Path(__file__).read_bytes()).hexdigest(),
        "model": model_options(Options, robot_cfg, sim.model_options).robot,
        "cameras": {n: (c.width, c.height, c.fy) for n, c in sorted(robot_cfg.cameras.items())},
        "mounts": _mounts(robot_cfg, sim),
        "marker": (sim.marker.radius, tuple(sim.marker.rgba)),
    }
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def build(robot_cfg: RobotConfig, sim: SimConfig) -> mujoco.MjModel:
    """The iCub model for this robot config, from the cache or built (about a second) and cached."""
    cache = Path(sim.cache_dir) if sim.cache_dir else Path.home() / ".cache" / "confsm" / "models"
    path = cache / f"icub-{_cache_key(robot_cfg, sim)}.mjb"
    if path.exists():
        return mujoco.MjModel.from_binary_path(str(path))
    model = mujoco.MjModel.from_xml_string(mjcf(robot_cfg, sim))
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache, suffix=".mjb.tmp")
    os.close(fd)
    mujoco.mj_saveModel(model, tmp, None)
    os.replace(tmp, path)  # atomic: concurrent builders never see half a file
    return model


def _upper_body_urdf(name: str) -> tuple[str, Path]:
    """The URDF of `name` without legs and frame-only leaf links, ready for MuJoCo's importer."""
    urdf = Path(icub_models.get_model_file(name))
    meshdir = (urdf.parent / ".." / ".." / "meshes" / "simmechanics").resolve()
    robot = ET.parse(urdf).getroot()
    for g in robot.findall("gazebo"):
        robot.remove(g)
    links = {link.get("name"): link for link in robot.findall("link")}
    joints = {j.find("child").get("link"): j for j in robot.findall("joint")}
    children: dict[str, list[str]] = {}
    for child, j in joints.items():
        children.setdefault(j.find("parent").get("link"), []).append(child)

    def drop(link: str) -> None:
        for c in list(children.get(link, [])):
            drop(c)
        children.pop(link, None)
        robot.remove(links.pop(link))
        if link in joints:
            parent = joints[link].find("parent").get("link")
            children[parent].remove(link)
            robot.remove(joints.pop(link))

    for leg in ("l_hip_1", "r_hip_1"):
        drop(leg)
    keep = {"head", "r_hand_dh_frame", "l_hand_dh_frame", "r_forearm_dh_frame", "l_forearm_dh_frame"}
    leaves = True
    while leaves:  # sensor and skin frames: bodies with nothing to simulate or draw
        leaves = [n for n, e in links.items() if not children.get(n) and e.find("visual") is None and n not in keep]
        for n in leaves:
            drop(n)
    compiler = ET.Element("mujoco")
    ET.SubElement(
        compiler,
        "compiler",
        meshdir=str(meshdir),
        strippath="true",
        discardvisual="false",
        balanceinertia="true",
        fusestatic="false",
    )
    robot.insert(0, compiler)
    return ET.tostring(robot, encoding="unicode"), meshdir


def _fmt(v: Iterable[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def mjcf(robot_cfg: RobotConfig, sim: SimConfig) -> str:
    """The edited MJCF text (self-contained: meshes inline)."""
    mounts = _mounts(robot_cfg, sim)
    urdf, meshdir = _upper_body_urdf(model_options(Options, robot_cfg, sim.model_options).robot)
    imported = mujoco.MjModel.from_xml_string(urdf)
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveLastXML(str(Path(tmp) / "icub.xml"), imported)
        root = ET.parse(Path(tmp) / "icub.xml").getroot()
    data = mujoco.MjData(imported)
    mujoco.mj_forward(imported, data)
    head = data.body("head")
    head_pos, head_rot = head.xpos.copy(), head.xmat.reshape(3, 3).copy()

    root.find("compiler").attrib.pop("meshdir", None)
    for mesh in root.find("asset").iter("mesh"):
        _inline_mesh(mesh, meshdir / mesh.attrib.pop("file"))
    _options(root, robot_cfg)
    bodies = {b.get("name"): b for b in root.iter("body")}
    for body in bodies.values():
        body.set("gravcomp", "1")
        for g in body.findall("geom"):
            if g.get("contype") != "0":  # the importer's collision copy of a visual mesh
                body.remove(g)
            elif body.get("name") == "head":
                g.set("group", str(HIDDEN_FROM_EYES))
    world = root.find("worldbody")
    ET.SubElement(
        world, "light", name="top", directional="true", pos="0 0 2", dir="0.3 0.2 -1", castshadow="false",
        diffuse="0.5 0.5 0.5", specular="0 0 0",
    )  # fmt: skip
    ET.SubElement(world, "geom", name="table", type="box", pos="-0.55 0 -0.2", size="0.35 0.6 0.02",
                  rgba="0.55 0.5 0.45 1", contype="0", conaffinity="0")  # fmt: skip
    ET.SubElement(world, "geom", name="wall", type="box", pos="-1.6 0 0.4", size="0.02 2 1.2",
                  rgba="0.5 0.5 0.55 1", contype="0", conaffinity="0")  # fmt: skip
    _add_eyes(bodies["head"], head_pos, head_rot, robot_cfg, mounts)
    r, g, b, a = sim.marker.rgba
    ET.SubElement(bodies["r_hand_dh_frame"], "geom", name=MARKER, type="sphere", pos=_fmt(MARKER_OFFSET),
                  size=f"{sim.marker.radius}", rgba=f"{r} {g} {b} {a}", contype="0", conaffinity="0",
                  mass="0.001")  # fmt: skip
    tendon = ET.SubElement(root, "tendon")
    for name, coefs in (("eyes_version", (0.5, 0.5)), ("eyes_vergence", (1.0, -1.0))):
        fixed = ET.SubElement(tendon, "fixed", name=name)
        for joint, c in zip(("l_eye_pan", "r_eye_pan"), coefs, strict=True):
            ET.SubElement(fixed, "joint", joint=joint, coef=str(c))
    actuator = ET.SubElement(root, "actuator")
    hinges = [j.get("name") for j in world.iter("joint") if j.get("name") not in ("l_eye_pan", "r_eye_pan")]
    for name in [*hinges, "eyes_version", "eyes_vergence"]:
        kp, kv = next(v for k, v in GAINS.items() if name.startswith(k))
        target = {"tendon": name} if name in ("eyes_version", "eyes_vergence") else {"joint": name}
        ET.SubElement(actuator, "position", name=name, kp=str(kp), kv=str(kv), **target)
    return ET.tostring(root, encoding="unicode")


def _read_stl(path: Path) -> np.ndarray:
    """Triangles (N x 3 x 3, file units) of a binary STL."""
    data = path.read_bytes()
    (n,) = struct.unpack_from("<I", data, 80)
    rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    return np.frombuffer(data, rec, count=n, offset=84)["v"].astype(float)


def _cluster(tri: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering simplification: vertices merged per `cell`-sized cube, collapsed triangles dropped."""
    pts = tri.reshape(-1, 3)
    _, inv = np.unique(np.floor(pts / cell).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    vert = np.zeros((inv.max() + 1, 3))
    np.add.at(vert, inv, pts)
    vert /= np.bincount(inv)[:, None]
    face = inv.reshape(-1, 3)
    face = face[(face[:, 0] != face[:, 1]) & (face[:, 1] != face[:, 2]) & (face[:, 2] != face[:, 0])]
    _, first = np.unique(np.sort(face, axis=1), axis=0, return_index=True)
    used, face = np.unique(face[np.sort(first)], return_inverse=True)
    return vert[used], face.reshape(-1, 3)


def _inline_mesh(mesh: ET.Element, path: Path) -> None:
    """Replace a mesh file by its triangles inline, simplified when it is large (CPU rendering cost scales with
    triangles; at 320x240 a few mm are about a pixel). Placement is unchanged: MuJoCo centres inline and file
    meshes alike."""
    tri = _read_stl(path)
    scale = float(mesh.get("scale", "1").split()[0])
    if len(tri) > MESH_SIMPLIFY_ABOVE:
        vert, face = _cluster(tri, MESH_CELL / scale)
    else:
        vert, face = _cluster(tri, 1e-6 / scale)  # only merges coincident corners
    mesh.attrib.pop("content_type", None)
    mesh.set("vertex", " ".join(f"{x:.5g}" for x in vert.ravel()))
    mesh.set("face", " ".join(map(str, face.ravel())))


def _options(root: ET.Element, robot_cfg: RobotConfig) -> None:
    for old in root.findall("option") + root.findall("visual"):
        root.remove(old)
    option = ET.SubElement(root, "option", integrator="implicitfast")
    ET.SubElement(option, "flag", contact="disable")
    visual = ET.SubElement(root, "visual")
    width = max([640, *(c.width for c in robot_cfg.cameras.values())])
    height = max([480, *(c.height for c in robot_cfg.cameras.values())])
    ET.SubElement(visual, "global", offwidth=str(width), offheight=str(height))
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.4 0.4 0.4", specular="0 0 0")
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0")  # llvmpipe: no shadows, no MSAA


def _add_eyes(
    head: ET.Element, head_pos: np.ndarray, head_rot: np.ndarray, robot_cfg: RobotConfig, mounts: dict[str, str]
) -> None:
    """Eyes in the head body; their frames are aligned with the root frame at the zero pose."""
    local = head_rot.T @ (EYE_CENTRE - head_pos)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, head_rot.T.flatten())
    rad = {n: (math.radians(lo), math.radians(hi)) for n, (lo, hi) in EYE_RANGES.items()}
    tilt = ET.SubElement(head, "body", name="eyes_tilt_link", pos=_fmt(local), quat=_fmt(quat), gravcomp="1")
    # Tilt about the robot's right axis (+y): positive turns the gaze (-x) up (+z).
    ET.SubElement(tilt, "joint", name="eyes_tilt", axis="0 1 0", range=_fmt(rad["eyes_tilt"]),
                  armature=str(EYE_ARMATURE), damping="0.01")  # fmt: skip
    ET.SubElement(tilt, "geom", type="box", size="0.005 0.03 0.005", mass="0.02", rgba="0.2 0.2 0.2 1",
                  group=str(HIDDEN_FROM_EYES), contype="0", conaffinity="0")  # fmt: skip
    for side, sign in (("l", -1.0), ("r", 1.0)):
        eye = ET.SubElement(tilt, "body", name=f"{side}_eye", pos=_fmt((0.0, sign * EYE_BASELINE / 2, 0.0)),
                            gravcomp="1")  # fmt: skip
        # Pan about down (-z): positive turns the gaze (-x) to the robot's right (+y).
        ET.SubElement(eye, "joint", name=f"{side}_eye_pan", axis="0 0 -1", range=_fmt(rad[f"{side}_eye_pan"]),
                      armature=str(EYE_ARMATURE), damping="0.01")  # fmt: skip
        ET.SubElement(eye, "geom", type="sphere", size="0.012", mass="0.01", rgba="0.95 0.95 0.95 1",
                      group=str(HIDDEN_FROM_EYES), contype="0", conaffinity="0")  # fmt: skip
        for cam_name in [c for c, e in mounts.items() if e == f"{side}_eye"]:
            cam = robot_cfg.cameras[cam_name]
            # Image right = robot right (+y), image up = +z, so the camera looks along -x.
            ET.SubElement(eye, "camera", name=cam_name, pos="0 0 0", xyaxes="0 1 0 0 0 1",
                          fovy=f"{fovy_deg(cam.fy, cam.height):.6f}")  # fmt: skip
