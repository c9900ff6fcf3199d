"""Hardware-in-the-loop: the sim bridge in another process, reached only through CAN (zenoh transport) and Zenoh.

The test process is the "robot program": `MotionControl` on a `zenoh` python-can bus, camera
subscribers, the marker detector, the robot clock. One in-process test also reads the
world's joint angles directly, to check the encoders against MuJoCo itself.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import mujoco
import numpy as np
import pytest

from confsm.envs.vision import MarkerConfig, detect_marker
from drivers.camera import CameraSubscriber
from drivers.can import protocol as p
from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl
from drivers.clock import Clock
from drivers.lockstep import reached
from drivers.robot import load_robot
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session
from sim_bridge.daemon import SimBridge
from sim_bridge.world import World

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = {name: ROOT / "configs" / "robots" / f"{name}.yaml" for name in ("james", "icub")}
WAIT = 30.0  # generous bound on any wait (2 busy cores)
TOL = 0.5  # deg
# The host driver's reply and staleness bounds, raised from its defaults: on a loaded machine a
# simulator process can be starved for longer than a real board would ever take.
HOST_TIMEOUTS = {"reply_timeout": 5.0, "stale_after": 5.0}


@pytest.fixture(scope="module")
def model_cache(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("models"))


class SimProcess:
    """`python -m sim_bridge.daemon ROBOT.yaml` on a private zenoh CAN channel and a free Zenoh port."""

    def __init__(self, robot: str, cache: str, *overrides: str):
        self.robot = robot
        self.channel = f"sim-hil-{uuid.uuid4().hex[:12]}"
        self.endpoint = free_tcp_endpoint()
        self.can_port = int(free_tcp_endpoint().rsplit(":", 1)[1])
        self.cfg = load_robot(ROBOTS[robot], list(self.overrides(cache, *overrides)))
        self.args = [sys.executable, "-m", "sim_bridge.daemon", str(ROBOTS[robot])]
        for o in self.overrides(cache, *overrides):
            self.args += ["--set", o]
        self.lines: queue.Queue[str] = queue.Queue()
        self.proc: subprocess.Popen | None = None

    def overrides(self, cache: str, *extra: str):
        yield from (
            "can.bus.interface=zenoh",
            f"can.bus.channel={self.channel}",
            f"can.bus.port={self.can_port}",
            f"zenoh.listen=[{self.endpoint}]",
            f"sim.cache_dir={cache}",
            *extra,
        )

    def start(self) -> SimProcess:
        env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            self.args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + 120  # a first iCub build compiles the meshes
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"{self.robot} sim did not get ready") from None
            if line is None:
                raise AssertionError(f"{self.robot} sim exited with {self.proc.wait()} before ready")
            if "ready" in line:
                return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def output(self) -> str:
        out = []
        while not self.lines.empty():
            line = self.lines.get_nowait()
            if line is not None:
                out.append(line)
        return "".join(out)

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Signal the daemon and return its exit code (killed after WAIT s)."""
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(WAIT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"{self.robot} sim ignored signal {sig}") from None


@contextmanager
def robot_side(robot: str, cache: str, *overrides: str):
    """The daemon plus the test's bus and Zenoh session connected to it."""
    sim = SimProcess(robot, cache, *overrides)
    bus = session = None
    try:
        sim.start()
        bus = make_bus({"interface": "zenoh", "channel": sim.channel, "port": sim.can_port})
        session = open_session(ZenohConfig(connect=[sim.endpoint]))
        yield sim, bus, session
    finally:
        if session is not None:
            session.close()
        if bus is not None:
            bus.shutdown()
        rc = sim.stop()
    assert rc == 0, sim.output()


def settled(mc: MotionControl, joints: list[str], timeout: float = WAIT) -> np.ndarray:
    """Encoders once the move is done and they stopped changing (0.05 deg over 0.2 wall s)."""
    mc.wait_motion_done(timeout, joints=joints)
    deadline = time.monotonic() + timeout
    prev = mc.encoders(joints)[0]
    while True:
        time.sleep(0.2)
        cur = mc.encoders(joints)[0]
        if np.max(np.abs(cur - prev)) < 0.05:
            return cur
        assert time.monotonic() < deadline, f"{joints} still moving: {prev} -> {cur}"
        prev = cur


def marker_after(cam: CameraSubscriber, clock: Clock, marker: MarkerConfig):
    """The marker in the first frame captured after now (robot clock)."""
    det = detect_marker(cam.frame_after(clock.now(), WAIT).image, marker)
    assert det is not None, f"{cam.name} does not see the marker"
    return det


# ---------------------------------------------------------------------------------------------- James


