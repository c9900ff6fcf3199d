"""Probe the learner's camera guards (issue 25 point 3): what `RobotClient.camera` returns while forgers publish.

A free-running robot (robot time ticked every 10 ms at realtime, a 30 Hz 320x240 camera stamped at robot time)
and, on the same camera key, a forger of 2x2 frames (300 Hz, stamped at robot time) and a forger of full-size
frames stamped 0.5 s ahead (30 Hz). The learner reads `frame_after(last stamp)` for `--frames` frames and this
prints how many of those were the camera's own, and what its subscriber rejected. Loopback only.

    .venv/bin/python tools/camera_guards.py --frames 300
"""

from __future__ import annotations

import argparse
import threading
import time

import can
import numpy as np

from drivers.camera import CameraPublisher, encode_frame, image_key
from drivers.camera_config import CameraConfig
from drivers.clock import ClockPublisher
from drivers.robot import RobotConfig
from drivers.robot_client import RobotClient
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session

ROBOT = "probe"
T0 = 1000.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames the learner reads")
    args = ap.parse_args()
    cam = CameraConfig(width=320, height=240)
    robot = RobotConfig(name=ROBOT, cameras={"eye": cam})
    session = open_session(ZenohConfig(listen=[free_tcp_endpoint()]))
    stop = threading.Event()
    start = time.monotonic()

    def now() -> float:  # robot time: realtime from T0, in the robot side's 1 ms steps
        return T0 + round(time.monotonic() - start, 3)

    clock = ClockPublisher(session, ROBOT)
    real = CameraPublisher(session, ROBOT, "eye", cam)
    forger = session.declare_publisher(image_key(ROBOT, "eye"))
    real_image = np.full((cam.height, cam.width, 3), 200, np.uint8)
    tiny = np.zeros((2, 2, 3), np.uint8)
    ahead = np.zeros((cam.height, cam.width, 3), np.uint8)

    def every(period: float, act) -> None:
        while not stop.wait(period):
            act()

    actors = [
        (0.01, lambda: clock.publish(now())),
        (1 / cam.rate_hz, lambda: real.publish(real_image, now())),
        (1 / 300, lambda: forger.put(encode_frame(1, now(), tiny))),
        (1 / cam.rate_hz, lambda: forger.put(encode_frame(1, now() + 0.5, ahead))),
    ]
    threads = [threading.Thread(target=every, args=a, daemon=True) for a in actors]
    for th in threads:
        th.start()
    own = forged = 0
    try:
        with (
            can.Bus(interface="virtual", channel="camera-guards") as bus,
            RobotClient(robot, session=session, bus=bus) as client,
        ):
            sub = client.camera("eye")
            t = client.clock.now()
            for _ in range(args.frames):
                frame = sub.frame_after(t, timeout=10)
                t = frame.stamp
                is_own = frame.width == cam.width and int(frame.image[0, 0, 0]) == 200
                own, forged = own + is_own, forged + (not is_own)
            rejected = dict(sub.rejected)
            received = sub.received
    finally:
        stop.set()
        for th in threads:
            th.join()
        forger.undeclare()
        real.close()
        clock.close()
        session.close()
    print(f"frames read {args.frames}: the camera's own {own}, forged {forged}")
    print(f"subscriber: {received} received, rejected {rejected}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
