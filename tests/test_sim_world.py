"""The MuJoCo world on its own (no bus, no Zenoh): models build, joints track, cameras see the marker."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from confsm.envs.vision import MarkerConfig, detect_marker
from drivers.config import ConfigError
from drivers.robot import load_robot
from sim_bridge.models import HIDDEN_FROM_EYES
from sim_bridge.world import MS, World, cull_outside_view

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = {name: ROOT / "configs" / "robots" / f"{name}.yaml" for name in ("james", "icub", "pantilt")}


@pytest.fixture(scope="module")
def model_cache(tmp_path_factory) -> str:
    """One iCub build per test module, kept out of the user's cache."""
    return str(tmp_path_factory.mktemp("models"))


def make_world(name: str, cache: str, *overrides: str) -> World:
    return World(load_robot(ROBOTS[name], [f"sim.cache_dir={cache}", *overrides]))


def marker_xy(rgb: np.ndarray) -> tuple[float, float] | None:
    """The marker as the learner's detector finds it."""
    det = detect_marker(rgb, MarkerConfig())
    return None if det is None else (det.x, det.y)


def settle(world: World, ms: int) -> None:
    for _ in range(ms):
        world.step_ms()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_model_has_the_configured_joints_and_cameras(name, model_cache):
    with make_world(name, model_cache) as w:
        assert set(w.joints) == {j.name for p in w.cfg.can.parts.values() for j in p.joints}
        for cam, cfg in w.cfg.cameras.items():
            fovy = w.model.cam_fovy[mujoco.mj_name2id(w.model, mujoco.mjtObj.mjOBJ_CAMERA, cam)]
            assert cfg.fy == pytest.approx(cfg.height / 2 / math.tan(math.radians(fovy) / 2), rel=1e-6)
        # Every joint starts at its configured home.
        for part in w.cfg.can.parts.values():
            for j in part.joints:
                assert w.joints[j.name].read_position() == pytest.approx(j.home, abs=1e-6)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_joints_track_set_points(name, model_cache):
    with make_world(name, model_cache) as w:
        rng = np.random.default_rng(4)
        targets = {}
        for part in w.cfg.can.parts.values():
            for j in part.joints:
                targets[j.name] = float(np.clip(j.home + rng.choice([-1, 1]) * rng.uniform(5, 15), j.min, j.max))
                w.joints[j.name].set_desired_position(targets[j.name])
        settle(w, 1500)
        errors = {n: abs(w.joints[n].read_position() - t) for n, t in targets.items()}
        assert max(errors.values()) < 0.5, errors
        assert w.time == pytest.approx(1.5)


def test_eye_version_and_vergence_couple_the_pan_joints(model_cache):
    with make_world("icub", model_cache) as w:
        w.joints["eyes_version"].set_desired_position(10.0)
        w.joints["eyes_vergence"].set_desired_position(6.0)
        settle(w, 1000)
        pan = {s: math.degrees(w.data.joint(f"{s}_eye_pan").qpos[0]) for s in "lr"}
        assert pan["l"] == pytest.approx(13.0, abs=0.5)  # version + vergence / 2
        assert pan["r"] == pytest.approx(7.0, abs=0.5)  # version - vergence / 2
        assert w.joints["eyes_version"].read_position() == pytest.approx((pan["l"] + pan["r"]) / 2, abs=1e-9)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_cameras_see_the_marker_where_it_is(name, model_cache):
    """Detected marker centroid vs the pinhole projection of its centre."""
    with make_world(name, model_cache) as w:
        for cam, cfg in w.cfg.cameras.items():
            rgb = w.render(cam)
            assert rgb.shape == (cfg.height, cfg.width, 3) and rgb.dtype == np.uint8
            seen = marker_xy(rgb)
            assert seen is not None, f"{cam} does not see the marker"
            x, y = w.project(cam, w.marker_position())
            assert math.hypot(seen[0] - x, seen[1] - y) < 3.0, (cam, seen, (x, y))


