"""Record and replay in MCAP (confsm/robot_tools/record.py): a simulated James recorded for a few seconds and read back
with `mcap.reader.make_reader`; a recording replayed into a CameraSubscriber and a python-can bus."""

from __future__ import annotations

import base64
import json
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap")

from mcap.reader import make_reader  # noqa: E402

from confsm.core.steps import StepRecord  # noqa: E402
from confsm.envs.vision import MarkerConfig  # noqa: E402
from confsm.robot_tools.record import McapLog, read_robot_config, record_robot, replay, robot_metadata, write_steps  # noqa: E402
from drivers.camera import CameraSubscriber  # noqa: E402
from drivers.can import protocol as p  # noqa: E402
from drivers.can.bus import make_bus  # noqa: E402
from drivers.robot import load_robot  # noqa: E402
from drivers.zenoh_session import ZenohConfig, open_session  # noqa: E402
from tests.helpers import simulated_james  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs" / "robots" / "james.yaml"


def read_all(path: Path) -> dict[str, list]:
    """topic -> [(schema name, message, decoded JSON)], every message checked against its channel's schema."""
    import jsonschema

    topics: dict[str, list] = {}
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        last = 0
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert message.log_time >= last
            last = message.log_time
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            msg = json.loads(message.data)
            if schema.id not in validators:
                js = json.loads(schema.data)
                validators[schema.id] = jsonschema.validators.validator_for(js)(js)
            validators[schema.id].validate(msg)
            topics.setdefault(channel.topic, []).append((schema.name, message, msg))
    return topics


def official(schema: str, msg: dict):
    """The message as foxglove-sdk's own type of that schema: a field Foxglove does not know fails here."""
    fm = pytest.importorskip("foxglove.messages")

    def ts(d):
        return fm.Timestamp(sec=d["sec"], nsec=d["nsec"])

    if schema == "foxglove.JointStates":
        return fm.JointStates(timestamp=ts(msg["timestamp"]), joints=[fm.JointState(**j) for j in msg["joints"]])
    if schema == "foxglove.CameraCalibration":
        return fm.CameraCalibration(**(msg | {"timestamp": ts(msg["timestamp"])}))
    assert schema == "foxglove.ImageAnnotations"
    circles = [
        fm.CircleAnnotation(
            **c
            | {
                "timestamp": ts(c["timestamp"]),
                "position": fm.Point2(**c["position"]),
                "fill_color": fm.Color(**c["fill_color"]),
                "outline_color": fm.Color(**c["outline_color"]),
            }
        )
        for c in msg["circles"]
    ]
    meta = [fm.KeyValuePair(**kv) for kv in msg["metadata"]]
    return fm.ImageAnnotations(timestamp=ts(msg["timestamp"]), circles=circles, points=[], texts=[], metadata=meta)