@pytest.fixture(scope="module")
def james(model_cache):
    with robot_side("james", model_cache, "sim.realtime_factor=2.0") as (sim, bus, session):
        arm = sim.cfg.can.parts["right_arm"].joints
        mc = MotionControl("right_arm", arm, bus, **HOST_TIMEOUTS)
        with mc, CameraSubscriber(session, "james", "eye") as eye:
            mc.set_control_mode("position")
            yield sim, bus, session, mc, eye


@pytest.mark.slow
def test_motion_control_moves_a_simulated_joint(james):
    sim, bus, session, mc, eye = james
    joints = ["r_shoulder_pitch", "r_shoulder_yaw"]
    for target in ([-40.0, 20.0], [-25.0, -10.0]):
        sent = mc.position_move(target, joints)
        np.testing.assert_allclose(sent, target)
        np.testing.assert_allclose(settled(mc, joints), target, atol=TOL)
    # The held joints (board 2) stayed at rest.
    np.testing.assert_allclose(mc.encoders(["r_shoulder_roll", "r_elbow"])[0], [20.0, 60.0], atol=TOL)


@pytest.mark.slow
def test_targets_beyond_the_limits_stop_at_the_limits(james):
    sim, bus, session, mc, eye = james
    pitch = sim.cfg.can.joint("r_shoulder_pitch")
    yaw = sim.cfg.can.joint("r_shoulder_yaw")
    mc.position_move([-30.0, 0.0], ["r_shoulder_pitch", "r_shoulder_yaw"])
    settled(mc, ["r_shoulder_pitch", "r_shoulder_yaw"])
    # The host driver clamps...
    assert mc.position_move([pitch.min - 20.0], ["r_shoulder_pitch"])[0] == pitch.min
    # ...and so does the card, for a raw POSITION_MOVE far past the limit.
    ticks = round((yaw.max + 30.0) * yaw.ticks_per_deg)
    speed = round(yaw.ref_speed * abs(yaw.ticks_per_deg) / 10)
    bus.send(p.encode_request(yaw.board, p.Cmd.POSITION_MOVE, yaw.channel, target=ticks, speed=speed))
    deadline = time.monotonic() + WAIT
    while mc.encoders(["r_shoulder_yaw"])[0][0] < 1.0:  # the raw move has started
        assert time.monotonic() < deadline, "the card ignored the POSITION_MOVE"
        time.sleep(0.01)
    np.testing.assert_allclose(settled(mc, ["r_shoulder_pitch", "r_shoulder_yaw"]), [pitch.min, yaw.max], atol=TOL)


@pytest.mark.slow
def test_marker_moves_the_expected_way_when_the_shoulder_moves(james):
    sim, bus, session, mc, eye = james
    joints = ["r_shoulder_pitch", "r_shoulder_yaw"]
    marker = MarkerConfig()
    with Clock(session, "james") as clock:
        mc.position_move([-30.0, 0.0], joints)
        settled(mc, joints)
        rest = marker_after(eye, clock, marker)
        mc.position_move([-45.0, 0.0], joints)  # raise the arm forward
        settled(mc, joints)
        raised = marker_after(eye, clock, marker)
        assert raised.y < rest.y - 20, (rest, raised)  # up in the image
        mc.position_move([-45.0, 30.0], joints)  # upper-arm roll inward
        settled(mc, joints)
        inward = marker_after(eye, clock, marker)
        assert inward.x < raised.x - 20, (raised, inward)  # toward the body: left in the image


def test_the_sim_declares_liveliness_and_publishes_its_clock(james):
    sim, bus, session, mc, eye = james
    replies = list(session.liveliness().get("james/alive/sim", timeout=WAIT))
    assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["james/alive/sim"]
    with Clock(session, "james") as clock:
        t0 = clock.now()
        clock.sleep_until(t0 + 0.2, timeout=WAIT)
        # Robot time is absolute (~1.8e9 s): t0 + 0.2 carries a rounding error, hence the clock's tolerance.
        assert reached(clock.now(), t0 + 0.2)


@pytest.mark.slow
def test_the_daemon_exits_cleanly_on_sigint(model_cache):
    sim = SimProcess("james", model_cache, "sim.realtime_factor=1.0").start()
    assert sim.stop(signal.SIGINT) == 0, sim.output()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("override", "says"),
    [("sim.realtime_factor=fast", "sim.realtime_factor"), ("can.bus.interface=no_such_bus", "no_such_bus")],
)
def test_a_bad_config_fails_at_start_and_says_why(override, says, model_cache):
    args = [sys.executable, "-m", "sim_bridge.daemon", str(ROBOTS["james"]), "--set", override]
    out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=WAIT)
    assert out.returncode == 2 and says in out.stderr, out.stderr


