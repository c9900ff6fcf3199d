"""Helpers shared by tests: `confsm` commands run as processes (what they say, what they store), a
simulated james to record or view, a learner driven through steps."""

from __future__ import annotations

import contextlib
import os
import queue
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.can.bus import make_bus
from drivers.robot import RobotConfig, load_robot
from drivers.zenoh_session import ZenohConfig, open_session

if TYPE_CHECKING:
    import can
    import zenoh

    from sim_bridge.daemon import SimBridge

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs" / "robots" / "james.yaml"


class Lines:
    """A process's merged stdout/stderr, line by line, with the wall time (s since its start) each arrived.

    `timeout` is the default bound of `wait_for` and `finish`."""

    def __init__(self, args: list[str], cwd: Path = ROOT, timeout: float = 120.0):
        env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
        self.timeout = timeout
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            args, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.q: queue.Queue[tuple[float, str]] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.q.put((time.monotonic() - self.t0, line.rstrip("\n")))

    def wait_for(self, text: str, timeout: float | None = None) -> tuple[float, str]:
        """(arrival time, line) of the next line containing `text`; AssertionError if none comes in time."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while time.monotonic() < deadline:
            try:
                t, line = self.q.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None and self.q.empty():
                    break
                continue
            self.seen.append(line)
            if text in line:
                return t, line
        raise AssertionError(f"{text!r} not seen; output: {self.seen[-40:]}")

    def finish(self, timeout: float | None = None) -> int:
        """Wait for the exit (killing the process if it lingers), take in the rest of its lines; its exit code."""
        try:
            rc = self.proc.wait(self.timeout if timeout is None else timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        time.sleep(0.2)  # the reader thread drains the pipe
        while not self.q.empty():
            self.seen.append(self.q.get()[1])
        return rc

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(30)


def confsm(*args: str, cwd: Path = ROOT, timeout: float = 120.0) -> Lines:
    """`python -m confsm.cli ARGS` as `Lines`."""
    return Lines([sys.executable, "-m", "confsm.cli", *args], cwd, timeout)


def store_rows(store: Path, columns: str) -> list[tuple]:
    """`columns` of every stored step, in order (read-only: the store may be in use); [] before there is one."""
    if not store.exists():
        return []
    con = sqlite3.connect(f"file:{store}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute(f"SELECT {columns} FROM samples ORDER BY id").fetchall()
    except sqlite3.OperationalError:  # the learner has not created the table yet
        return []
    finally:
        con.close()


@contextlib.contextmanager
def simulated_james(prefix: str, models: Path) -> Iterator[tuple[SimBridge, RobotConfig, zenoh.Session, can.BusABC]]:
    """A free-running simulated james at full speed on a fresh virtual CAN channel named `prefix`-..., its
    models cached in `models`; with a Zenoh session and a bus (keeping timestamps) on that channel to watch
    it. The bridge is stopped, the bus shut down and the session closed on the way out."""
    from sim_bridge.daemon import SimBridge

    channel = f"{prefix}-{uuid.uuid4().hex[:12]}"
    cfg = load_robot(
        JAMES,
        [f"can.bus.channel={channel}", "can.bus.interface=virtual", "sim.realtime_factor=max", "sim.sync=free",
         f"sim.cache_dir={models}"],
    )  # fmt: skip
    session = open_session(ZenohConfig())
    bus = make_bus({"interface": "virtual", "channel": channel, "preserve_timestamps": True})
    try:
        with SimBridge(cfg, session=session) as bridge:
            yield bridge, cfg, session, bus
    finally:
        bus.shutdown()
        session.close()


def explore(env, lr, n: int, learn_every: int = 0) -> None:
    """`n` steps of epoch 1: the learner `lr` chooses, the environment `env` moves, `lr` takes the step in;
    with `learn_every`, `lr.learn(0)` after every that many steps."""
    s = env.observe()
    for step in range(n):
        ch = lr.choose(s)
        tr = env.step(ch.u)
        lr.apply(lr.make_record(tr, ch, 1, step))
        s = tr.s_next
        if learn_every and (step + 1) % learn_every == 0:
            lr.learn(0)
