"""The third robot, a pan-tilt head (docs/adding-a-robot.md): found by name, moved by its CAN card, and
learning to fixate in an embedded `confsm run`."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from confsm.config import load_experiment
from confsm.envs.vision import MarkerConfig, detect_marker
from confsm.run.store import SampleStore
from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl
from drivers.config import ConfigError
from drivers.robot import load_robot
from drivers.zenoh_session import ZenohConfig, open_session
from sim_bridge import models
from sim_bridge.daemon import SimBridge
from sim_bridge.models import pantilt
from sim_bridge.world import World

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "configs/robots/pantilt.yaml"
EXPERIMENT = ROOT / "configs/experiments/pantilt_fixation.yaml"
WAIT = 240.0  # generous bound on a run (2 busy cores)
HOST_TIMEOUTS = {"reply_timeout": 5.0, "stale_after": 5.0}  # a starved simulator process, not a fault


def marker(world: World) -> tuple[float, float]:
    det = detect_marker(world.render("eye"), MarkerConfig())
    assert det is not None, "the camera does not see the target"
    return det.x, det.y


def settle(world: World, pan: float, tilt: float, ms: int = 1500) -> None:
    world.joints["pan"].set_desired_position(pan)
    world.joints["tilt"].set_desired_position(tilt)
    world.step_ms(ms)


def test_the_model_is_found_by_name_through_the_entry_point():
    assert {"james", "icub", "pantilt"} <= set(models.model_names())
    assert models.find_model("pantilt", "here") is pantilt.build
    with World(load_robot(ROBOT)) as w:
        assert set(w.joints) == {"pan", "tilt"}
        assert w.joints["pan"].read_position() == pytest.approx(15.0, abs=1e-6)  # home
        assert w.joints["tilt"].read_position() == pytest.approx(-10.0, abs=1e-6)


def test_a_registered_or_dotted_model_loads_and_an_unknown_one_lists_the_known(monkeypatch):
    built = []

    def build(robot_cfg, sim):
        built.append(robot_cfg.name)
        return pantilt.build(robot_cfg, sim)

    monkeypatch.setattr(models, "_registered", {})
    models.register("my_head", build)
    with World(load_robot(ROBOT, ["sim.model=my_head"])):
        assert built == ["pantilt"]
    with World(load_robot(ROBOT, ["sim.model=sim_bridge.models.pantilt:build"])) as w:
        assert w.model.nu == 2
    with pytest.raises(ConfigError) as e:
        World(load_robot(ROBOT, ["sim.model=pan_tilt"]))
    assert e.value.field == "sim.model" and "pantilt" in str(e.value) and "my_head" in str(e.value)


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("sim.model_options.sway=-1", "sim.model_options"),
        ("sim.model_options.colour=red", "sim.model_options"),
        ("sim.cameras.eye.mount=base", "sim.cameras.eye.mount"),
        ("sim.cameras.eye.look_at=[1,0,0]", "sim.cameras.eye.look_at"),
        ("sim.cameras.nose.mount=head", "sim.cameras.nose"),
    ],
)
def test_bad_model_options_and_mounts_name_the_field(override, field):
    with pytest.raises(ConfigError) as e:
        World(load_robot(ROBOT, [override]))
    assert e.value.field.startswith(field), e.value


def test_pan_and_tilt_turn_the_view_and_centre_the_target():
    with World(load_robot(ROBOT)) as w:
        settle(w, 0.0, 0.0)
        x0, y0 = marker(w)
        assert (x0, y0) == pytest.approx((159.5, 119.5), abs=1.0)  # the target is straight ahead
        settle(w, 20.0, 0.0)  # look left: the scene moves right
        assert marker(w)[0] > x0 + 50
        settle(w, 0.0, 15.0)  # look up: the scene moves down
        assert marker(w)[1] > y0 + 40


def test_a_swaying_target_moves_while_the_head_is_still():
    with World(load_robot(ROBOT, ["sim.model_options.sway=0.2", "sim.model_options.sway_period=2.0"])) as w:
        settle(w, 0.0, 0.0, ms=10)
        ys = []
        for _ in range(40):  # two swings, every 0.1 s
            w.step_ms(100)
            ys.append(w.marker_position()[1])
        assert max(ys) == pytest.approx(0.2, abs=0.02) and min(ys) == pytest.approx(-0.2, abs=0.02)
        assert w.joints["pan"].read_position() == pytest.approx(0.0, abs=0.1)


def test_its_card_moves_the_head_over_a_python_can_virtual_bus():
    """One board, two channels: MotionControl on a python-can virtual bus drives the simulated head."""
    channel = f"pantilt-{uuid.uuid4().hex[:12]}"
    cfg = load_robot(ROBOT, [f"can.bus.channel={channel}", "sim.realtime_factor=2.0"])
    session = open_session(ZenohConfig())
    bus = make_bus({"interface": "virtual", "channel": channel})
    try:
        joints = cfg.can.parts["head"].joints
        assert {j.board for j in joints} == {1} and sorted(j.channel for j in joints) == [0, 1]
        with SimBridge(cfg, session=session) as bridge, MotionControl("head", joints, bus, **HOST_TIMEOUTS) as mc:
            mc.set_control_mode("position")
            mc.position_move([-20.0, 12.0])
            mc.wait_motion_done(30.0)
            world = [bridge.world.joints[n].read_position() for n in ("pan", "tilt")]
            np.testing.assert_allclose(world, [-20.0, 12.0], atol=1.0)  # the card's tolerance
            np.testing.assert_allclose(mc.encoders()[0], world, atol=1.0)
        assert bridge.error is None
    finally:
        bus.shutdown()
        session.close()


def test_the_experiment_takes_its_state_range_and_goal_from_the_camera():
    task = load_experiment(EXPERIMENT).tasks["fixation"]
    assert (task.state_low, task.state_high) == ([0.0, 0.0], [320.0, 240.0])
    assert task.exploration.goal_state == [159.5, 119.5]
    wide = ["robot_overrides=[cameras.eye.width=640,cameras.eye.height=480,cameras.eye.cx=300.0]"]
    task = load_experiment(EXPERIMENT, wide).tasks["fixation"]
    assert task.state_high == [640.0, 480.0] and task.exploration.goal_state == [300.0, 239.5]
    explicit = load_experiment(EXPERIMENT, ["tasks.fixation.state_high=[300.0,200.0]"]).tasks["fixation"]
    assert explicit.state_high == [300.0, 200.0]  # given values are kept
    with pytest.raises(ConfigError) as e:
        load_experiment(EXPERIMENT, ["tasks.fixation.state.cameras=[nose]"])
    assert e.value.field == "tasks.fixation.state.cameras"


@pytest.mark.slow
def test_an_embedded_run_learns_to_fixate(tmp_path):
    """Four short epochs: in the last one the target sits within a few pixels of the image centre."""
    out = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    args = [sys.executable, "-m", "confsm.cli", "run", str(EXPERIMENT), "--out", str(out)]
    proc = subprocess.run(
        [*args, "--set=epochs=4", "--set=iterations=1000"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=WAIT,
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    with SampleStore(out / "samples.sqlite") as store:
        recs = store.records("fixation")
    assert [r.epoch for r in recs] == [e for e in (1, 2, 3, 4) for _ in range(30)]
    centre = np.array([159.5, 119.5])
    off = {e: np.median([np.linalg.norm(np.asarray(r.s_next) - centre) for r in recs if r.epoch == e]) for e in (1, 4)}
    assert off[1] > 40.0, off  # babbling: the target anywhere in the image
    assert off[4] < 5.0, off  # learned: fixated
