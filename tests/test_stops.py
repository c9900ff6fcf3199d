"""Clean stops (issue #23 point 2): `confsm run`, `learn`, `compare`, `record`, `replay` and `view` stop on
SIGINT and SIGTERM, also as a script's background job (which inherits SIGINT ignored), with one line saying
what was kept and exit status 130 / 143, no traceback; nothing is half-written and an interrupted run
resumes. The old code: a KeyboardInterrupt traceback (exit -2), SIGINT ignored in a background job (the run
completed, exit 0), SIGTERM killing the process."""

from __future__ import annotations

import io
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import pytest

from confsm import cli
from confsm.run.progress import Progress, say
from drivers.zenoh_session import free_tcp_endpoint
from tests.helpers import ROOT, Lines, store_rows

JAMES_EXP = ROOT / "configs" / "experiments" / "james_active.yaml"
PLANAR = ROOT / "configs" / "experiments" / "planar_active.yaml"
JAMES = ROOT / "configs" / "robots" / "james.yaml"
WAIT = 240.0  # generous: two busy cores
# The main job at 2 epochs, its held-out evaluations shortened: seconds of exploring and learning are left
# after the line of epoch 0, where the signal comes.
RUN = ["run", str(JAMES_EXP), "--set", "epochs=2", "--set", "tasks.reach.evaluation.targets=2"]
RUN += ["--set", "tasks.reach.evaluation.steps=1"]


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Job(Lines):
    """`confsm ARGS` started as a script's background job: a session of its own and, with `sigint_ignored`,
    SIGINT ignored as `cmd &` in a non-interactive shell leaves it."""

    def __init__(self, args: list[str], sigint_ignored: bool = False):
        env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
        self.timeout, self.t0 = WAIT, time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "confsm.cli", *args],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
            preexec_fn=_ignore_sigint if sigint_ignored else None,
        )
        self.q: queue.Queue[tuple[float, str]] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def stop(self, sig: int) -> int:
        """Send `sig` and return the exit status (the process is killed after WAIT s)."""
        self.proc.send_signal(sig)
        return self.finish()

    def said(self, text: str) -> list[str]:
        """Every line that contains `text`."""
        return [line for line in self.seen if text in line]


@pytest.fixture
def start_job() -> Iterator[Callable[..., Job]]:
    """`start_job(args, sigint_ignored=False)` starts a `Job`; one still running when the test ends is killed."""
    started: list[Job] = []

    def start(args: list[str], sigint_ignored: bool = False) -> Job:
        started.append(Job(args, sigint_ignored))
        return started[-1]

    yield start
    for job in started:
        if job.proc.poll() is None:
            job.kill()


def one_interrupted_line(job: Job) -> str:
    assert not job.said("Traceback"), job.seen
    lines = job.said("interrupted")
    assert len(lines) == 1, job.seen
    return lines[0]


def free_robot(channel: str, prefix: str = "") -> list[str]:
    """`--set`s of a james of this test's own: a free Zenoh endpoint, a CAN channel of its own (`prefix`:
    `robot.` for an experiment's robot)."""
    sets = [f"zenoh.listen=[{free_tcp_endpoint()}]", f"can.bus.channel={channel}-{uuid.uuid4().hex[:8]}"]
    return [a for s in sets for a in ("--set", prefix + s)]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "sigint_ignored"),
    [
        pytest.param(signal.SIGINT, False, id="sigint"),
        pytest.param(signal.SIGINT, True, id="sigint-background-job"),  # and its resume
        pytest.param(signal.SIGTERM, False, id="sigterm"),
    ],
)
def test_a_run_stops_on_a_signal_in_one_line_naming_what_is_stored_and_resumes(
    tmp_path, sig, sigint_ignored, start_job
):
    import torch

    out = tmp_path / "run"
    job = start_job([*RUN, "--out", str(out)], sigint_ignored)
    job.wait_for("epoch   0/2 reach")
    assert job.stop(sig) == 128 + sig, job.seen
    line = one_interrupted_line(job)

    rows = store_rows(out / "samples.sqlite", "epoch, step")
    saved = sorted(int(p.stem[-3:]) for p in (out / "checkpoints").glob("epoch_*.pt"))
    resume = f"--resume continues it (run folder {out})"
    if rows and rows[-1][0] > saved[-1]:
        assert line == f"confsm: interrupted after epoch {rows[-1][0]}, step {rows[-1][1] + 1}; {resume}"
    else:
        assert line == f"confsm: interrupted after epoch {saved[-1]}; {resume}"
    # nothing half-written: every checkpoint loads, every metrics line is JSON, one per checkpoint at most
    for p in (out / "checkpoints").glob("epoch_*.pt"):
        assert torch.load(p, weights_only=True)["epoch"] == int(p.stem[-3:])
    metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in metrics] == list(range(len(metrics))) and len(metrics) <= len(saved)

    if sigint_ignored:  # the run a script started and stopped goes on where it was
        again = start_job([*RUN, "--out", str(out), "--resume"])
        assert again.finish() == 0, again.seen
        after = store_rows(out / "samples.sqlite", "epoch, step")
        assert after[: len(rows)] == rows
        assert after == [(e, s) for e in (1, 2) for s in range(30)]


