"""Camera transport benchmark: CameraPublisher/CameraSubscriber against bare Zenoh, two processes, loopback.

For each image size this process subscribes and a child process (this script, `--role pub`)
publishes over four paths, measured in the same run and interleaved so that all see the same
machine load:

- `bare`: Zenoh `put` of a reused bytearray the size of a frame; the subscriber's callback takes
  the payload's bytes (`to_bytes`, the least a consumer of the pixels must do).
- `camera`: `CameraPublisher.publish(pub.buffer, t)`, the frame rendered in place in the
  publisher's buffer (what the simulator does), received by a `CameraSubscriber` whose consumer
  thread loops on `frame_after`.
- `callback`: published as `camera`, received by a `CameraSubscriber(on_frame=...)`: the decoded
  frame in Zenoh's callback thread, where bare's callback runs too (the like-for-like comparison).
- `copy`: `CameraPublisher.publish(rgb, t)` from a separate array (one more copy), received as `camera`.

Throughput: the publisher sends `--frames` payloads as fast as it can (at most `--seconds`), each
path in turn, `--repeats` times (medians printed). `recv/s` is what reached the subscriber (bare:
callbacks run; camera, copy: `received`, arrivals kept as the newest frame; callback: `on_frame`
calls). `got/s` is what the consumer obtained decoded: for camera and copy a thread looping on
`frame_after(last stamp)`; a newest-frame subscriber skips what arrives while its consumer is busy,
so `got/s` < `recv/s` under a flood is by design.

Latency: `--pings` payloads paced at `--ping-hz`, the paths taking turns; one-way latency is the
subscriber's `perf_counter()` once it holds the payload (bare: in the callback; callback: in
`on_frame`; camera, copy: when `frame_after` returns the decoded frame in the consumer thread) minus
the publisher's just before `put` (CLOCK_MONOTONIC is one clock for all processes of a Linux host).

Goal (issue 3): camera throughput >= 80% of bare, latency p50 and p99 <= 1.2x bare.
Usage: `.venv/bin/python tools/bench_camera.py [--sizes 320x240,640x480] [--repeats 5] [--router]`
(`--router`: both processes Zenoh clients of a router process on loopback, the routed deployment).
"""

from __future__ import annotations

import argparse
import select
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zenoh_router import start_router  # noqa: E402

from drivers.camera import HEADER_SIZE, CameraPublisher, CameraSubscriber, FrameTimeout  # noqa: E402
from drivers.camera_config import CameraConfig  # noqa: E402
from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session  # noqa: E402

ROBOT = "bench"
PATHS = ("bare", "camera", "callback", "copy")
_STAMP = struct.Struct("<d")


def bare_key(w: int, h: int) -> str:
    return f"{ROBOT}/bare/{w}x{h}"


