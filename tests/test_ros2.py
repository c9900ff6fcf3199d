"""The robot on ROS 2's wire (drivers/ros2.py), seen by an independent ROS 2-over-Zenoh client: `zenoh-ros2-sdk`
(pip, no ROS 2; its own key expressions, liveliness tokens, RIHS01 hashing from .msg text and attachments) subscribes
to a simulated James's joint states, camera and clock, and commands its arm through the bridge."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
sdk = pytest.importorskip("zenoh_ros2_sdk")

from drivers import ros2  # noqa: E402
from drivers.config import ConfigError  # noqa: E402
from drivers.robot import load_robot  # noqa: E402
from drivers.zenoh_session import free_tcp_endpoint, open_session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs" / "robots" / "james.yaml"

# The RIHS01 hashes a ROS 2 Jazzy installation prints (`ros2 topic info -v`) for the standard types.
HASHES = {
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "std_msgs/msg/Float64MultiArray": "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
}

# The interface definitions (ROS 2's .msg files, comments left out) the independent client hashes and decodes.
MSGS = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    ),
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data\n"
    ),
    "sensor_msgs/msg/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/msg/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
        "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n"
    ),
    "rosgraph_msgs/msg/Clock": "builtin_interfaces/Time clock\n",
    "std_msgs/msg/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/msg/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/msg/Float64MultiArray": "MultiArrayLayout layout\nfloat64[] data\n",
}


def test_type_hashes_and_keys_are_rmw_zenohs():
    store = ros2.typestore("jazzy")
    assert {t: store.hash_rihs01(t) for t in HASHES} == HASHES
    js = HASHES["sensor_msgs/msg/JointState"]
    key = ros2.topic_key(0, "/james/joint_states", "sensor_msgs/msg/JointState", js)
    assert key == f"0/james/joint_states/sensor_msgs::msg::dds_::JointState_/{js}"
    att = ros2.attachment(7, 1_700_000_000_123_456_789, bytes(range(16)))
    stamp = (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert att == (7).to_bytes(8, "little") + stamp + b"\x10" + bytes(range(16))
    assert sdk.attachment.Attachment.from_bytes(att).sequence_id == 7  # the client reads it back


def test_a_bad_ros2_section_fails_at_load_naming_the_field():
    with pytest.raises(ConfigError, match="ros2.distro"):
        load_robot(JAMES, ["ros2.distro=humble"])
    with pytest.raises(ConfigError, match="ros2"):
        load_robot(JAMES, ["ros2.domain_id=300"])


@pytest.fixture
def client(tmp_path, monkeypatch):
    """The independent client's session, connected to `endpoint`: loopback only, no scouting; the .msg files in
    a folder of its registry (it downloads nothing)."""
    from zenoh_ros2_sdk import message_registry, session

    for name, text in MSGS.items():
        path = tmp_path / "msgs" / f"{name}.msg"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    monkeypatch.setattr(message_registry, "_registry", message_registry.MessageRegistry(str(tmp_path / "msgs")))
    endpoint = free_tcp_endpoint()
    host, port = endpoint.removeprefix("tcp/").split(":")
    override = 'listen/endpoints=[];scouting/multicast/enabled=false;scouting/gossip/enabled=false;mode="peer"'
    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", override)
    monkeypatch.setenv("ROS_DOMAIN_ID", "0")
    yield endpoint, host, int(port)
    if session.ZenohSession._instance is not None:
        session.ZenohSession._instance.close()


def wait(cond, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.mark.slow
def test_an_independent_ros2_client_sees_joints_images_clock_and_moves_a_joint(client, tmp_path_factory):
    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber

    from sim_bridge.daemon import SimBridge

    endpoint, host, port = client
    cfg = load_robot(
        JAMES,
        [f"zenoh.listen=['{endpoint}']", "can.bus.interface=virtual", f"can.bus.channel=ros2-{port}",
         "sim.sync=free", "sim.realtime_factor=1.0", f"sim.cache_dir={tmp_path_factory.mktemp('models')}",
         "ros2.enabled=true"],
    )  # fmt: skip
    got: dict[str, list] = {"joints": [], "image": [], "info": [], "clock": []}
    lock = threading.Lock()

    def keep(kind):
        def cb(msg):
            with lock:
                got[kind].append(msg)

        return cb

    session = open_session(cfg.zenoh)
    subs = []
    try:
        with SimBridge(cfg, session=session) as bridge:
            # The client computes each type's hash from the .msg text itself: the keys meet only if both agree.
            for topic, kind, ros_type in [
                ("/james/joint_states", "joints", "sensor_msgs/msg/JointState"),
                ("/james/eye/image_raw", "image", "sensor_msgs/msg/Image"),
                ("/james/eye/camera_info", "info", "sensor_msgs/msg/CameraInfo"),
                ("/clock", "clock", "rosgraph_msgs/msg/Clock"),
            ]:
                subs.append(
                    ROS2Subscriber(topic, ros_type, keep(kind), router_ip=host, router_port=port, node_name="echo")
                )
                assert subs[-1].type_hash == HASHES[ros_type]
            assert wait(lambda: all(len(v) >= 3 for v in got.values())), {k: len(v) for k, v in got.items()}
            with lock:
                joints, image, info, clock = (got[k][-1] for k in ("joints", "image", "info", "clock"))
            assert set(joints.name) == {j.name for j in cfg.can.parts["right_arm"].joints}
            home = dict(zip(joints.name, np.degrees(joints.position), strict=True))
            assert home["r_shoulder_pitch"] == pytest.approx(-30.0, abs=0.5)  # at rest, in rad on the wire
            assert (image.width, image.height, image.encoding, image.step) == (320, 240, "rgb8", 960)
            assert len(image.data) == 320 * 240 * 3 and image.header.frame_id == "eye"
            assert info.k[0] == info.k[4] == 220.0 and (info.width, info.height) == (320, 240)
            t = clock.clock.sec + clock.clock.nanosec * 1e-9
            assert t >= bridge.epoch and abs(t - (bridge.epoch + bridge.world.time)) < 1.0  # robot time

            # Node and endpoints are on ROS 2's graph (what `ros2 topic list` reads).
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
            assert any(t.endswith("/NN/%/%james/confsm_bridge") for t in tokens), tokens
            assert any("/MP/%/%james/confsm_bridge/%james%joint_states/" in t for t in tokens)
            assert any("/MS/%/%james/confsm_bridge/%james%right_arm_controller%commands/" in t for t in tokens)

            # A forward_command_controller-style command, in rad, all the part's joints in config order.
            pub = ROS2Publisher(
                "/james/right_arm_controller/commands",
                "std_msgs/msg/Float64MultiArray",
                router_ip=host,
                router_port=port,
                node_name="commander",
            )
            target = {"r_shoulder_pitch": -20.0, "r_shoulder_yaw": 10.0, "r_shoulder_roll": 20.0, "r_elbow": 60.0}
            Layout = pub.session_mgr.store.types["std_msgs/msg/MultiArrayLayout"]  # noqa: N806
            names = [j.name for j in cfg.can.parts["right_arm"].joints]
            commander = bridge.outlets[0].commanders[0]
            assert wait(lambda: pub.pub.matching_status.matching, 10.0)
            pub.publish(layout=Layout(dim=[], data_offset=0), data=np.radians([target[n] for n in names]))
            assert wait(lambda: commander.done == 1, 30.0), commander.refused
            with lock:
                n0 = len(got["joints"])
            assert wait(lambda: len(got["joints"]) > n0 + 3)
            with lock:
                now = dict(zip(got["joints"][-1].name, np.degrees(got["joints"][-1].position), strict=True))
            for name, deg in target.items():
                assert now[name] == pytest.approx(deg, abs=1.0), (name, now)
            # a command of the wrong size is refused, not half carried out
            pub.publish(layout=Layout(dim=[], data_offset=0), data=np.radians([0.0]))
            assert wait(lambda: len(commander.refused) == 1, 10.0)
            assert "4 finite positions" in commander.refused[0]
            pub.close()
        assert bridge.error is None
    finally:
        for s in subs:
            s.close()
        session.close()


def test_clock_follows_lockstep_stops_and_commands_wait_for_the_learner(client):
    """A world in lockstep (ticks that are stops): `/clock` carries each stop's robot time once, and a command
    is refused while a learner holds the world (one commander at a time), then taken once it runs free."""
    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber

    from drivers.clock import ClockPublisher
    from drivers.ros2 import Ros2Bridge

    endpoint, host, port = client
    cfg = load_robot(
        JAMES, [f"zenoh.listen=['{endpoint}']", "can.bus.interface=virtual", f"can.bus.channel=ros2-lock-{port}",
                "ros2.enabled=true", "ros2.cameras=false"],
    )  # fmt: skip
    session = open_session(cfg.zenoh)
    clocks, lock = [], threading.Lock()

    def on_clock(msg):
        with lock:
            clocks.append((msg.clock.sec, msg.clock.nanosec))

    try:
        with Ros2Bridge(cfg, session) as bridge:
            sub = ROS2Subscriber("/clock", "rosgraph_msgs/msg/Clock", on_clock, router_ip=host, router_port=port)
            pub = ROS2Publisher(
                "/james/right_arm_controller/commands",
                "std_msgs/msg/Float64MultiArray",
                router_ip=host,
                router_port=port,
            )
            ticks = ClockPublisher(session, "james")
            assert wait(lambda: bridge.clock_pub.matched and pub.pub.matching_status.matching, 10.0)
            t0 = 1_800_000_000.0
            for seq, t in enumerate([t0, t0 + 0.25, t0 + 0.25, t0 + 1.0], start=1):  # a stop published twice
                ticks.publish(t, seq=seq, lockstep=True)
                time.sleep(0.05)
            assert wait(lambda: len(clocks) == 3)
            assert clocks == [(1_800_000_000, 0), (1_800_000_000, 250_000_000), (1_800_000_001, 0)]
            Layout = pub.session_mgr.store.types["std_msgs/msg/MultiArrayLayout"]  # noqa: N806
            commander = bridge.commanders[0]
            pub.publish(layout=Layout(dim=[], data_offset=0), data=np.radians([-20.0, 0.0, 20.0, 60.0]))
            assert wait(lambda: len(commander.refused) == 1, 10.0)
            assert "holds the robot in lockstep" in commander.refused[0] and commander.done == 0
            ticks.close()
            sub.close()
            pub.close()
    finally:
        session.close()


def test_confsm_robots_side_starts_the_bridge_by_config(client):
    """`confsm robot`'s driver (drivers/real.py) starts the bridge from `ros2:`: a real robot's `/clock` is the
    wall clock it publishes."""
    from zenoh_ros2_sdk import ROS2Subscriber

    from drivers.real import RealRobot
    from drivers.ros2 import Ros2Bridge

    endpoint, host, port = client
    cfg = load_robot(
        ROOT / "configs" / "robots" / "james_hardware.yaml",
        [f"zenoh.listen=['{endpoint}']", "can.bus.interface=virtual", f"can.bus.channel=ros2-real-{port}",
         "cameras={}", "ros2.enabled=true"],
    )  # fmt: skip
    clocks = []
    with RealRobot(cfg) as robot:
        assert [type(o) for o in robot.outlets] == [Ros2Bridge]
        sub = ROS2Subscriber("/clock", "rosgraph_msgs/msg/Clock", clocks.append, router_ip=host, router_port=port)
        assert wait(lambda: len(clocks) >= 3)
        sub.close()
        now = time.time()
    assert robot.outlets == []  # closed with the robot side
    assert abs(clocks[-1].clock.sec + clocks[-1].clock.nanosec * 1e-9 - now) < 5.0