@pytest.mark.slow
def test_a_simulated_james_recorded_for_two_seconds_reads_back(tmp_path, tmp_path_factory):
    out = tmp_path / "james.mcap"
    with simulated_james("rec", tmp_path_factory.mktemp("models")) as (bridge, cfg, session, bus):
        counts = record_robot(cfg, out, 2.0, session, bus, MarkerConfig())
    assert bridge.error is None
    topics = read_all(out)
    cam = "/james/cam/eye/image"
    marker, calib = "/james/cam/eye/marker", "/james/cam/eye/calibration"
    for topic in (cam, marker, calib, "/james/clock", "/james/can", "/james/joints"):
        assert topic in topics, f"{topic} missing: {sorted(topics)}"
        assert len(topics[topic]) == counts[topic] > 0
    schema, msg, img = topics[cam][0]
    assert schema == "foxglove.RawImage" and img["encoding"] == "rgb8" and img["frame_id"] == "eye"
    assert len(base64.b64decode(img["data"])) == img["height"] * img["step"] == 240 * 320 * 3
    assert msg.log_time == img["timestamp"]["sec"] * 10**9 + img["timestamp"]["nsec"]
    # one of each per frame (but for the frame whose callback was running as the file closed)
    assert len(topics[cam]) - 1 <= len(topics[marker]) <= len(topics[calib]) <= len(topics[cam])
    found = [m for s, _, m in topics[marker] if s == "foxglove.ImageAnnotations" and m["circles"]]
    assert found, "the green hand is in view"
    circle = found[0]["circles"][0]
    assert 0 < circle["position"]["x"] < 320 and 0 < circle["position"]["y"] < 240 and circle["diameter"] > 2
    assert {"key": "found", "value": "true"} in found[0]["metadata"]
    s, _, k = topics[calib][0]
    assert s == "foxglove.CameraCalibration" and k["K"][0] == 220.0 and (k["width"], k["height"]) == (320, 240)
    s, _, j = topics["/james/joints"][0]
    assert s == "foxglove.JointStates"
    joints = {jt["name"]: jt["position"] for _, _, m in topics["/james/joints"] for jt in m["joints"]}
    assert {"r_shoulder_pitch", "r_shoulder_yaw"} <= set(joints)
    assert joints["r_shoulder_pitch"] == pytest.approx(np.radians(-30.0), abs=0.01)  # at rest, in rad
    for topic in (marker, calib, "/james/joints"):
        schema, _, m = topics[topic][-1]
        official(schema, m)
    assert {m[2]["id"] >> 8 for m in topics["/james/can"]} >= {p.MsgClass.PERIODIC_MC}  # POSITION broadcasts
    # robot time: every stamp is at or after the simulator's epoch
    assert min(m[1].log_time for m in topics["/james/can"]) >= round(bridge.epoch * 1e9) - 10**6
    assert read_robot_config(out).name == "james"


def _step(i: int, t: float) -> StepRecord:
    v = np.array([1.0, 2.0])
    return StepRecord("reach", 1, i, t, v, v, v, v, v, "U" if i % 2 else "S", None, None, False, True,
                      0.1, 0.2, None, 3, True, 0.5, 0.6)  # fmt: skip


def test_a_recording_replays_into_a_camera_subscriber_and_a_can_bus(tmp_path):
    robot = load_robot(JAMES)
    path = tmp_path / "synthetic.mcap"
    t0 = 1_700_000_000.0
    from confsm.robot_tools.record import can_message, frame_message
    from drivers.camera import Frame

    with McapLog(path, robot_metadata(robot)) as out:
        for i in range(5):
            t = t0 + 0.05 * i
            rgb = np.full((24, 32, 3), i, np.uint8)
            schema, m = frame_message("eye", Frame(i + 1, t, 32, 24, "rgb8", rgb))
            out.write("/james/cam/eye/image", schema, t, m, sequence=i + 1)
            out.write(
                "/james/clock", "confsm.Clock", t, {"time": t, "seq": i, "frames": 0, "images": i, "lockstep": False}
            )
            msg = p.encode_position(1, 100 * i, -100 * i)
            msg.timestamp = t + 0.01
            out.write("/james/can", "confsm.CanFrame", msg.timestamp, can_message(msg))
        assert write_steps(out, [_step(i, t0 + i) for i in range(3)]) == 3
    counts = {k: len(v) for k, v in read_all(path).items()}
    assert counts == {"/james/cam/eye/image": 5, "/james/clock": 5, "/james/can": 5, "/learner/reach/step": 3}

    channel = f"replay-{uuid.uuid4().hex[:12]}"
    session = open_session(ZenohConfig())
    tx = make_bus({"interface": "virtual", "channel": channel, "preserve_timestamps": True})
    rx = make_bus({"interface": "virtual", "channel": channel, "preserve_timestamps": True})
    frames, lock = [], threading.Lock()

    def on_frame(f):
        with lock:
            frames.append((f.seq, f.stamp, int(f.image[0, 0, 0])))

    try:
        with CameraSubscriber(session, "bench", "eye", on_frame=on_frame):
            start = time.monotonic()
            sent = replay(path, session, tx, robot="bench", speed=1.0)
            took = time.monotonic() - start
            deadline = time.monotonic() + 5.0
            while len(frames) < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
        info = {}
        with CameraSubscriber(session, "bench", "eye") as cam:  # answered while a replay runs
            t = threading.Thread(target=replay, args=(path, session, None, "bench", 0.5))
            t.start()
            time.sleep(0.1)
            info = cam.info(timeout=5.0)
            t.join(10.0)
        got = [rx.recv(1.0) for _ in range(5)]
    finally:
        tx.shutdown()
        rx.shutdown()
        session.close()
    assert sent == {"image": 5, "clock": 5, "can": 5}
    assert (info.width, info.height) == (robot.cameras["eye"].width, robot.cameras["eye"].height)
    assert took >= 0.2  # paced: the recording spans 0.21 s of robot time
    assert frames == [(i + 1, t0 + 0.05 * i, i) for i in range(5)]
    assert [m.timestamp for m in got] == pytest.approx([t0 + 0.05 * i + 0.01 for i in range(5)], abs=1e-6)
    assert [p.decode_position(m)[1] for m in got] == [100 * i for i in range(5)]


