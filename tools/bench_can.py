"""Benchmark the CAN transports: lossless throughput and command latency, next to a real 1 Mbit/s bus.

    .venv/bin/python tools/bench_can.py [--transports local virtual zenoh router] [--router] [--duration 1.0]
        [--samples 200]

Throughput: 8-byte standard frames, offered at fixed rates in 1 ms bursts (as a card rack
sends) for `--duration` seconds each, then unpaced (as fast as the sender goes, bounded
count). `local` (this project's in-process bus) and `virtual` (python-can's): sender and receiver
threads in one process. `zenoh`: the receiver in a second process, given only the channel. Frames
go one `send` at a time and, where the bus declares it (`local`, `zenoh`), each 1 ms burst as one
`send_many`. `router` (or `--router`): the same as `zenoh`, but both ends are Zenoh
clients of a router process on loopback (`mode: client`, as in docs/deployment.md), so every frame
takes the router hop. A run is lossless when every frame arrives, in order; a rate is
sustained when it is lossless and the sender kept to within 5 % of it.

Latency: emulated cards (a rack thread for `local` and `virtual`, `python -m drivers.can.card_server`
in another process for `zenoh`); the host sends, on a raw bus, a GET_ENCODER_POSITION query
(time to its reply) and a POSITION_MOVE (time to the first POSITION broadcast that moved
toward the target: up to one 5 ms broadcast period of it is the card's schedule, not the bus).

Figures depend on what else the machine is doing: they are not a test.
"""

from __future__ import annotations

import argparse
import json
import queue
import random
import selectors
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import yaml

from drivers.can import protocol as p
from drivers.can.bus import BurstSender, make_bus
from drivers.can.card import cards_for
from drivers.can.config import JointConfig
from drivers.can.rack import CardRack
from drivers.config import to_dict

ROOT = Path(__file__).resolve().parents[1]
# 8-byte standard frames at 1 Mbit/s: 135 bits with worst-case stuffing, 111 without.
PHYS_MIN, PHYS_MAX = 1e6 / 135, 1e6 / 111
RATES = (2_000, 5_000, 9_009, 20_000, 40_000, 80_000)
UNPACED_FRAMES = 100_000
DATA, START, END, PING, PONG = 0x100, 0x7E0, 0x7E1, 0x7F0, 0x7F1
WAIT = 30.0
IN_PROCESS = ("local", "virtual")  # transports whose two ends are threads of this process
JOINT = JointConfig("bench", board=1, channel=0, ticks_per_deg=11.375, min=-90.0, max=90.0, ref_speed=90.0)


# ---------------------------------------------------------------- throughput


class RunCounter:
    """Counts one run's DATA frames between its START and END markers; the summary at END."""

    def __init__(self) -> None:
        self.run = -1

    def feed(self, msg: can.Message) -> dict | None:
        aid = msg.arbitration_id
        if aid == DATA:
            run, seq = struct.unpack_from("<II", msg.data)
            if run == self.run:
                self.in_order &= seq == self.received
                self.received += 1
                self.last = time.perf_counter()
                if self.first is None:
                    self.first = self.last
        elif aid == START:
            self.run, self.expected = struct.unpack_from("<II", msg.data)
            self.received, self.in_order, self.first, self.last = 0, True, None, None
        elif aid == END and struct.unpack_from("<I", msg.data)[0] == self.run:
            span = (self.last - self.first) if self.first is not None else 0.0
            return {
                "run": self.run,
                "expected": self.expected,
                "received": self.received,
                "in_order": self.in_order,
                "rx_rate": (self.received - 1) / span if span > 0 else 0.0,
            }
        return None


def start_router() -> tuple[subprocess.Popen, str]:
    """A plain Zenoh router in a process of its own on a free loopback port: (process, endpoint)."""
    from zenoh_router import start_router as start

    from drivers.zenoh_session import free_tcp_endpoint

    ep = free_tcp_endpoint()
    return start(ep), ep


