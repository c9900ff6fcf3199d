"""A robot-side process for the two-process camera, clock and liveliness tests.

`python tests/proc_camera.py ENDPOINT ROBOT` connects to ENDPOINT and runs the commands read from
stdin, answering one line each (`ok ...` or `err ...`):

    camera NAME W H ENCODING     declare a CameraPublisher
    frames NAME N HZ             wait for a subscriber, publish N frames (stamp = seq, pixels = pattern(seq));
                                 HZ 0 sends them back to back, then one more after a pause (the newest)
    raw NAME KIND                put a malformed payload: short | version | size | magic | jpeg
    clock T0 DT N HZ             publish N ticks T0, T0 + DT, ... at HZ
    alive DAEMON                 declare a liveliness token

The test side imports `Proc` and `pattern` from here.
"""

from __future__ import annotations

import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "testbot"  # the robot name the test side gives the helper (the `proc` fixture of conftest.py)


def pattern(seq: int, w: int, h: int, smooth: bool = False) -> np.ndarray:
    """The pixels of frame `seq`: seeded noise, or a smooth image that survives JPEG."""
    if not smooth:
        return np.random.default_rng(seq).integers(0, 256, (h, w, 3), np.uint8)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 / w, y * 255 / h, np.full_like(x, (seq * 37) % 256)], axis=-1)
    return img.astype(np.uint8)


class Proc:
    """The test side: start the helper, send commands, read replies with a bound on the wait."""

    def __init__(self, endpoint: str, robot: str):
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), endpoint, robot],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        assert self.reply(60) == "ready"

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def reply(self, timeout: float = 30.0) -> str:
        if not select.select([self.proc.stdout], [], [], timeout)[0]:
            raise TimeoutError(f"helper process gave no answer within {timeout} s")
        line = self.proc.stdout.readline().strip()
        if not line:
            raise RuntimeError(f"helper process exited with {self.proc.wait(10)}")
        return line

    def cmd(self, line: str, timeout: float = 30.0) -> str:
        self.send(line)
        answer = self.reply(timeout)
        assert answer.startswith("ok"), f"{line!r} -> {answer!r}"
        return answer

    def kill(self) -> None:
        """SIGKILL: no chance to undeclare anything, as in a crash."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


def _malformed(kind: str, w: int, h: int) -> bytes:
    from drivers.camera import encode_frame

    good = encode_frame(999, 999.0, pattern(999, w, h))
    if kind == "short":
        return good[:10]
    if kind == "version":
        return good[:4] + bytes([99]) + good[5:]
    if kind == "size":
        return good[:-100]
    if kind == "magic":
        return b"XXXX" + good[4:]
    if kind == "jpeg":  # a well-formed header over bytes that are no JPEG
        header = struct.pack("<4sBBHQdHHI", b"CFRM", 1, 1, 0, 999, 999.0, w, h, 64)
        return header + bytes(64)
    raise ValueError(kind)


def main() -> None:
    sys.path.insert(0, str(ROOT))
    from drivers.camera import CameraPublisher, image_key
    from drivers.camera_config import CameraConfig
    from drivers.clock import ClockPublisher
    from drivers.liveliness import declare_alive
    from drivers.zenoh_session import ZenohConfig, open_session

    endpoint, robot = sys.argv[1:3]
    session = open_session(ZenohConfig(connect=[endpoint]))
    cams: dict[str, CameraPublisher] = {}
    published: dict[str, int] = {}  # last seq per camera
    clock = ClockPublisher(session, robot)
    tokens = []
    try:
        print("ready", flush=True)
        for line in sys.stdin:
            cmd, *args = line.split()
            answer = "ok"
            if cmd == "camera":
                name, w, h, enc = args[0], int(args[1]), int(args[2]), args[3]
                cams[name] = CameraPublisher(session, robot, name, CameraConfig(width=w, height=h, encoding=enc))
            elif cmd == "frames":
                cam, n, hz = cams[args[0]], int(args[1]), float(args[2])
                deadline = time.monotonic() + 20
                while not cam.subscribed and time.monotonic() < deadline:
                    time.sleep(0.01)
                smooth = cam.cfg.encoding == "jpeg"
                for i in range(n + (hz == 0)):
                    if hz:
                        time.sleep(1 / hz)
                    elif i == n:
                        time.sleep(0.3)  # the newest frame comes after the burst has drained
                    seq = published.get(args[0], 0) + 1
                    assert cam.publish(pattern(seq, cam.cfg.width, cam.cfg.height, smooth), float(seq)) == seq
                    published[args[0]] = seq
                answer = f"ok {seq}"
            elif cmd == "raw":
                cam = cams[args[0]]
                session.put(image_key(robot, args[0]), _malformed(args[1], cam.cfg.width, cam.cfg.height))
            elif cmd == "clock":
                t0, dt, n, hz = float(args[0]), float(args[1]), int(args[2]), float(args[3])
                for i in range(n):
                    clock.publish(t0 + i * dt)
                    time.sleep(1 / hz)
            elif cmd == "alive":
                tokens.append(declare_alive(session, robot, args[0]))
            else:
                answer = f"err unknown command {cmd}"
            print(answer, flush=True)
    finally:
        for token in tokens:
            token.undeclare()
        for cam in cams.values():
            cam.close()
        clock.close()
        session.close()


if __name__ == "__main__":
    main()
