"""Foxglove live (drivers/foxglove_live.py): a WebSocket client of Foxglove's WebSocket protocol (the `websockets`
package; it offers the protocol's names as the Foxglove app does: `foxglove.websocket.v1` and `foxglove.sdk.v1`,
which foxglove-sdk 0.30 servers require) connects to a simulated James's server, subscribes to every channel and
decodes each message with the schema the server advertised (protobuf descriptors, JSON for the clock)."""

from __future__ import annotations

import asyncio
import json
import struct
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")

from drivers.config import ConfigError  # noqa: E402
from drivers.robot import load_robot  # noqa: E402
from drivers.zenoh_session import ZenohConfig, open_session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs" / "robots" / "james.yaml"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
MESSAGE_DATA = 0x01  # server -> client binary opcode: subscription id (u32), log time (u64 ns), payload


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def decoder(channel: dict):
    """A function payload -> message, from the schema the server advertised for `channel`."""
    if channel["encoding"] == "json":
        return lambda data: json.loads(data)
    import base64

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    return cls.FromString


async def read_channels(
    port: int, want: int, timeout: float, topics: tuple[str, ...] = ()
) -> tuple[dict, dict[str, list]]:
    """Connect, subscribe to every advertised channel, and read until each (and each of `topics`, advertised or
    not yet) has `want` messages."""
    got: dict[str, list] = {}
    url = f"ws://127.0.0.1:{port}"
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10, proxy=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        assert info["op"] == "serverInfo"
        channels: dict[int, dict] = {}
        subs: dict[int, tuple[str, object]] = {}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while loop.time() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.01, deadline - loop.time()))
            except asyncio.TimeoutError:
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "advertise":
                    new = [c for c in msg["channels"] if c["id"] not in channels]
                    for c in new:
                        channels[c["id"]] = c
                        subs[c["id"]] = (c["topic"], decoder(c))
                    await ws.send(
                        json.dumps(
                            {"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in new]}
                        )
                    )
                continue
            assert raw[0] == MESSAGE_DATA
            sub, log_time = struct.unpack_from("<IQ", raw, 1)
            topic, decode = subs[sub]
            got.setdefault(topic, []).append((log_time, decode(raw[13:])))
            needed = {c["topic"] for c in channels.values()} | set(topics)
            if all(len(got.get(t, [])) >= want for t in needed):
                break
        return {c["topic"]: c for c in channels.values()}, got


def test_a_bad_foxglove_section_fails_at_load_naming_the_field():
    with pytest.raises(ConfigError, match="foxglove"):
        load_robot(JAMES, ["foxglove.port=70000"])


def james(port: int, models: Path, *extra: str):
    return load_robot(
        JAMES,
        ["can.bus.interface=virtual", f"can.bus.channel=fox-{port}", "sim.sync=free", "sim.realtime_factor=1.0",
         f"sim.cache_dir={models}", *extra],
    )  # fmt: skip


def test_a_websocket_client_reads_every_channel_of_a_live_james(tmp_path_factory):
    from drivers.foxglove_live import FoxgloveLive
    from sim_bridge.daemon import SimBridge

    port = free_port()
    cfg = james(port, tmp_path_factory.mktemp("models"), "foxglove.enabled=true", f"foxglove.port={port}")
    session = open_session(ZenohConfig())
    try:
        with SimBridge(cfg, session=session) as bridge:
            live = bridge.outlets[0]
            assert isinstance(live, FoxgloveLive) and live.port == port
            channels, got = asyncio.run(read_channels(port, want=3, timeout=30.0))
            epoch, now = bridge.epoch, bridge.epoch + bridge.world.time
        assert bridge.error is None
    finally:
        session.close()
    schemas = {t: c["schemaName"] for t, c in channels.items()}
    assert schemas == {
        "/james/cam/eye/image": "foxglove.RawImage",
        "/james/cam/eye/calibration": "foxglove.CameraCalibration",
        "/james/joints": "foxglove.JointStates",
        "/james/clock": "confsm.Clock",
    }
    for topic in schemas:
        assert len(got.get(topic, [])) >= 3, (topic, {t: len(v) for t, v in got.items()})
    t, image = got["/james/cam/eye/image"][-1]
    assert (image.width, image.height, image.encoding, image.step, len(image.data)) == (320, 240, "rgb8", 960, 230400)
    assert image.frame_id == "eye" and epoch * 1e9 <= t <= (now + 1) * 1e9  # log time = robot time
    _, cal = got["/james/cam/eye/calibration"][-1]
    assert list(cal.K)[:3] == [220.0, 0.0, 159.5] and (cal.width, cal.height) == (320, 240)
    _, joints = got["/james/joints"][-1]
    pos = {j.name: j.position for j in joints.joints}
    assert pos["r_shoulder_pitch"] == pytest.approx(np.radians(-30.0), abs=0.01)  # at rest, in rad
    _, tick = got["/james/clock"][-1]
    assert epoch <= tick["time"] <= now + 1


@pytest.mark.slow
def test_a_runs_live_server_annotates_the_marker_and_shows_the_confidence_map(tmp_path, tmp_path_factory):
    """`confsm run/learn --foxglove PORT`'s server (confsm/robot_tools/foxglove_run.py) on a live James and a store
    with two steps: the marker circled where `detect_marker` finds it, the confidence map as an image."""
    from confsm.config import load_experiment
    from confsm.core.steps import StepRecord
    from confsm.robot_tools.foxglove_run import CELL_PIXELS, RunLive
    from confsm.run.store import SampleStore
    from sim_bridge.daemon import SimBridge

    exp = load_experiment(ROOT / "configs" / "experiments" / "james_active.yaml")
    grid = tuple(exp.tasks["reach"].confidence.grid)
    port = free_port()
    cfg = james(port, tmp_path_factory.mktemp("models"))
    store_path = tmp_path / "samples.sqlite"
    v = np.array([160.0, 120.0])
    with SampleStore(store_path) as store:
        for i, (cell, c) in enumerate([(0, 1.0), (grid[1] + 1, 0.5)]):
            rec = StepRecord("reach", 1, i, 1e9 + i, v, v, v, v, v, "U", None, None, False, True,
                             0.1, 0.2, None, cell, True, c, 0.6)  # fmt: skip
            store.add(rec)
    session = open_session(ZenohConfig())
    try:
        with SimBridge(cfg, session=session) as bridge:
            live = RunLive(exp, cfg, session, store_path, port)
            try:
                wanted = ("/james/cam/eye/marker", "/learner/reach/confidence")
                channels, got = asyncio.run(read_channels(port, want=2, timeout=30.0, topics=wanted))
            finally:
                live.close()
        assert bridge.error is None
    finally:
        session.close()
    assert channels["/james/cam/eye/marker"]["schemaName"] == "foxglove.ImageAnnotations"
    assert channels["/learner/reach/confidence"]["schemaName"] == "foxglove.RawImage"
    _, ann = got["/james/cam/eye/marker"][-1]
    assert len(ann.circles) == 1  # the green hand is in view at rest
    circle = ann.circles[0]
    assert 0 < circle.position.x < 320 and 0 < circle.position.y < 240 and circle.diameter > 2
    t, image = got["/learner/reach/confidence"][-1]  # the map as the two steps left it
    assert t == 1_000_000_001 * 10**9 and image.frame_id == "reach"
    rgb = np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
    assert (image.width, image.height) == (grid[0] * CELL_PIXELS, grid[1] * CELL_PIXELS)
    assert rgb[0, 0, 0] == 255 and rgb[CELL_PIXELS, CELL_PIXELS, 0] == 128 and rgb[-1, -1, 0] == 0  # cells (0,0),(1,1)


def test_the_marker_annotation_circles_the_detection():
    import base64

    from foxglove.messages import ImageAnnotations

    from drivers.foxglove_live import marker_annotations

    schema = ImageAnnotations.get_schema()
    channel = {"encoding": "protobuf", "schemaName": schema.name, "schema": base64.b64encode(schema.data).decode()}
    decode = decoder(channel)
    ann = decode(marker_annotations(1.5, (10.0, 20.0, 8.0)).encode())
    (circle,) = ann.circles
    assert (circle.position.x, circle.position.y, circle.diameter) == (10.0, 20.0, 8.0)
    assert (ann.timestamp.seconds, ann.timestamp.nanos) == (1, 500_000_000)
    assert not decode(marker_annotations(1.5, None).encode()).circles  # not found: nothing drawn


def test_a_taken_port_fails_the_start_in_one_line_naming_it():
    import socket

    from drivers.robot import start_outlets

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg = load_robot(JAMES, ["foxglove.enabled=true", f"foxglove.port={port}"])
        session = open_session(ZenohConfig())
        try:
            with pytest.raises(ConfigError, match=rf"foxglove.port': expected ws://127.0.0.1:{port} free") as e:
                start_outlets(cfg, session)
        finally:
            session.close()
    assert "\n" not in str(e.value)