def bus_config(transport: str, channel: str, router: str | None = None) -> dict:
    cfg = {"interface": transport if transport in IN_PROCESS else "zenoh", "channel": channel}
    if router is not None:
        cfg["zenoh_config"] = json.dumps({"mode": "client", "connect": {"endpoints": [router]}})
    return cfg


def receiver_main(channel: str, router: str | None = None) -> None:
    """The zenoh receiving process: `bench_can.py --receiver CHANNEL`; one JSON line per run."""
    bus = make_bus(bus_config("zenoh", channel, router))
    counter = RunCounter()
    try:
        print("ready", flush=True)
        while True:
            msg = bus.recv(WAIT)
            if msg is None:
                return
            if msg.arbitration_id == PING:
                bus.send(can.Message(arbitration_id=PONG, is_extended_id=False))
            elif (summary := counter.feed(msg)) is not None:
                summary["overruns"] = bus.rx_overruns
                print(json.dumps(summary), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()


def readline(proc: subprocess.Popen) -> str:
    """The next stdout line of `proc`; RuntimeError if none comes within WAIT."""
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(WAIT):
            raise RuntimeError(f"no output from {proc.args} within {WAIT} s")
    return proc.stdout.readline()


def marker(aid: int, *values: int) -> can.Message:
    return can.Message(arbitration_id=aid, data=struct.pack(f"<{len(values)}I", *values), is_extended_id=False)


def offer(send: Callable[[list[can.Message]], None], run: int, n: int, rate: float | None) -> float:
    """Send `n` DATA frames at `rate` (in 1 ms bursts; None: as fast as possible); the achieved rate."""
    frames = [marker(DATA, run, i) for i in range(n)]
    send([marker(START, run, n)])
    t0 = time.perf_counter()
    sent, tick = 0, 0
    while sent < n:
        tick += 1
        due = n if rate is None else min(n, int(tick * rate / 1000))
        step = 64 if rate is None else due - sent
        send(frames[sent : sent + step])
        sent += step
        if rate is not None and (slack := t0 + tick / 1000 - time.perf_counter()) > 0:
            time.sleep(slack)
    achieved = n / (time.perf_counter() - t0)
    send([marker(END, run)])
    return achieved


def sync(bus: can.BusABC) -> None:
    deadline = time.monotonic() + WAIT
    while (msg := bus.recv(0.05)) is None or msg.arbitration_id != PONG:
        if time.monotonic() > deadline:
            raise RuntimeError("the receiving process never answered")
        bus.send(can.Message(arbitration_id=PING, is_extended_id=False))
    while bus.recv(0.05) is not None:
        pass


def modes(bus: can.BusABC) -> list[tuple[str, Callable[[list[can.Message]], None]]]:
    """How a burst goes out: one `send` per frame, and one `send_many` where the bus declares it."""
    out = [("send", lambda batch: [bus.send(m) for m in batch])]
    return [*out, ("send_many", bus.send_many)] if isinstance(bus, BurstSender) else out


def throughput(transport: str, duration: float) -> list[tuple[str, float | None, float, dict]]:
    """Rows of (mode, offered, achieved, receiver summary)."""
    rows = []
    channel = f"bench-{uuid.uuid4().hex[:12]}"
    if transport in IN_PROCESS:
        tx, rx = make_bus(bus_config(transport, channel)), make_bus(bus_config(transport, channel))
        results: queue.Queue[dict] = queue.Queue()
        stop = threading.Event()

        def receive() -> None:
            counter = RunCounter()
            while not stop.is_set():
                msg = rx.recv(0.1)
                if msg is not None and (summary := counter.feed(msg)) is not None:
                    results.put(summary)

        thread = threading.Thread(target=receive, daemon=True)
        thread.start()
        try:
            run = 0
            for mode, send in modes(tx):
                for rate in (*RATES, None):
                    n = UNPACED_FRAMES if rate is None else int(rate * duration)
                    achieved = offer(send, run, n, rate)
                    rows.append((mode, rate, achieved, results.get(timeout=WAIT)))
                    run += 1
        finally:
            stop.set()
            thread.join(WAIT)
            tx.shutdown()
            rx.shutdown()
        return rows

    router, ep = start_router() if transport == "router" else (None, None)
    extra = ["--receiver-router", ep] if ep else []
    proc = subprocess.Popen(
        [sys.executable, __file__, "--receiver", channel, *extra], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    bus = None
    try:
        if readline(proc).strip() != "ready":
            raise RuntimeError("receiver did not start")
        bus = make_bus(bus_config(transport, channel, ep))
        sync(bus)
        run = 0
        for mode, send in modes(bus):
            for rate in (*RATES, None):
                n = UNPACED_FRAMES if rate is None else int(rate * duration)
                achieved = offer(send, run, n, rate)
                rows.append((mode, rate, achieved, json.loads(readline(proc))))
                run += 1
    finally:
        if bus is not None:
            bus.shutdown()
        proc.terminate()
        proc.wait(WAIT)
        if router is not None:
            router.terminate()
            router.wait(WAIT)
    return rows


# ---------------------------------------------------------------- latency


def wait_frame(bus: can.BusABC, pred: Callable[[can.Message], bool]) -> tuple[float, can.Message]:
    """(perf_counter time of arrival, frame) of the next frame satisfying `pred`."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None and pred(msg):
            return time.perf_counter(), msg
    raise RuntimeError("no answer from the card")


def position_of(msg: can.Message) -> int | None:
    cls, src, typ = p.parse_id(msg.arbitration_id)
    if cls == p.MsgClass.PERIODIC_MC and typ == p.Periodic.POSITION and src == JOINT.board:
        return p.decode_position(msg)[1 + JOINT.channel]
    return None


def moved_toward(start: int, target: int) -> Callable[[can.Message], bool]:
    sign = 1 if target > start else -1
    return lambda m: (x := position_of(m)) is not None and (x - start) * sign > 0


def latencies(bus: can.BusABC, samples: int, seed: int = 0) -> tuple[list[float], list[float]]:
    """(query -> reply, move -> first broadcast reflecting it) in seconds."""
    rng = random.Random(seed)
    reply_id = p.make_id(p.MsgClass.POLLING_MC, JOINT.board, p.HOST)
    amplitude = round(45 * JOINT.ticks_per_deg)
    bus.send(p.encode_request(JOINT.board, p.Cmd.SET_CONTROL_MODE, JOINT.channel, mode=p.ControlMode.POSITION))
    queries, moves = [], []

    def is_reply(msg: can.Message) -> bool:
        return msg.arbitration_id == reply_id and p.split_head(msg.data[0])[1] == p.Cmd.GET_ENCODER_POSITION

    for _ in range(samples):
        time.sleep(rng.uniform(0.005, 0.015))  # sample every phase of the cards' 1 ms and 5 ms schedules
        t0 = time.perf_counter()
        bus.send(p.encode_request(JOINT.board, p.Cmd.GET_ENCODER_POSITION, JOINT.channel))
        queries.append(wait_frame(bus, is_reply)[0] - t0)

        start = position_of(wait_frame(bus, lambda m: position_of(m) is not None)[1])
        time.sleep(rng.uniform(0.0, 0.005))  # anywhere in the 5 ms between two broadcasts
        while bus.recv(0) is not None:  # the joint rests: every broadcast holds `start`
            pass
        target = -amplitude if start > 0 else amplitude
        t0 = time.perf_counter()
        bus.send(p.encode_request(JOINT.board, p.Cmd.POSITION_MOVE, JOINT.channel, target=target, speed=32767))
        moves.append(wait_frame(bus, moved_toward(start, target))[0] - t0)
        wait_frame(bus, lambda m, target=target: position_of(m) == target)  # at rest before the next sample
    return queries, moves


def latency(transport: str, samples: int) -> tuple[list[float], list[float]]:
    channel = f"bench-{uuid.uuid4().hex[:12]}"
    router, ep = start_router() if transport == "router" else (None, None)
    try:
        return _latency(transport, channel, bus_config(transport, channel, ep), samples)
    finally:
        if router is not None:
            router.terminate()
            router.wait(WAIT)


def _latency(transport: str, channel: str, cfg: dict, samples: int) -> tuple[list[float], list[float]]:
    if transport in IN_PROCESS:
        cards_bus, host = make_bus(cfg), make_bus(cfg)
        rack = CardRack(cards_bus, cards_for([JOINT]))
        try:
            rack.start()
            return latencies(host, samples)
        finally:
            rack.stop()
            host.shutdown()
            cards_bus.shutdown()
    with tempfile.TemporaryDirectory() as tmp:
        robot = Path(tmp) / "robot.yaml"
        robot.write_text(
            yaml.safe_dump({"name": "bench", "can": {"bus": cfg, "parts": {"arm": {"joints": [to_dict(JOINT)]}}}})
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.can.card_server", str(robot)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            cwd=ROOT,
        )
        host = None
        try:
            if readline(proc).strip() != "ready":
                raise RuntimeError("card server did not start")
            host = make_bus(cfg)
            wait_frame(host, lambda m: True)
            return latencies(host, samples)
        finally:
            if host is not None:
                host.shutdown()
            proc.terminate()
            proc.wait(WAIT)


# ---------------------------------------------------------------- report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--transports", nargs="+", choices=[*IN_PROCESS, "zenoh", "router"], default=[*IN_PROCESS, "zenoh"])
    ap.add_argument("--router", action="store_true", help="also zenoh through a router (transport 'router')")
    ap.add_argument("--duration", type=float, default=1.0, help="seconds per offered rate")
    ap.add_argument("--samples", type=int, default=200, help="latency samples per transport")
    ap.add_argument("--receiver", metavar="CHANNEL", help=argparse.SUPPRESS)
    ap.add_argument("--receiver-router", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.receiver:
        receiver_main(args.receiver, args.receiver_router)
        return
    if args.router and "router" not in args.transports:
        args.transports.append("router")

    print(f"1 Mbit/s CAN, 8-byte standard frames: {PHYS_MIN:,.0f}-{PHYS_MAX:,.0f} frames/s (worst/no bit stuffing)")
    print(f"\nthroughput ({args.duration:g} s per rate; unpaced: {UNPACED_FRAMES:,} frames)")
    print(f"{'transport':<10} {'mode':<10} {'offered/s':>10} {'sent/s':>10} {'received/s':>10} {'frames':>8}  lossless")
    sustained = {}
    for transport in args.transports:
        for mode, rate, achieved, r in throughput(transport, args.duration):
            ok = r["received"] == r["expected"] and r["in_order"]
            offered = "unpaced" if rate is None else f"{rate:,}"
            lost = "" if ok else f"  ({r['expected'] - r['received']} lost, in order: {r['in_order']})"
            print(
                f"{transport:<10} {mode:<10} {offered:>10} {achieved:>10,.0f} {r['rx_rate']:>10,.0f} "
                f"{r['received']:>8,}  {'yes' if ok else 'NO'}{lost}"
            )
            key = f"{transport} {mode}"
            # Paced: the offered rate, if sender and receiver both kept to it. Unpaced: the slower of the two.
            if ok and rate is None:
                sustained[key] = max(sustained.get(key, 0.0), min(achieved, r["rx_rate"]))
            elif ok and min(achieved, r["rx_rate"]) >= 0.95 * rate:
                sustained[key] = max(sustained.get(key, 0.0), rate)
    print("\nsustained without loss (sender and receiver both keeping up, every frame in order):")
    for key, rate in sustained.items():
        print(f"  {key:<20} {rate:>10,.0f} frames/s  = {rate / PHYS_MAX:.1f}x the no-stuffing limit")

    print(f"\nlatency ({args.samples} samples each; ms)")
    print(f"{'transport':<10} {'query->reply p50':>17} {'p99':>7} {'move->broadcast p50':>20} {'p99':>7}")
    for transport in args.transports:
        q, m = (np.array(x) * 1e3 for x in latency(transport, args.samples))
        print(
            f"{transport:<10} {np.percentile(q, 50):>17.2f} {np.percentile(q, 99):>7.2f} "
            f"{np.percentile(m, 50):>20.2f} {np.percentile(m, 99):>7.2f}"
        )


if __name__ == "__main__":
    main()
