"""Scale table: wall seconds per robot second against boards, cameras, image size and learners per world.

    .venv/bin/python tools/bench_scale.py [--quick] [--seconds 3] [--repeats 3] [--only boards,cameras,...]
                                          [--transports inproc,zenoh] [--profile AXIS=VALUE]

Each point is a synthetic robot written to a temporary folder: James' right arm (boards 1 and 2, its eye
cameras) plus, for each board beyond two, a board of two joints on a two-link body behind the torso (out of
every camera's view, so it costs physics and CAN but no pixels; the model is `build` here, named
`bench_scale:build` in the config). The world runs in lockstep with learner-like clients, each a
`RobotClient` commanding its own part: every step reads the encoders, sends POSITION_MOVE to each of its
joints (up to 10 deg, seeded), waits out dt = 1 robot s, waits for MOTION_DONE and takes the first frame of
every camera after it, as `confsm.envs.hal` does. `stream` instead reads every frame at the camera rate
(30 Hz) through the step, as a viewer or a visual servo would. Two transports: `inproc` is `confsm run`
(the world and the clients in this process, the `local` CAN bus, one in-process Zenoh session), `zenoh` is
`confsm sim` in its own process with the CAN bus on Zenoh, each learner a process of its own connecting
over loopback TCP (`confsm learn`). A point runs `--repeats` runs of `--seconds` steps and prints the median
wall/robot ratio; all learners of a world then wait to a common robot time (a learner that stopped waiting
would hold the world), which the ratio includes.

Axes (the others at their first value): boards 2..14 on one bus (board addresses are 4 bits, 1..14: more
boards take another bus, and a robot config has one), cameras 1..4 at 320x240, image size 320x240..640x480
with one camera, learners 1..8 sharing 8 boards (8/L boards each). Beside them: the frames/s the boards
need against a 1 Mbit/s CAN bus, and camera bytes/s at 30 fps against a bare Zenoh put loop between two
processes measured here. `--profile boards=14` runs one in-process point under cProfile (world thread and
learner thread) and prints where the time goes. Timings depend on what else the machine runs: the load
average is printed with every point.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import os
import pstats
import queue
import resource
import select
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # as `confsm sim` renders (sim_bridge.daemon.RENDERING)

ROOT = Path(__file__).resolve().parents[1]
TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

if TYPE_CHECKING:
    import mujoco

    from drivers.robot import RobotConfig
    from sim_bridge.sim_config import SimConfig

DT = 1.0  # robot s per learner step (the paper's dt)
SLACK = 0.25  # robot s per step beyond dt allowed for MOTION_DONE and the frame, before the common stop
STEP_DEG = 10.0  # largest move per joint and step
MOTION_POLL = 0.02  # as confsm.envs.hal
EPOCH = 1767225600.0  # robot time at start: 2026-01-01 00:00:00 UTC
AXES = {
    "boards": [2, 4, 8, 12, 14],
    "cameras": [1, 2, 3, 4],
    "size": ["320x240", "480x360", "640x480"],
    "learners": [1, 2, 4, 8],
}
QUICK = {"boards": [2, 14], "cameras": [1, 4], "size": ["320x240", "640x480"], "learners": [1, 4]}
LEARNER_BOARDS = 8  # boards of the world on the learners axis
STREAM_AXES = ("cameras", "size")  # axes also measured with a client reading every frame
# CAN 2.0A data frame of 8 bytes: SOF 1, ID 11, RTR/IDE/r0 3, DLC 4, data 64, CRC 15 (98 stuffable bits), CRC
# delimiter 1, ACK 2, EOF 7, interframe space 3 = 111 bits; a stuff bit after every 5 equal bits adds up to
# (98 - 1) // 4 = 24 more (135).
FRAME_BITS = (111, 135)
BITRATE = 1_000_000
POSITION_HZ = 200.0  # a board's POSITION broadcasts (drivers/can/protocol.py POSITION_PERIOD, 5 ms)
STATUS_HZ = 0.2  # and its STATUS, every 5 s (drivers/can/card.py STATUS_PERIOD) beside changes
CAMERA_HZ = 30.0


# ---------------------------------------------------------------- the world


def build(robot_cfg: RobotConfig, sim: SimConfig) -> mujoco.MjModel:
    """James with, for every joint of the robot config James lacks, a link on a hinge of that name behind the
    torso (position actuator as the arm's), out of the cameras' view."""
    import mujoco

    from sim_bridge.models import james

    xml = james.mjcf(robot_cfg, sim)
    extra = [j.name for part in robot_cfg.can.parts.values() for j in part.joints if j.name not in james.JOINT_RANGES]
    bodies, actuators = [], []
    for i, name in enumerate(extra):
        link = '<geom type="capsule" fromto="0 0 0 0 0 -0.12" size="0.02" mass="0.3"/>'
        bodies.append(
            f'<body name="{name}_link" pos="-0.4 {0.06 * i - 0.7:.3f} 0.2" gravcomp="1">'
            f'<joint name="{name}" axis="0 1 0" range="-90 90" armature="0.01" damping="0.05"/>{link}</body>'
        )
        actuators.append(f'<position name="{name}" joint="{name}" kp="{james.ARM_KP}" kv="{james.ARM_KV}"/>')
    xml = xml.replace("  </worldbody>", "\n".join(bodies) + "\n  </worldbody>")
    xml = xml.replace("  </actuator>", "\n".join(actuators) + "\n  </actuator>")
    return mujoco.MjModel.from_xml_string(xml)


@dataclass(frozen=True)
class Point:
    """One world and its clients."""

    axis: str
    boards: int = 2
    cameras: int = 1
    width: int = 320
    height: int = 240
    learners: int = 1

    @property
    def value(self) -> str:
        return {
            "boards": str(self.boards),
            "cameras": str(self.cameras),
            "size": f"{self.width}x{self.height}",
            "learners": str(self.learners),
        }[self.axis]


def point(axis: str, value: int | str) -> Point:
    if axis == "size":
        w, h = map(int, str(value).split("x"))
        return Point(axis, width=w, height=h)
    if axis == "learners":
        return Point(axis, boards=LEARNER_BOARDS, learners=int(value))
    return Point(axis, **{axis: int(value)})


def free_port() -> int:
    from drivers.zenoh_session import free_tcp_endpoint

    return int(free_tcp_endpoint().rsplit(":", 1)[1])


def robot_yaml(pt: Point, transport: str, folder: Path) -> Path:
    """The point's robot config, written to `folder`: parts p1..pL, the boards shared out between them."""
    arm = [
        {"name": "r_shoulder_pitch", "board": 1, "channel": 0, "min": -60.0, "max": 0.0, "home": -30.0},
        {"name": "r_shoulder_yaw", "board": 1, "channel": 1, "min": -37.0, "max": 45.0, "home": 0.0},
        {"name": "r_shoulder_roll", "board": 2, "channel": 0, "ticks_per_deg": -11.375, "min": 0.0, "max": 160.8},
        {"name": "r_elbow", "board": 2, "channel": 1, "min": 15.0, "max": 106.0, "home": 60.0},
    ]
    arm[2]["home"] = 20.0
    joints = {b: [j for j in arm if j["board"] == b] for b in (1, 2)}
    for b in range(3, pt.boards + 1):
        joints[b] = [{"name": f"b{b}_{c}", "board": b, "channel": c, "min": -45.0, "max": 45.0} for c in (0, 1)]
    share = pt.boards // pt.learners
    parts = {f"p{i + 1}": {"joints": [j for b in range(i * share + 1, (i + 1) * share + 1) for j in joints[b]]}
             for i in range(pt.learners)}  # fmt: skip
    channel = f"scale-{uuid.uuid4().hex[:8]}"
    bus = {"interface": "zenoh", "channel": channel, "port": free_port()} if transport == "zenoh" else None
    fx = 220.0 * pt.width / 320  # the same view at every size
    cfg = {
        "name": "scale",
        "driver": "sim_bridge.daemon:SimBridge",
        "can": {"bus": bus or {"interface": "local", "channel": channel}, "parts": parts},
        "cameras": {
            f"cam{k + 1}": {"width": pt.width, "height": pt.height, "fx": fx, "fy": fx, "rate_hz": CAMERA_HZ}
            for k in range(pt.cameras)
        },
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        "sim": {
            "model": "bench_scale:build",
            "timestep": 0.001,
            "realtime_factor": "max",
            "sync": "lockstep",
            "epoch": EPOCH,
            "clock_period_ms": 10,
        },
    }
    path = folder / f"scale-{pt.axis}-{pt.value}-{transport}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


# ---------------------------------------------------------------- a learner


def learner(cfg: RobotConfig, part: str, seed: int, commands, reply, session=None, zenoh=None, prof=None) -> None:
    """Connect a RobotClient, activate `part`, answer "ready", then for each (steps, stream) of `commands` run
    that many steps and answer (wall s, robot s). Runs in the thread that made the client (its clock's
    participant)."""
    from drivers.camera import frames_after
    from drivers.robot_client import RobotClient

    client = RobotClient(cfg, session=session, zenoh=zenoh)
    try:
        client.connect().configure([part]).activate([part])
        mc, clock, t = client.motion(part), client.clock, client.timeouts
        cams = [client.camera(n) for n in cfg.cameras]
        lo = np.array([j.min for j in cfg.can.parts[part].joints])
        hi = np.array([j.max for j in cfg.can.parts[part].joints])
        rng = np.random.default_rng(seed)
        reply("ready")
        for steps, stream in commands:
            if prof is not None:
                prof.enable()
            w0, start, late = time.perf_counter(), clock.now(), clock.barrier_timeouts
            for _ in range(steps):
                q = mc.encoders()[0]
                t0 = clock.now()
                mc.position_move(np.clip(q + rng.uniform(-STEP_DEG, STEP_DEG, len(q)), lo, hi))
                if stream:
                    seen = t0
                    while seen < t0 + DT:
                        seen = min(f.stamp for f in frames_after(cams, seen, t.frame))
                else:
                    clock.sleep_until(t0 + DT, timeout=t.clock)
                done = mc.wait_motion_done(t.motion, poll=MOTION_POLL)
                frames_after(cams, done, t.frame)
            # Every learner of the world waits to the same robot time: one that stopped waiting would hold it.
            end = clock.sleep_until(start + steps * (DT + SLACK), timeout=t.clock)
            if prof is not None:
                prof.disable()
            reply((time.perf_counter() - w0, end - start, clock.barrier_timeouts - late))
    finally:
        client.close()


class ThreadLearner:
    """A learner in a thread of this process, on the world's session."""

    def __init__(self, cfg: RobotConfig, part: str, seed: int, session, prof=None):
        self._cmd: queue.Queue = queue.Queue()
        self._out: queue.Queue = queue.Queue()

        def run() -> None:
            try:
                learner(cfg, part, seed, iter(self._cmd.get, None), self._out.put, session=session, prof=prof)
            except BaseException as e:  # noqa: BLE001 - handed to the main thread, which raises it
                self._out.put(e)

        self._thread = threading.Thread(target=run, name=f"learner-{part}", daemon=True)
        self._thread.start()

    def send(self, steps: int, stream: bool) -> None:
        self._cmd.put((steps, stream))

    def answer(self, timeout: float):
        try:
            got = self._out.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"{self._thread.name} gave no answer within {timeout:g} s") from None
        if isinstance(got, BaseException):
            raise RuntimeError(f"{self._thread.name}: {got!r}") from got
        return got

    def close(self) -> None:
        self._cmd.put(None)
        self._thread.join(30)