class Sources:
    """The child's three publishing paths for one image size."""

    def __init__(self, session: zenoh.Session, w: int, h: int):
        self.bare = session.declare_publisher(
            bare_key(w, h), congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        self.cams = {
            p: CameraPublisher(session, ROBOT, f"{w}x{h}-{p}", CameraConfig(width=w, height=h)) for p in PATHS[1:]
        }
        self.rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), np.uint8)
        for p in ("camera", "callback"):
            self.cams[p].buffer[...] = self.rgb
        self.payload = bytearray(HEADER_SIZE + self.rgb.nbytes)

    def wait_matched(self, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not (
            self.bare.matching_status.matching and all(c.subscribed for c in self.cams.values())
        ):
            time.sleep(0.01)

    def put(self, path: str) -> None:
        now = time.perf_counter()
        if path == "bare":
            _STAMP.pack_into(self.payload, 0, now)
            self.bare.put(self.payload)
        elif path in ("camera", "callback"):
            cam = self.cams[path]
            cam.publish(cam.buffer, now)
        else:
            self.cams["copy"].publish(self.rgb, now)

    def close(self) -> None:
        for cam in self.cams.values():
            cam.close()
        self.bare.undeclare()


def publisher(endpoint: str, mode: str = "peer") -> None:
    """Child: run the commands read from stdin (`flood PATH W H N SECONDS`, `ping W H N HZ`), one reply line each."""
    session = open_session(ZenohConfig(mode=mode, connect=[endpoint]))
    sources: dict[tuple[int, int], Sources] = {}
    try:
        print("ready", flush=True)
        for line in sys.stdin:
            cmd, *args = line.split()
            w, h, n = int(args[-4]), int(args[-3]), int(args[-2])
            if (w, h) not in sources:
                sources[w, h] = Sources(session, w, h)
            src = sources[w, h]
            src.wait_matched()
            sent, t0 = 0, time.perf_counter()
            if cmd == "flood":
                path, seconds = args[0], float(args[-1])
                while sent < n and time.perf_counter() - t0 < seconds:
                    src.put(path)
                    sent += 1
            else:
                period = 1.0 / float(args[-1])
                for i in range(n):
                    time.sleep(max(0.0, t0 + i * period - time.perf_counter()))
                    src.put(PATHS[i % len(PATHS)])
                    sent += 1
            print(f"sent {sent} {time.perf_counter() - t0:.6f}", flush=True)
    finally:
        for src in sources.values():
            src.close()
        session.close()


class Child:
    def __init__(self, endpoint: str, mode: str = "peer"):
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--role", "pub", "--endpoint", endpoint, "--mode", mode],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._reply(30)

    def _reply(self, timeout: float) -> str:
        if not select.select([self.proc.stdout], [], [], timeout)[0]:
            raise TimeoutError(f"publisher gave no answer within {timeout} s")
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"publisher exited with {self.proc.wait()}")
        return line.strip()

    def run(self, line: str, timeout: float) -> float:
        """Send one command; returns the publisher's send rate (payloads/s)."""
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        _, sent, seconds = self._reply(timeout).split()
        return int(sent) / float(seconds)

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


class Meter:
    """Event count and first/last event times, plus latencies while `record` is set."""

    def __init__(self):
        self.reset()
        self.record = False
        self.latency: list[float] = []

    def reset(self) -> None:
        self.count, self.first, self.last = 0, 0.0, 0.0

    def hit(self, stamp: float) -> None:
        now = time.perf_counter()
        if self.count == 0:
            self.first = now
        self.count, self.last = self.count + 1, now
        if self.record:
            self.latency.append(now - stamp)

    def rate(self) -> float:
        return (self.count - 1) / (self.last - self.first) if self.count > 1 and self.last > self.first else 0.0


