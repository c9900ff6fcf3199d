"""Helpers for tests that put the cards in another process or the bus in a private network namespace."""

from __future__ import annotations

import ctypes
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import can
import yaml

from drivers.can.config import JointConfig
from drivers.can.zenoh_bus import rendezvous_port
from drivers.config import to_dict

ROOT = Path(__file__).resolve().parents[1]
WAIT = 20.0  # generous bound on any wait: the CI machine has 2 busy cores
T = TypeVar("T")


def free_zenoh_channel(prefix: str = "t") -> str:
    """A fresh channel name whose rendezvous port is free right now (tests never share a port).

    It ends in letters: log writers read a channel name's trailing number as a channel index
    (python-can's BLF writer fails on one above 65534).
    """
    while True:
        channel = f"{uuid.uuid4().hex[:12]}-{prefix}"
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", rendezvous_port(channel)))
            except OSError:
                continue
        return channel


def write_robot(path: Path, bus: dict[str, Any], joints: list[JointConfig]) -> Path:
    robot = {"name": "testbot", "can": {"bus": bus, "parts": {"arm": {"joints": [to_dict(j) for j in joints]}}}}
    path.write_text(yaml.safe_dump(robot))
    return path


def readline(proc: subprocess.Popen, timeout: float = WAIT) -> str:
    """The next stdout line of `proc`, or '' if none comes within `timeout` or it exits. A reader thread
    takes the lines (a `select` on the pipe misses lines already in the text stream's buffer)."""
    lines = getattr(proc, "_lines", None)
    if lines is None:
        lines = proc._lines = queue.Queue()

        def read() -> None:
            try:
                for line in proc.stdout:
                    lines.put(line)
            except (ValueError, OSError):  # the stream was closed under us (`stop_process`)
                pass
            lines.put("")

        threading.Thread(target=read, daemon=True).start()
    try:
        line = lines.get(timeout=timeout)
    except queue.Empty:
        return ""
    if line == "":
        lines.put("")  # at the end it stays at the end
    return line


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT) -> int:
    """Signal `proc`, wait for it, kill it if it lingers; its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(WAIT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(WAIT)
    for stream in (proc.stdin, proc.stdout):
        if stream is not None:
            stream.close()
    return proc.returncode


class CardServer:
    """`python -m drivers.can.card_server` on a temp robot config, in its own process."""

    def __init__(self, tmp: Path, bus: dict[str, Any], joints: list[JointConfig], backend: str = "ideal"):
        self.robot = write_robot(tmp / "robot.yaml", bus, joints)
        self.stderr_path = tmp / "card_server.stderr"
        self.backend = backend
        self.proc: subprocess.Popen | None = None

    def start(self) -> CardServer:
        cmd = [sys.executable, "-m", "drivers.can.card_server", str(self.robot), "--backend", self.backend]
        with open(self.stderr_path, "w") as err:
            self.proc = subprocess.Popen(
                cmd, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True
            )
        if readline(self.proc).strip() != "ready":
            self.stop()
            raise RuntimeError(f"card server did not get ready: {self.stderr_path.read_text()}")
        return self

    def inject_fault(self, joint: JointConfig, bits: int) -> None:
        self.proc.stdin.write(f"fault {joint.board} {joint.channel} {int(bits)}\n")
        self.proc.stdin.flush()

    def stop(self) -> int:
        return stop_process(self.proc) if self.proc is not None else 0


def wait_for_frame(bus: can.BusABC, timeout: float = WAIT) -> can.Message:
    """The first frame `bus` receives (the cards broadcast every 5 ms once they are up)."""
    msg = bus.recv(timeout)
    if msg is None:
        raise RuntimeError(f"no frame on {bus.channel_info} within {timeout} s")
    return msg


CLONE_NEWNET = 0x40000000
NETNS_SETUP = "ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo"


def netns_unavailable() -> str | None:
    """Why this machine cannot make a private network namespace, or None if it can."""
    if sys.platform != "linux":
        return "private network namespaces need Linux"
    try:
        out = subprocess.run(["unshare", "-n", "sh", "-c", NETNS_SETUP], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"`unshare -n` cannot run here: {e}"
    if out.returncode != 0:
        return f"`unshare -n` is not permitted here: {out.stderr.strip()}"
    return None


def in_private_netns(fn: Callable[[], T]) -> T:
    """Run `fn` on a thread moved into a new network namespace with a multicast-ready loopback.

    Namespaces are per thread on Linux: sockets `fn` opens and processes it starts live in the
    new namespace (and stay there), while the rest of this process keeps the machine's network.
    """
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.unshare(CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"unshare(CLONE_NEWNET): {os.strerror(ctypes.get_errno())}")
            subprocess.run(["sh", "-c", NETNS_SETUP], check=True, capture_output=True, timeout=30)
            result["value"] = fn()
        except BaseException as e:
            result["error"] = e

    t = threading.Thread(target=run, name="netns")
    t.start()
    t.join()
    if "error" in result:
        raise result["error"]
    return result["value"]


def wait_until(pred: Callable[[], bool], what: str, timeout: float = WAIT, poll: float = 0.01) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll)