class ProcessLearner:
    """A learner in a process of its own (this script, `--role learner`), connecting to the world over Zenoh."""

    def __init__(self, robot: Path, part: str, seed: int):
        argv = [sys.executable, __file__, "--role", "learner", "--robot", str(robot), "--part", part]
        self.proc = subprocess.Popen([*argv, "--seed", str(seed)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)  # fmt: skip
        self.part = part

    def send(self, steps: int, stream: bool) -> None:
        self.proc.stdin.write(f"{steps} {int(stream)}\n")
        self.proc.stdin.flush()

    def answer(self, timeout: float):
        if not select.select([self.proc.stdout], [], [], timeout)[0]:
            raise TimeoutError(f"learner {self.part} gave no answer within {timeout:g} s")
        line = self.proc.stdout.readline().split()
        if not line:
            raise RuntimeError(f"learner {self.part} exited with {self.proc.wait()}")
        return "ready" if line == ["ready"] else (float(line[0]), float(line[1]), int(line[2]))

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError):
            self.proc.stdin.close()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def learner_process(robot: str, part: str, seed: int) -> None:
    """`--role learner`: commands "STEPS STREAM" on stdin, one answer line each."""
    from drivers.robot import load_robot
    from drivers.zenoh_session import ZenohConfig

    cfg = load_robot(robot)
    commands = ((int(a), bool(int(b))) for a, b in (line.split() for line in sys.stdin))

    def reply(r) -> None:
        print("ready" if r == "ready" else f"{r[0]:.6f} {r[1]:.6f} {r[2]}", flush=True)

    learner(cfg, part, seed, commands, reply, zenoh=ZenohConfig(connect=list(cfg.zenoh.listen)))


