"""What the ROS 2 bridge and the Foxglove server cost a simulated James: the process's CPU time over a few wall
seconds of a free-running world at real time, with the outlets off, on and unwatched, and on with a ROS 2
subscriber to the joints, the camera and the clock (zenoh-ros2-sdk, loopback).

    MUJOCO_GL=egl .venv/bin/python tools/bench_outlets.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

ROOT = Path(__file__).resolve().parents[1]


def run(seconds: float, overrides: list[str], watch: bool) -> float:
    """CPU seconds per wall second of a James world with `overrides`, watched by ROS 2 subscribers or not."""
    from drivers.robot import load_robot
    from drivers.zenoh_session import free_tcp_endpoint, open_session
    from sim_bridge.daemon import SimBridge

    endpoint = free_tcp_endpoint()
    cache = Path(tempfile.gettempdir()) / "confsm-bench-models"
    cfg = load_robot(
        ROOT / "configs/robots/james.yaml",
        [f"zenoh.listen=['{endpoint}']", "can.bus.interface=virtual", f"can.bus.channel=bench-{time.time_ns()}",
         "sim.sync=free", "sim.realtime_factor=1.0", f"sim.cache_dir={cache}", *overrides],
    )  # fmt: skip
    session = open_session(cfg.zenoh)
    subs = []
    try:
        with SimBridge(cfg, session=session):
            if watch:
                os.environ["ZENOH_CONFIG_OVERRIDE"] = (
                    "listen/endpoints=[];scouting/multicast/enabled=false;scouting/gossip/enabled=false"
                )
                from zenoh_ros2_sdk import ROS2Subscriber

                host, port = endpoint.removeprefix("tcp/").split(":")
                store = _client_types()
                for topic, ros_type in [("/james/joint_states", "sensor_msgs/msg/JointState"),
                                        ("/james/eye/image_raw", "sensor_msgs/msg/Image"),
                                        ("/clock", "rosgraph_msgs/msg/Clock")]:  # fmt: skip
                    subs.append(
                        ROS2Subscriber(
                            topic,
                            ros_type,
                            lambda m: None,
                            router_ip=host,
                            router_port=int(port),
                            type_hash=store.hash_rihs01(ros_type),
                        )  # fmt: skip
                    )
            time.sleep(1.0)  # settle: the first frames, the subscriptions
            cpu0, wall0 = time.process_time(), time.monotonic()
            time.sleep(seconds)
            return (time.process_time() - cpu0) / (time.monotonic() - wall0)
    finally:
        for s in subs:
            s.close()
        session.close()


def _client_types():
    """The client decodes with the types of ROS 2 Jazzy (rosbags), registered in its store."""
    from rosbags.typesys import Stores, get_typestore
    from zenoh_ros2_sdk.session import ZenohSession

    jazzy = get_typestore(Stores.ROS2_JAZZY)
    mgr = ZenohSession.get_instance()
    mgr.store = jazzy
    mgr._registered_types.update({t: t for t in jazzy.types})  # known: nothing to download
    return jazzy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    cases = [
        ("outlets off", []),
        (
            "ros2 + foxglove on, nobody watching",
            ["ros2.enabled=true", "foxglove.enabled=true", "foxglove.port=0"],
            False,
        ),
        ("ros2 on, joints + image + clock subscribed", ["ros2.enabled=true"], True),
    ]
    for name, overrides, *watch in cases:
        print(f"{name:45s} {run(args.seconds, overrides, bool(watch and watch[0])):.2f} CPU s per wall s", flush=True)


if __name__ == "__main__":
    main()
