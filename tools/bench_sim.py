"""Benchmark the simulated robots: physics steps/s, render fps per camera, real-time factor of the whole daemon.

    .venv/bin/python tools/bench_sim.py [--robots james icub] [--seconds 5] [--cores 1]

For each robot: the bare world (physics only, 1 ms robot-time steps), each camera rendered
back to back, then the full `SimBridge` (cards on a virtual bus, cameras, clock, Zenoh in
process) unpaced (`realtime_factor: max`) with its cameras off (nobody subscribed, so
nothing is rendered), on (one subscriber per camera, every frame rendered), and as the
learner takes them (one frame per camera per robot second through on-demand subscribers,
so the simulator renders only those): free-running, and in lockstep (`sim.sync: lockstep`,
the embedded default: the world advances only while the client waits, to its deadline or
to the frame it waits for, as `confsm run` drives it). By default the process is pinned
to one core (`--cores 1`), Mesa's llvmpipe included. Figures depend on what else the
machine is doing: they are not a test.
"""

from __future__ import annotations

import argparse
import os
import time
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # as `python -m sim_bridge.daemon` renders (its RENDERING)

from drivers.camera import CameraInfo, CameraSubscriber, frames_after  # noqa: E402
from drivers.clock import Clock  # noqa: E402
from drivers.robot import RobotConfig, load_robot  # noqa: E402
from drivers.zenoh_session import ZenohConfig, open_session  # noqa: E402
from sim_bridge.daemon import SimBridge  # noqa: E402
from sim_bridge.world import World  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER_ROBOT_SECONDS = 600  # E x K = 20 x 30 steps of dt = 1 s (paper, Table III)


def bench_world(cfg: RobotConfig, seconds: float) -> None:
    with World(cfg) as w:
        substeps = max(1, round(1e-3 / w.sim.timestep))
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 2:
            for _ in range(1000):
                w.step_ms()
            n += 1000
        dt = time.perf_counter() - t0
        print(f"  physics only: {n / dt:,.0f} ms steps/s = {n * substeps / dt:,.0f} physics steps/s "
              f"(dt {w.sim.timestep * 1e3:g} ms), real-time factor {n / 1000 / dt:,.0f}")  # fmt: skip
        for cam in cfg.cameras:
            w.render(cam)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / 4:
                w.render(cam)
                n += 1
            print(f"  render {cam} {cfg.cameras[cam].width}x{cfg.cameras[cam].height}: "
                  f"{n / (time.perf_counter() - t0):,.0f} fps")  # fmt: skip


def bench_bridge(cfg: RobotConfig, seconds: float, cameras: str, lockstep: bool = False) -> float:
    """cameras: "off" (nobody subscribes), "on" (one subscriber per camera all along) or "learner" (one
    frame per camera per robot second, through on-demand subscribers, as the learner takes them);
    `lockstep`: the world runs in lockstep with this client (then cameras must be "learner")."""
    session = open_session(ZenohConfig())  # in process: no sockets
    subs = []
    try:
        bridge = SimBridge(cfg, session=session)
        with bridge, Clock(session, cfg.name) as clock:
            demand, sub_clock = cameras == "learner", clock if lockstep else None
            if cameras != "off":
                subs = [
                    CameraSubscriber(
                        session, cfg.name, n, on_demand=demand, clock=sub_clock, info=CameraInfo.from_config(cam)
                    )
                    for n, cam in cfg.cameras.items()
                ]
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if cameras == "learner":
                    t = clock.sleep_until(clock.now() + 1.0, timeout=seconds)
                    if lockstep:
                        frames_after(subs, t, timeout=seconds)  # all cameras in one stop, as the learner
                    else:
                        for sub in subs:
                            sub.frame_after(t, timeout=seconds)
                else:
                    time.sleep(0.05)
        s = bridge.stats
        frames = ", ".join(f"{n} {k}" for k, n in s.frames.items()) or "none"
        paper = PAPER_ROBOT_SECONDS / s.realtime_factor
        mode = "lockstep" if lockstep else "free"
        print(f"  bridge {mode:8s}, cameras {cameras:7s}: real-time factor {s.realtime_factor:5.1f} "
              f"({s.robot_time:.1f} robot s in {s.wall_time:.1f} wall s; frames published: {frames}); "
              f"paper-sized run ({PAPER_ROBOT_SECONDS} robot s) ~{paper:.0f} wall s")  # fmt: skip
        return s.realtime_factor
    finally:
        for sub in subs:
            sub.close()
        session.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["james", "icub"])
    ap.add_argument("--seconds", type=float, default=5.0, help="wall seconds per measurement")
    ap.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: no pinning)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="robot config override")
    args = ap.parse_args()
    if args.cores:
        cpus = sorted(os.sched_getaffinity(0))[: args.cores]
        os.sched_setaffinity(0, cpus)
        print(f"pinned to cores {cpus}")
    for robot in args.robots:
        overrides = [
            "sim.realtime_factor=max",
            f"can.bus.channel=bench-{uuid.uuid4().hex[:8]}",
            "can.bus.interface=virtual",
            *args.set,
        ]
        cfg = load_robot(ROOT / "configs" / "robots" / f"{robot}.yaml", overrides)
        n_cards = len({j.board for p in cfg.can.parts.values() for j in p.joints})
        rates = ", ".join(f"{k} {c.rate_hz:g} Hz" for k, c in cfg.cameras.items())
        print(f"{robot}: {n_cards} cards, cameras {rates} (robot time)")
        bench_world(cfg, args.seconds)
        for cameras in ("off", "on", "learner"):
            bench_bridge(cfg, args.seconds, cameras)
        lockstep = load_robot(ROOT / "configs" / "robots" / f"{robot}.yaml", [*overrides, "sim.sync=lockstep"])
        bench_bridge(lockstep, args.seconds, "learner", lockstep=True)


if __name__ == "__main__":
    main()