# ---------------------------------------------------------------- a point


@dataclass
class Result:
    point: Point
    transport: str
    step: float  # median wall s per robot s, learners taking one frame per camera per step
    stream: float | None  # the same, a learner reading every frame
    can_fps: float | None  # CAN frames per robot s the cards sent (in process only)
    load: tuple[float, float]  # 1-min load average before and after
    others: float  # CPU cores busy with other processes than this benchmark's meanwhile
    runs: dict[str, list[float]] = field(default_factory=dict)
    cpu: dict[str, tuple[float, float]] = field(default_factory=dict)  # per mode: (world, learners) CPU s / robot s
    late: dict[str, int] = field(default_factory=dict)  # per mode: ticks applied after the barrier timeout


def measure(learners: list, steps: int, stream: bool, timeout: float) -> tuple[float, float, int]:
    """One run of `steps` on every learner at once: (wall s until the last answered, robot s, lockstep ticks
    applied after the 1 s barrier timeout, summed over the learners)."""
    w0 = time.perf_counter()
    for lr in learners:
        lr.send(steps, stream)
    answers = [lr.answer(timeout) for lr in learners]
    return time.perf_counter() - w0, max(a[1] for a in answers), sum(a[2] for a in answers)


def cpu_seconds(pid: int | str = "self", tid: int | None = None) -> float:
    """User + system CPU s of a process (all its threads) or, with `tid`, of one of its threads."""
    path = f"/proc/{pid}/task/{tid}/stat" if tid is not None else f"/proc/{pid}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_point(pt: Point, transport: str, args: argparse.Namespace, folder: Path, prof: dict | None = None) -> Result:
    from drivers.robot import load_robot

    path = robot_yaml(pt, transport, folder)
    cfg = load_robot(path)
    load0, cpu0 = os.getloadavg()[0], cpu_use()
    modes = [False, True] if pt.axis in STREAM_AXES and not args.no_stream else [False]
    timeout = 120.0 + 20 * args.seconds * pt.learners
    with contextlib.ExitStack() as stack:
        bridge = None
        if transport == "inproc":
            from drivers.zenoh_session import ZenohConfig, open_session
            from sim_bridge.daemon import SimBridge

            session = open_session(ZenohConfig())
            stack.callback(session.close)
            bridge = SimBridge(cfg, session=session)
            if prof is not None:
                world_loop = bridge._run  # the world thread's target: profiled where it runs
                bridge._run = lambda: prof["world"].runcall(world_loop)
            stack.enter_context(bridge)
            learners = [
                ThreadLearner(cfg, p, i, session, prof["learner"] if prof and i == 0 else None)
                for i, p in enumerate(cfg.can.parts)
            ]
        else:
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOOLS), str(ROOT)])}
            log = (folder / path.name).with_suffix(".log").open("w")
            stack.callback(log.close)
            sim = subprocess.Popen([sys.executable, "-m", "confsm.cli", "sim", str(path)], cwd=folder, env=env,
                                   stdout=log, stderr=log)  # fmt: skip
            stack.callback(lambda: (sim.terminate(), sim.wait(30)))
            learners = [ProcessLearner(path, p, i) for i, p in enumerate(cfg.can.parts)]
        for lr in learners:
            stack.callback(lr.close)
        for lr in learners:
            lr.answer(timeout)  # ready
        res = Result(pt, transport, 0.0, None, None, (load0, 0.0), 0.0)
        measure(learners, 1, False, timeout)  # warm-up, not counted: first renders, first moves
        frames0, robot0 = (bridge.rack.frames_sent, bridge.world.time) if bridge else (0, 0.0)
        if bridge is not None:  # the world thread, and the rest of this process (learners, buses, Zenoh)
            world = lambda: cpu_seconds(tid=bridge._thread.native_id)  # noqa: E731
            ours = lambda: cpu_seconds() - world()  # noqa: E731
        else:
            world = lambda: cpu_seconds(sim.pid)  # noqa: E731
            ours = lambda: sum(cpu_seconds(lr.proc.pid) for lr in learners)  # noqa: E731
        for stream in modes:
            key = "stream" if stream else "step"
            res.runs[key], res.late[key], robot_s = [], 0, 0.0
            c0 = (world(), ours())
            for _ in range(args.repeats):
                wall, robot, late = measure(learners, args.seconds, stream, timeout)
                res.runs[key].append(wall / robot)
                res.late[key] += late
                robot_s += robot
            res.cpu[key] = ((world() - c0[0]) / robot_s, (ours() - c0[1]) / robot_s)
        if bridge is not None:
            res.can_fps = (bridge.rack.frames_sent - frames0) / (bridge.world.time - robot0)
    res.step = statistics.median(res.runs["step"])
    res.stream = statistics.median(res.runs["stream"]) if "stream" in res.runs else None
    res.load = (load0, os.getloadavg()[0])
    res.others = others_busy(cpu0, cpu_use())
    return res