# ---------------------------------------------------------------------------------------------- in process


def test_encoders_match_the_world_joint_angles(model_cache):
    """The sim bridge in this process on a virtual bus: broadcast encoders vs MuJoCo's own joint angles."""
    channel = f"sim-{uuid.uuid4().hex[:12]}"
    cfg = load_robot(
        ROBOTS["james"],
        [f"can.bus.channel={channel}", "can.bus.interface=virtual", "sim.realtime_factor=2.0",
         f"sim.cache_dir={model_cache}"],
    )  # fmt: skip
    session = open_session(ZenohConfig())
    bus = make_bus({"interface": "virtual", "channel": channel})
    try:
        joints = cfg.can.parts["right_arm"].joints
        names = [j.name for j in joints]
        with SimBridge(cfg, session=session) as bridge, MotionControl("right_arm", joints, bus, **HOST_TIMEOUTS) as mc:
            mc.set_control_mode("position")
            mc.position_move([-50.0, 35.0, 30.0, 80.0])
            pos = settled(mc, names)
            world = np.array([bridge.world.joints[n].read_position() for n in names])
            # Encoders are whole ticks: within half a tick (and TOL) of the simulated angle.
            np.testing.assert_allclose(pos, world, atol=min(TOL, 0.5 / 11.375 + 1e-6))
            np.testing.assert_allclose(world, [-50.0, 35.0, 30.0, 80.0], atol=TOL)
        assert bridge.error is None
    finally:
        bus.shutdown()
        session.close()


# ---------------------------------------------------------------------------------------------- iCub


def eye_geometry(cfg, tilt: float, marker: np.ndarray | None = None) -> tuple[float, float]:
    """(vergence, hand distance) that fixate the hand at head home and eye tilt `tilt`, from the model's kinematics."""
    with World(cfg) as w:
        w.data.joint("eyes_tilt").qpos[0] = math.radians(tilt)
        mujoco.mj_kinematics(w.model, w.data)
        hand = w.marker_position() if marker is None else marker
        rot = w.data.body("eyes_tilt_link").xmat.reshape(3, 3)  # columns: back, right, up (root axes at zero)
        az = {}
        for side in "lr":
            v = rot.T @ (hand - w.data.body(f"{side}_eye").xpos)
            az[side] = math.degrees(math.atan2(v[1], -v[0]))  # pan > 0 looks right
        centre = (w.data.body("l_eye").xpos + w.data.body("r_eye").xpos) / 2
        return az["l"] - az["r"], float(np.linalg.norm(hand - centre))


@pytest.mark.slow
def test_icub_eyes_verge_on_the_hand(model_cache):
    """Closed loop on the image error through MotionControl on the head: both views centre the marker."""
    with robot_side("icub", model_cache, "sim.realtime_factor=1.0") as (sim, bus, session):
        head = sim.cfg.can.parts["head"].joints
        eyes = ["eyes_version", "eyes_tilt", "eyes_vergence"]
        marker = MarkerConfig()
        cams = {c: CameraSubscriber(session, "icub", c) for c in ("left", "right")}
        try:
            with MotionControl("head", head, bus, **HOST_TIMEOUTS) as mc, Clock(session, "icub") as clock:
                mc.set_control_mode("position", eyes)
                cam = sim.cfg.cameras["left"]
                cx, cy = cam.principal_point
                for _ in range(8):
                    q = settled(mc, eyes)
                    det = {c: marker_after(s, clock, marker) for c, s in cams.items()}
                    err = {c: (d.x - cx, d.y - cy) for c, d in det.items()}
                    if max(abs(e) for xy in err.values() for e in xy) < 2.0:
                        break
                    # Each eye's pan error (> 0: the hand is to its right), and the common tilt error.
                    d_l, d_r = (math.degrees(math.atan(err[c][0] / cam.fx)) for c in ("left", "right"))
                    d_t = -math.degrees(math.atan((err["left"][1] + err["right"][1]) / 2 / cam.fy))
                    mc.position_move([q[0] + (d_l + d_r) / 2, q[1] + d_t, q[2] + d_l - d_r], eyes)
                else:
                    raise AssertionError(f"no fixation after 8 corrections: errors {err}")
                version, tilt, vergence = q
        finally:
            for s in cams.values():
                s.close()
        expected, distance = eye_geometry(sim.cfg, tilt)
        assert vergence == pytest.approx(expected, abs=1.0)
        # The same, from the hand's distance alone (eyes 68 mm apart, hand roughly straight ahead).
        assert vergence == pytest.approx(math.degrees(2 * math.atan(0.034 / distance)), abs=2.0)
        assert vergence > 2.0 and version > 2.0 and tilt < -5.0  # the hand is near, to the right, below