@pytest.mark.slow
def test_a_learner_waiting_for_its_robot_stops_on_sigint_in_a_background_job(tmp_path, start_job):
    """No robot up: the learner waits in the liveliness watch, where SIGINT (inherited ignored) stops it."""
    out = tmp_path / "run"
    robot = [*free_robot("stops", "robot."), "--set", "robot.can.bus.interface=zenoh"]  # one a daemon can reach
    job = start_job(["learn", str(JAMES_EXP), "--out", str(out), *robot], sigint_ignored=True)
    _, waiting = job.wait_for("confsm: waiting for robot james:")
    assert waiting.endswith("; no robot is up there")
    assert job.stop(signal.SIGINT) == 130, job.seen
    line = one_interrupted_line(job)
    assert line == f"confsm: interrupted before epoch 0 was saved; --resume starts it again (run folder {out})"


@pytest.mark.slow
def test_compare_stops_on_sigint_in_one_line_and_stops_its_runs(tmp_path, start_job):
    out = tmp_path / "cmp"
    args = ["compare", str(PLANAR), "--arms", "passive,literal", "--seeds", "1", "--out", str(out)]
    job = start_job([*args, "--set", "iterations=200000"], sigint_ignored=True)
    job.wait_for("2 runs (2 arms x 1 seeds)")
    assert job.stop(signal.SIGINT) == 130, job.seen
    line = one_interrupted_line(job)
    assert (
        line == f"confsm compare: interrupted; the runs in flight were stopped, the same command resumes them ({out})"
    )


@pytest.mark.slow
def test_record_stops_on_sigint_and_closes_its_file(tmp_path, start_job):
    from mcap.reader import make_reader

    path = tmp_path / "rec.mcap"
    job = start_job(["record", str(JAMES), "--out", str(path), *free_robot("stops")], sigint_ignored=True)
    job.wait_for("confsm record: james to")
    assert job.stop(signal.SIGINT) == 130, job.seen
    line = one_interrupted_line(job)
    assert line == f"confsm record: interrupted; wrote {path} (0 messages, {path.stat().st_size} bytes)"
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished: the summary and footer are there


@pytest.mark.slow
def test_view_stops_on_sigterm_and_ends_its_stream(tmp_path, start_job):
    from confsm.robot_tools.view import RRD_MAGIC

    rrd = tmp_path / "view.rrd"
    job = start_job(["view", str(JAMES), "--save", str(rrd), *free_robot("stops")])
    job.wait_for("confsm view: james (Ctrl-C ends)")
    assert job.stop(signal.SIGTERM) == 143, job.seen
    assert one_interrupted_line(job) == "confsm view: interrupted; logged images 0, joints 0, markers 0"
    assert rrd.read_bytes()[:4] == RRD_MAGIC