def cpu_use() -> tuple[float, float, float]:
    """(wall s, CPU s the machine was busy, CPU s of this process and its waited-for children), now."""
    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    busy = (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # all but idle and iowait
    mine = sum(resource.getrusage(who).ru_utime + resource.getrusage(who).ru_stime
               for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))  # fmt: skip
    return time.monotonic(), busy, mine


def others_busy(before: tuple[float, float, float], after: tuple[float, float, float]) -> float:
    """CPU cores other processes kept busy between two `cpu_use` (the 1-min load average counts ours too)."""
    wall, busy, mine = (b - a for a, b in zip(before, after, strict=True))
    return max(0.0, busy - mine) / wall if wall > 0 else 0.0


# ---------------------------------------------------------------- the physical limits


def zenoh_throughput(w: int, h: int, seconds: float) -> float:
    """Bytes/s a subscriber here receives from a bare Zenoh put loop of w*h*3-byte payloads in another process."""
    from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    session = open_session(ZenohConfig(listen=[ep]))
    got = {"n": 0, "first": 0.0, "last": 0.0}

    def on_sample(sample) -> None:
        sample.payload.to_bytes()  # what a consumer of the pixels must do at least
        now = time.perf_counter()
        if got["n"] == 0:
            got["first"] = now
        got["n"], got["last"] = got["n"] + 1, now

    sub = session.declare_subscriber("scale/bare", on_sample)
    try:
        argv = [sys.executable, __file__, "--role", "put", "--endpoint", ep, "--size", f"{w}x{h}"]
        subprocess.run([*argv, "--zenoh-seconds", str(seconds)], check=True, timeout=60 + seconds)
        time.sleep(0.3)  # the last payloads drain
    finally:
        sub.undeclare()
        session.close()
    span = got["last"] - got["first"]
    return (got["n"] - 1) * w * h * 3 / span if got["n"] > 1 and span > 0 else 0.0