@pytest.mark.slow
def test_a_run_with_record_and_view_writes_its_steps(tmp_path):
    """`confsm run --record FILE.mcap --view --view-save FILE.rrd` on the planar arm: the steps in both."""
    import subprocess
    import sys

    from confsm.robot_tools.view import RRD_MAGIC

    mcap_path, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    args = ["run", str(ROOT / "configs/experiments/planar_active.yaml"), "--out", str(tmp_path / "run")]
    args += ["--set", "epochs=1", "--set", "steps_per_epoch=4", "--set", "iterations=20"]
    args += ["--record", str(mcap_path), "--view", "--view-save", str(rrd)]
    done = subprocess.run([sys.executable, "-m", "confsm.cli", *args], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert f"recorded {mcap_path}" in done.stdout
    steps = read_all(mcap_path)["/learner/reach/step"]
    assert [m[2]["step"] for m in steps] == [0, 1, 2, 3]
    assert {m[2]["mode"] for m in steps} <= {"U", "S"} and all(m[0] == "confsm.LearnerStep" for m in steps)
    assert rrd.read_bytes()[:4] == RRD_MAGIC


@pytest.mark.slow
def test_a_james_run_recording_carries_the_frames_the_learner_used_with_their_detections(tmp_path):
    """`confsm run james_active --record`: in lockstep the world renders only the frames a learner waits for, so
    the recording's frames are the learner's, and each step's state is the marker found in one of them."""
    import subprocess
    import sys

    mcap_path = tmp_path / "run.mcap"
    args = ["run", str(ROOT / "configs/experiments/james_active.yaml"), "--out", str(tmp_path / "run")]
    args += ["--set", "epochs=1", "--set", "steps_per_epoch=4", "--set", "iterations=5"]
    args += ["--set", "tasks.reach.evaluation.targets=1", "--set", "tasks.reach.evaluation.steps=1"]
    args += ["--record", str(mcap_path)]
    done = subprocess.run([sys.executable, "-m", "confsm.cli", *args], capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stderr
    topics = read_all(mcap_path)
    images, markers = topics["/james/cam/eye/image"], topics["/james/cam/eye/marker"]
    assert len(images) - 1 <= len(markers) <= len(topics["/james/cam/eye/calibration"]) <= len(images)
    steps = [m for _, _, m in topics["/learner/reach/step"]]
    assert [m["step"] for m in steps] == [0, 1, 2, 3]
    # no more frames than the learner asked for: one per step, its first state, the evaluations' few
    assert len(steps) + 1 <= len(images) <= len(steps) + 1 + 2 * 2 * 3
    seen = [(c["position"]["x"] - 0.5, c["position"]["y"] - 0.5) for _, _, m in markers for c in m["circles"]]
    for m in steps:  # each state the learner stored is a detection in a recorded frame
        assert any(abs(x - m["s_next"][0]) < 1e-6 and abs(y - m["s_next"][1]) < 1e-6 for x, y in seen), m["s_next"]