def test_replay_stops_on_sigint_in_a_gap_of_the_recording(tmp_path, start_job):
    """Two clock ticks 1000 robot s apart: the replay waits between them, and a signal ends that wait."""
    from confsm.robot_tools.record import McapLog, robot_metadata
    from drivers.robot import load_robot

    path = tmp_path / "gap.mcap"
    with McapLog(path, robot_metadata(load_robot(JAMES))) as out:
        for i, t in enumerate((1000.0, 2000.0)):
            tick = {"time": t, "seq": i, "frames": 0, "images": 0, "lockstep": False}
            out.write("/james/clock", "confsm.Clock", t, tick, sequence=i)
    job = start_job(["replay", str(path), *free_robot("stops")], sigint_ignored=True)
    job.wait_for("confsm replay: ")
    assert job.stop(signal.SIGINT) == 130, job.seen
    line = one_interrupted_line(job)
    assert line in {f"confsm replay: interrupted; sent can 0, clock {n}, image 0" for n in (0, 1)}


def test_a_message_clears_the_live_progress_line_first():
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    term = Terminal()
    Progress(stream=term, min_interval=0).live("epoch 1/2 reach step 3/30")
    say("confsm: interrupted after epoch 1, step 3", stream=term)
    blank = "\r" + " " * len("epoch 1/2 reach step 3/30") + "\r"
    assert term.getvalue() == "\repoch 1/2 reach step 3/30" + blank + "confsm: interrupted after epoch 1, step 3\n"


class _SignalledWhileTaken(threading.Condition):
    """A Condition whose lock, once a `with` has taken it and before the `with` body, gets a stop signal: the
    handler is called with the frame of threading's `Condition.__enter__`, as a real signal would find it."""

    def __init__(self) -> None:
        lock = threading.Lock()

        class Lock:
            acquire, release = lock.acquire, lock.release

            def __enter__(self) -> bool:
                lock.acquire()
                cli._interrupt(signal.SIGINT, sys._getframe(1))
                return True

            def __exit__(self, *exc: object) -> None:
                lock.release()

        self.lock = lock
        super().__init__(Lock())


def test_a_stop_signal_never_lands_between_taking_a_lock_and_the_with_that_releases_it(monkeypatch):
    """The Ctrl-C deadlock: Interrupted raised in `Condition.__enter__` after its lock was taken left the lock
    held, and the teardown's `with` on the same clock waited forever. There the signal is sent again instead;
    blocked in a wait it is raised (the wait's `try` restores the lock), so a long wait still ends."""
    again: list[int] = []
    monkeypatch.setattr(cli, "_again", again.append)
    monkeypatch.setattr(cli, "_raised", [])
    cond = _SignalledWhileTaken()
    with cond:
        pass
    assert again == [signal.SIGINT]
    assert not cond.lock.locked()

    plain = threading.Condition(threading.Lock())
    waiter = threading.Thread(target=lambda: plain.__enter__() and plain.wait(WAIT), daemon=True)
    waiter.start()
    deadline = time.monotonic() + WAIT
    while (frame := sys._current_frames().get(waiter.ident)) is None or cli._keeping_a_lock(frame):
        assert time.monotonic() < deadline, "the waiter never blocked in its wait"
        time.sleep(0.001)
    assert frame.f_code.co_name == "wait"
    with pytest.raises(cli.Interrupted):
        cli._interrupt(signal.SIGINT, frame)
    assert again == [signal.SIGINT]
    plain.acquire()  # the waiter gave the lock back while it waits
    plain.notify_all()
    plain.release()
    waiter.join(WAIT)


def test_a_stop_signal_never_lands_while_a_log_handler_holds_its_lock(monkeypatch):
    """`logging.Handler.handle` takes the handler's lock in `acquire()` before its `try`: raised there, the lock
    would stay held and every other thread's next log line would wait forever."""
    import logging

    again: list[int] = []
    monkeypatch.setattr(cli, "_again", again.append)
    monkeypatch.setattr(cli, "_raised", [])
    taken = threading.RLock()

    class Lock:
        def acquire(self) -> None:
            taken.acquire()
            cli._interrupt(signal.SIGINT, sys._getframe(1))  # logging's Handler.acquire, the lock now held

        def release(self) -> None:
            taken.release()

    class Quiet(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            pass

    handler = Quiet()
    handler.lock = Lock()
    handler.handle(logging.LogRecord("t", logging.INFO, __file__, 1, "a line", None, None))
    assert again == [signal.SIGINT]
    assert taken.acquire(blocking=False)  # not held by anyone: this thread takes it once, afresh
    taken.release()