def put_process(endpoint: str, size: str, seconds: float) -> None:
    """`--role put`: put w*h*3-byte payloads on `scale/bare` as fast as possible for `seconds`."""
    import zenoh

    from drivers.zenoh_session import ZenohConfig, open_session

    w, h = map(int, size.split("x"))
    session = open_session(ZenohConfig(connect=[endpoint]))
    try:
        pub = session.declare_publisher("scale/bare", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        payload = bytes(w * h * 3)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub.put(payload)
        pub.undeclare()
    finally:
        session.close()


def can_lines(boards: list[int]) -> list[str]:
    per_board = POSITION_HZ + STATUS_HZ
    lo, hi = (BITRATE / b for b in reversed(FRAME_BITS))
    out = [
        f"CAN at {BITRATE / 1e6:g} Mbit/s: an 8-byte standard frame is {FRAME_BITS[0]} bits, {FRAME_BITS[1]} with "
        f"worst-case stuffing: {lo:,.0f}-{hi:,.0f} frames/s. A board sends {per_board:g} frames/s (POSITION "
        f"every 5 ms, STATUS every 5 s) before any command or reply.",
        "",
        "| boards | frames/s needed | bus load (no stuffing - worst) | 1 Mbit/s buses needed |",
        "|---:|---:|---:|---:|",
    ]
    for n in boards:
        fps = n * per_board
        buses = max(-(-n // 14), -(-fps // lo))  # 14 board addresses per bus, and the bandwidth
        out.append(f"| {n} | {fps:,.0f} | {fps / hi:.0%} - {fps / lo:.0%} | {buses:.0f} |")
    return out


def camera_lines(sizes: list[str], cameras: list[int], seconds: float) -> list[str]:
    rates = {}
    for s in sizes:
        w, h = map(int, s.split("x"))
        progress(f"zenoh throughput {s}: bare put loop between two processes, {seconds:g} s")
        rates[s] = zenoh_throughput(w, h, seconds)
    out = [
        f"Cameras at {CAMERA_HZ:g} fps (w x h x 3 bytes a frame) against a bare Zenoh put loop between two processes "
        "over loopback TCP, measured now:",
        "",
        "| size | cameras | MB/s needed | Zenoh MB/s measured | share |",
        "|---|---:|---:|---:|---:|",
    ]
    for s in sizes:
        w, h = map(int, s.split("x"))
        for n in cameras:
            need = n * w * h * 3 * CAMERA_HZ
            out.append(f"| {s} | {n} | {need / 1e6:.1f} | {rates[s] / 1e6:.0f} | {need / rates[s]:.0%} |")
    return out


# ---------------------------------------------------------------- output


def progress(line: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {line}", file=sys.stderr, flush=True)


def machine_lines() -> list[str]:
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines()
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo if ln.startswith("model name")), "unknown")
    return [f"machine: {os.cpu_count()} CPUs ({len(os.sched_getaffinity(0))} usable), {model}; "
            f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"]  # fmt: skip


def table_lines(axis: str, results: list[Result]) -> list[str]:
    """One row per point: wall s / robot s, then CPU s / robot s of the world (thread or process) and of the
    learners' side (in process: the rest of the process), and the lockstep ticks applied late, per client mode."""
    modes = ["step", "stream"] if any(r.stream is not None for r in results) else ["step"]
    names = {"step": "", "stream": "streaming: "}
    head = f"| {axis} | transport |" + "".join(
        f" {names[m]}wall s / robot s | {names[m]}CPU world, learners | {names[m]}late ticks |" for m in modes
    )
    head += " CAN frames / robot s | load 1 min | other processes (cores) |"
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        row = f"| {r.point.value} | {r.transport} |"
        for m in modes:
            wall = r.step if m == "step" else r.stream
            w, lr = r.cpu[m]
            row += f" {wall:.3f} | {w:.3f}, {lr:.3f} | {r.late[m]} |"
        row += f" {r.can_fps:,.0f} |" if r.can_fps is not None else " - |"
        out.append(row + f" {r.load[0]:.2f}-{r.load[1]:.2f} | {r.others:.2f} |")
    return out


def profile_point(spec: str, args: argparse.Namespace, folder: Path) -> None:
    axis, _, value = spec.partition("=")
    if axis not in AXES:
        raise SystemExit(f"bench_scale: --profile {spec}: AXIS=VALUE with AXIS one of {sorted(AXES)}")
    prof = {"world": cProfile.Profile(), "learner": cProfile.Profile()}
    pt = point(axis, value)
    r = run_point(pt, "inproc", args, folder, prof)
    print(f"profile of {axis}={value} in process: wall s / robot s {r.step:.3f}")
    for name, p in prof.items():
        buf = io.StringIO()
        pstats.Stats(p, stream=buf).sort_stats("tottime").print_stats(18)
        print(f"--- {name} thread(s), by own time")
        print("\n".join(ln for ln in buf.getvalue().splitlines() if ln.strip())[:6000])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two values per axis, 1 step, 1 repeat (under a minute)")
    ap.add_argument("--seconds", type=int, default=3, help="learner steps (robot s) per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per point (median printed)")
    ap.add_argument("--only", default=",".join(AXES), help=f"axes, comma separated (of {','.join(AXES)})")
    ap.add_argument("--transports", default="inproc,zenoh", help="inproc (confsm run), zenoh (confsm sim + learn)")
    ap.add_argument("--no-stream", action="store_true", help="skip the clients reading every frame")
    ap.add_argument("--zenoh-seconds", type=float, default=2.0, help="wall s of each bare Zenoh put loop")
    ap.add_argument("--profile", metavar="AXIS=VALUE", help="profile one in-process point instead of the table")
    ap.add_argument("--role", choices=["main", "learner", "put"], default="main", help=argparse.SUPPRESS)
    ap.add_argument("--robot", help=argparse.SUPPRESS)
    ap.add_argument("--part", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "learner":
        learner_process(args.robot, args.part, args.seed)
        return 0
    if args.role == "put":
        put_process(args.endpoint, args.size, args.zenoh_seconds)
        return 0
    axes = QUICK if args.quick else AXES
    if args.quick:
        args.seconds, args.repeats, args.zenoh_seconds = 1, 1, 0.5
    only = args.only.split(",")
    if unknown := sorted(set(only) - set(AXES)):
        raise SystemExit(f"bench_scale: --only {unknown[0]}: one of {','.join(AXES)}")
    transports = args.transports.split(",")
    if unknown := sorted(set(transports) - {"inproc", "zenoh"}):
        raise SystemExit(f"bench_scale: --transports {unknown[0]}: inproc or zenoh")
    with tempfile.TemporaryDirectory(prefix="bench_scale-") as tmp:
        if args.profile:
            profile_point(args.profile, args, Path(tmp))
            return 0
        lines = [*machine_lines(), f"command: {' '.join(['tools/bench_scale.py', *(argv or sys.argv[1:])])}", ""]
        lines += [f"{args.repeats} runs of {args.seconds} learner steps (dt {DT:g} robot s) per point, median", ""]
        t_start = time.perf_counter()
        for axis in only:
            results = []
            for value in axes[axis]:
                pt = point(axis, value)
                for transport in transports:
                    r = run_point(pt, transport, args, Path(tmp))
                    stream = f", streaming {r.stream:.3f}" if r.stream is not None else ""
                    cpu = ", ".join(f"{m} {w:.3f}, {lr:.3f}" for m, (w, lr) in r.cpu.items())
                    stream += f"; CPU s / robot s world, learners: {cpu}; late ticks {sum(r.late.values())}"
                    runs = ", ".join(f"{x:.3f}" for v in r.runs.values() for x in v)
                    load = f"load {r.load[0]:.2f}-{r.load[1]:.2f}, other processes {r.others:.2f} cores"
                    progress(f"{axis}={pt.value} {transport}: wall/robot {r.step:.3f}{stream} (runs {runs}; {load})")
                    results.append(r)
            lines += [f"### {axis}", "", *table_lines(axis, results), ""]
        lines += [*can_lines(AXES["boards"] + [20, 24]), ""]
        lines += [*camera_lines(axes["size"], axes["cameras"], args.zenoh_seconds), ""]
        lines.append(f"{time.perf_counter() - t_start:.0f} s in all; {machine_lines()[0]}")
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
