"""A real robot is a config change: `confsm robot` (wall clock, liveliness, an OpenCV camera) plus control
cards on a bus, and `confsm learn` runs the James experiment against it with only a robot YAML changed.

The "hardware" is emulated: the cards are `python -m drivers.can.card_server` on a zenoh CAN channel (as a
real robot's boards would be on can0) and the camera is a video file written here with cv2.VideoWriter,
showing a green marker disc moving along a line; the learner's states must come from that video.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import yaml

from drivers.camera import CameraSubscriber
from drivers.camera_config import CameraConfig
from drivers.clock import Clock
from drivers.liveliness import LivelinessWatcher
from drivers.real import RealRobot, is_file_source, to_rgb
from drivers.robot import RobotConfig, load_robot
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from tests.transport_rigs import ROOT, free_zenoh_channel, readline, stop_process

JAMES = ROOT / "configs/experiments/james_active.yaml"
WAIT = 240.0  # generous: the CI machine has two busy cores
W, H, ROW = 320, 240, 120  # the disc moves along image row ROW
X0, X1 = 60, 260
SMALL = [
    "--set=epochs=1",
    "--set=steps_per_epoch=4",
    "--set=iterations=50",
    "--set=tasks.reach.evaluation.targets=1",
    "--set=tasks.reach.evaluation.steps=1",
    "--set=tasks.reach.evaluation.prediction_samples=5",
]


def write_marker_video(path, frames: int = 60, fps: float = 30.0) -> None:
    """An MJPG AVI of a green disc (the simulator's marker colour) sweeping along row ROW and back."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert out.isOpened(), "OpenCV cannot write MJPG/AVI here"
    for i in range(frames):
        img = np.full((H, W, 3), 60, np.uint8)
        x = X0 + (X1 - X0) * (0.5 - 0.5 * np.cos(2 * np.pi * i / frames))
        cv2.circle(img, (round(x), ROW), 8, (25, 204, 25), -1)  # BGR: green
        out.write(img)
    out.release()


def hardware_robot(tmp_path, video) -> tuple:
    """A James robot YAML as for real hardware, on a private CAN channel, Zenoh endpoint and video camera."""
    cfg = yaml.safe_load((ROOT / "configs/robots/james_hardware.yaml").read_text())
    endpoint = free_tcp_endpoint()
    cfg["can"]["bus"] = {"interface": "zenoh", "channel": free_zenoh_channel("real")}
    cfg["cameras"]["eye"]["source"] = str(video)
    cfg["zenoh"] = {"listen": [endpoint]}
    path = tmp_path / "james_test_hardware.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path, endpoint


def start(args: list[str], what: str, ready: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = readline(proc, timeout=max(0.1, deadline - time.monotonic()))
        if ready in line:
            return proc
        if not line and proc.poll() is not None:
            break
    stop_process(proc)
    pytest.fail(f"{what} did not get ready")


def test_to_rgb_converts_bgr_and_resizes():
    cfg = CameraConfig(width=4, height=2)
    bgr = np.zeros((4, 8, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV's order
    rgb = to_rgb(bgr, cfg)
    assert rgb.shape == (2, 4, 3) and (rgb[..., 2] == 255).all() and (rgb[..., 0] == 0).all()
    assert not is_file_source(0) and not is_file_source("/dev/video0")


def test_real_robot_publishes_wall_clock_liveliness_and_video_frames(tmp_path):
    video = tmp_path / "marker.avi"
    write_marker_video(video)
    cam = CameraConfig(width=W, height=H, source=str(video))
    robot = RobotConfig(name=f"real{time.monotonic_ns() % 10**8}", cameras={"eye": cam})
    session = open_session(ZenohConfig())
    watcher = LivelinessWatcher(session, robot.name)
    try:
        with RealRobot(robot, session=session):
            watcher.wait("robot", timeout=10)
            with Clock(session, robot.name) as clock, CameraSubscriber(session, robot.name, "eye") as sub:
                t = clock.now()
                assert not clock.lockstep and abs(t - time.time()) < 1.0
                frame = sub.frame_after(t, timeout=10)
                assert frame.stamp > t and (frame.width, frame.height) == (W, H)
                green = (frame.image[..., 1] > 150) & (frame.image[..., 0] < 100)
                ys = np.nonzero(green)[0]
                assert ys.size > 50 and abs(ys.mean() - ROW) < 2
        watcher.wait("robot", alive=False, timeout=10)
    finally:
        watcher.close()
        session.close()


def test_a_camera_source_that_does_not_open_fails_at_start(tmp_path):
    cam = CameraConfig(source=str(tmp_path / "missing.avi"))
    session = open_session(ZenohConfig())
    try:
        with pytest.raises(RuntimeError, match="could not open"):
            RealRobot(RobotConfig(name="nocam", cameras={"eye": cam}), session=session).start()
    finally:
        session.close()


@pytest.mark.slow
def test_confsm_learn_runs_james_against_a_real_robot_side_with_only_a_robot_yaml(tmp_path):
    video = tmp_path / "marker.avi"
    write_marker_video(video)
    robot_yaml, _ = hardware_robot(tmp_path, video)
    assert load_robot(robot_yaml).driver == "drivers.real:RealRobot"
    cards = start(["-m", "drivers.can.card_server", str(robot_yaml)], "card server", "ready")
    side = None
    try:
        side = start(["-m", "confsm.cli", "robot", str(robot_yaml)], "confsm robot", "confsm robot: james up")
        out = tmp_path / "run"
        learn = subprocess.run(
            [sys.executable, "-m", "confsm.cli", "learn", str(JAMES), "--out", str(out)]
            + [f"--set=robot={robot_yaml}", "--set=robot_overrides=[]", *SMALL],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=WAIT,
        )
        assert learn.returncode == 0, (learn.stdout + learn.stderr)[-3000:]
    finally:
        if side is not None:
            assert stop_process(side) == 130  # SIGINT: a clean stop says so
        stop_process(cards)
    con = sqlite3.connect(out / "samples.sqlite")
    try:
        stored = con.execute("SELECT s, s_next, u FROM samples ORDER BY id").fetchall()
    finally:
        con.close()
    assert len(stored) == 4
    for s, s_next, _ in stored:
        assert s is not None and s_next is not None, "the marker was lost in a step"
    states = np.array([json.loads(x) for s, s_next, _ in stored for x in (s, s_next)])
    assert states.shape[-1] == 2
    assert np.all(np.abs(states[:, 1] - ROW) < 3), states  # the video's row, not the simulator's arm
    assert np.all((states[:, 0] > X0 - 10) & (states[:, 0] < X1 + 10)), states
    assert yaml.safe_load((out / "robot.yaml").read_text())["cameras"]["eye"]["source"] == str(video)