def test_icub_eyes_do_not_see_the_inside_of_their_head(model_cache):
    """Turned far to the right, the left eye would see the head shell and the other eyeball from inside."""
    with make_world("icub", model_cache) as w:
        w.joints["eyes_version"].set_desired_position(45.0)
        settle(w, 800)
        seen = w.render("left")
        head = [g for g in range(w.model.ngeom) if w.model.geom_group[g] == HIDDEN_FROM_EYES]
        assert head, "no geom is hidden from the eyes"
        w.model.geom_rgba[head, 3] = 0.0  # invisible, whatever the group
        w._scene_option.geomgroup[HIDDEN_FROM_EYES] = 1
        assert np.array_equal(seen, w.render("left"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["icub", "james"])
def test_frustum_culling_leaves_every_frame_bit_identical(name, model_cache):
    """Across random poses of every joint, the culled frame equals MuJoCo's own unculled render to the bit,
    and iCub's eyes do cull geoms (the speed-up is real)."""
    rng = np.random.default_rng(7)
    with make_world(name, model_cache) as w:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        culled = []
        for _ in range(12):
            for joint in w.joints.values():
                joint.set_desired_position(float(rng.uniform(-40, 40)))
            w.step_ms(300)
            for camera, cfg in w.cfg.cameras.items():
                seen = w.render(camera).copy()
                with mujoco.Renderer(w.model, height=cfg.height, width=cfg.width) as plain:
                    cam.fixedcamid = w._cam_ids[camera]
                    plain.update_scene(w.data, cam, w._scene_option)
                    assert np.array_equal(seen, plain.render())
                    culled.append(cull_outside_view(plain.scene, cfg.width / cfg.height))
        if name == "icub":
            assert min(culled) > 0 and np.mean(culled) > 10, culled


def test_james_marker_follows_shoulder_pitch_and_upper_arm_roll(model_cache):
    with make_world("james", model_cache) as w:
        start = marker_xy(w.render("eye"))
        w.joints["r_shoulder_pitch"].set_desired_position(-45.0)  # raise the arm forward
        settle(w, 800)
        raised = marker_xy(w.render("eye"))
        assert raised[1] < start[1] - 20  # up in the image
        w.joints["r_shoulder_yaw"].set_desired_position(30.0)  # forearm swings inward (toward the body)
        settle(w, 800)
        inward = marker_xy(w.render("eye"))
        assert inward[0] < raised[0] - 20  # left in the image: the body is on the camera's left


def test_icub_eyes_turn_the_view(model_cache):
    with make_world("icub", model_cache) as w:
        before = {c: marker_xy(w.render(c)) for c in w.cfg.cameras}
        w.joints["eyes_version"].set_desired_position(8.0)  # look right: the scene moves left
        w.joints["eyes_tilt"].set_desired_position(-8.0)  # look down: the scene moves up
        settle(w, 800)
        for c in w.cfg.cameras:
            after = marker_xy(w.render(c))
            assert after[0] < before[c][0] - 15 and after[1] < before[c][1] - 15, (c, before[c], after)


@pytest.mark.parametrize(("timestep", "physics_steps"), [(0.0005, 20), (0.002, 5)])
def test_physics_step_divides_or_is_a_multiple_of_1ms(timestep, physics_steps, model_cache):
    with make_world("james", model_cache, f"sim.timestep={timestep}") as w:
        settle(w, 10)
        assert w.time == pytest.approx(10 * MS)
        assert w.data.time == pytest.approx(physics_steps * timestep)


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("sim.timestep=0.0007", "sim"),
        ("sim.model=pepper", "sim.model"),
        ("sim.realtime_factor=fast", "sim.realtime_factor"),
        ("sim.rest.r_elbow=10", "sim.rest.r_elbow"),  # a joint its card drives
        ("sim.rest.no_such_joint=1", "sim.rest.no_such_joint"),
        ("cameras.eye.fx=300", "cameras.eye.fx"),
        ("sim.cameras.eye.mount=chest", "sim.cameras.eye.mount"),
        ("sim.cameras.eye.pos=[0.1,0.2]", "sim.cameras.eye"),
        ("sim.cameras.nose.mount=head", "sim.cameras.nose"),
        ("sim.model_options.robot=iCubGazeboV2_5", "sim.model_options"),  # james has none
    ],
)
def test_bad_sim_config_names_the_field(override, field, model_cache):
    with pytest.raises(ConfigError) as e:
        make_world("james", model_cache, override)
    assert e.value.field == field


def test_an_unknown_model_is_named_with_the_known_ones(model_cache):
    with pytest.raises(ConfigError) as e:
        make_world("james", model_cache, "sim.model=pepper")
    assert all(name in str(e.value) for name in ("james", "icub", "pantilt")), e.value


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("sim.cameras.left.mount=nose", "sim.cameras.left.mount"),
        ("sim.cameras.left.pos=[0,0,0]", "sim.cameras.left.pos"),  # an eye camera sits in the eye
        ("sim.cameras.right.look_at=[1,0,0]", "sim.cameras.right.look_at"),  # and looks along the gaze
        ("sim.model_options.robot=7", "sim.model_options.robot"),
    ],
)
def test_bad_icub_mounts_and_options_camerathe_field(override, field, model_cache):
    with pytest.raises(ConfigError) as e:
        make_world("icub", model_cache, override)
    assert e.value.field == field


def test_james_eye_pose_comes_from_the_robot_config(model_cache):
    """`sim.cameras.eye.pos` and `.look_at` place the camera; looking 5 cm further right moves the hand left."""
    with make_world("james", model_cache) as w:
        x0, y0 = marker_xy(w.render("eye"))
    pos, target = np.array([0.04, -0.07, 0.43]), np.array([0.33, -0.255, 0.015])
    aim = [f"sim.cameras.eye.pos={pos.tolist()}", f"sim.cameras.eye.look_at={target.tolist()}"]
    with make_world("james", model_cache, *aim) as w:
        x1, y1 = marker_xy(w.render("eye"))
        cam = w.data.camera("eye")
        np.testing.assert_allclose(cam.xpos, pos, atol=1e-9)
        forward = -cam.xmat.reshape(3, 3)[:, 2]  # a MuJoCo camera looks along its -z
        np.testing.assert_allclose(forward, (target - pos) / np.linalg.norm(target - pos), atol=1e-6)
    assert x1 < x0 - 10, ((x0, y0), (x1, y1))


def test_a_camera_can_be_mounted_on_the_other_eye(model_cache):
    """Camera names are the robot config's: a third camera `cyclops` in the left eye sees what `left` sees."""
    one = ["cameras.cyclops={width: 320, height: 240, fx: 220.0, fy: 220.0}", "sim.cameras.cyclops.mount=l_eye"]
    with make_world("icub", model_cache, *one) as w:
        assert np.array_equal(w.render("cyclops"), w.render("left"))
        assert not np.array_equal(w.render("cyclops"), w.render("right"))


@pytest.mark.slow
def test_icub_model_is_cached_per_build_inputs(tmp_path):
    first = make_world("icub", str(tmp_path))
    first.close()
    files = sorted(tmp_path.glob("icub-*.mjb"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = make_world("icub", str(tmp_path))  # from the cache: the file is not rewritten
    assert again.model.nu == first.model.nu
    again.close()
    assert files[0].stat().st_mtime_ns == stamp
    make_world("icub", str(tmp_path), "sim.marker.radius=0.02").close()
    assert len(list(tmp_path.glob("icub-*.mjb"))) == 2