def bench_size(session: zenoh.Session, child: Child, w: int, h: int, args: argparse.Namespace) -> dict:
    """Medians of sent/recv/got rates per path, and latency percentiles (ms) per path."""
    got = {p: Meter() for p in PATHS}
    bare_sub = session.declare_subscriber(
        bare_key(w, h), lambda s: got["bare"].hit(_STAMP.unpack_from(s.payload.to_bytes())[0])
    )
    subs = {p: CameraSubscriber(session, ROBOT, f"{w}x{h}-{p}") for p in ("camera", "copy")}
    subs["callback"] = CameraSubscriber(
        session, ROBOT, f"{w}x{h}-callback", on_frame=lambda f: got["callback"].hit(f.stamp)
    )
    stop = threading.Event()

    def consume(sub: CameraSubscriber, meter: Meter) -> None:
        last = -1.0
        while not stop.is_set():
            try:
                frame = sub.frame_after(last, 0.1)
            except FrameTimeout:
                continue
            meter.hit(frame.stamp)
            last = frame.stamp

    consumers = [threading.Thread(target=consume, args=(subs[p], got[p])) for p in ("camera", "copy")]
    for t in consumers:
        t.start()
    runs: dict[str, list[float]] = {f"{k} {p}": [] for p in PATHS for k in ("sent", "recv", "got")}
    try:
        for _ in range(args.repeats):
            for p in PATHS:
                m = got[p]
                m.reset()
                received0 = subs[p].received if p in subs else 0
                runs[f"sent {p}"].append(
                    child.run(f"flood {p} {w} {h} {args.frames} {args.seconds}", args.seconds + 15)
                )
                time.sleep(0.3)  # let the last frames drain
                runs[f"got {p}"].append(m.rate())
                if p in ("camera", "copy"):  # arrivals over the consumer's active span
                    runs[f"recv {p}"].append((subs[p].received - received0) / max(m.last - m.first, 1e-9))
                else:
                    runs[f"recv {p}"].append(m.rate())
        for m in got.values():
            m.record = True
        child.run(f"ping {w} {h} {args.pings} {args.ping_hz}", args.pings / args.ping_hz + 15)
        time.sleep(0.3)
    finally:
        stop.set()
        for t in consumers:
            t.join()
        for sub in subs.values():
            sub.close()
        bare_sub.undeclare()
    out = {k: float(np.median(v)) for k, v in runs.items()}
    for p in PATHS:
        out[f"p50 {p}"], out[f"p99 {p}"] = np.percentile(np.array(got[p].latency) * 1e3, [50, 99])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=["sub", "pub"], default="sub")
    ap.add_argument("--endpoint")
    ap.add_argument("--sizes", default="320x240,640x480")
    ap.add_argument("--frames", type=int, default=2000, help="payloads per throughput run")
    ap.add_argument("--seconds", type=float, default=1.0, help="time bound of one throughput run")
    ap.add_argument("--repeats", type=int, default=5, help="throughput runs per path and size (median printed)")
    ap.add_argument("--pings", type=int, default=2000, help="latency payloads per size, the paths taking turns")
    ap.add_argument("--ping-hz", type=float, default=300.0)
    ap.add_argument(
        "--router", action="store_true", help="publisher and subscriber both clients of a router process (one hop more)"
    )
    ap.add_argument("--mode", default="peer", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.endpoint, args.mode)
        return
    endpoint = free_tcp_endpoint()
    router = start_router(endpoint) if args.router else None
    if router is not None:
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
    else:
        session = open_session(ZenohConfig(listen=[endpoint]))
    child = None
    try:
        print("through a router (publisher and subscriber its clients)" if router else "direct (peer to peer)")
        child = Child(endpoint, "client" if router else "peer")
        print(f"{'size':>8} {'path':>7} {'sent/s':>8} {'recv/s':>8} {'got/s':>8} {'p50 ms':>7} {'p99 ms':>7}")
        for size in args.sizes.split(","):
            w, h = map(int, size.split("x"))
            r = bench_size(session, child, w, h, args)
            for p in PATHS:
                print(
                    f"{size:>8} {p:>7} {r[f'sent {p}']:8.0f} {r[f'recv {p}']:8.0f} {r[f'got {p}']:8.0f} "
                    f"{r[f'p50 {p}']:7.3f} {r[f'p99 {p}']:7.3f}"
                )
            for p in PATHS[1:]:
                recv, got = r[f"recv {p}"] / r["recv bare"], r[f"got {p}"] / r["got bare"]
                p50, p99 = r[f"p50 {p}"] / r["p50 bare"], r[f"p99 {p}"] / r["p99 bare"]
                ok = recv >= 0.8 and p50 <= 1.2 and p99 <= 1.2
                print(
                    f"{size:>8} {p}/bare: recv {recv:.2f}, got {got:.2f} (goal >= 0.80); latency p50 {p50:.2f}, "
                    f"p99 {p99:.2f} (goal <= 1.20): {'met' if ok else 'NOT met'}"
                )
    finally:
        if child:
            child.close()
        session.close()
        if router is not None:
            router.terminate()
            router.wait(30)


if __name__ == "__main__":
    main()
