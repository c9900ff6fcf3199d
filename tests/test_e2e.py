"""End to end through the real HAL: `confsm run` embedded, and a `confsm learn` daemon killed and resumed.

Small E, K, L and a tiny held-out evaluation keep each run to seconds of robot time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from drivers.zenoh_session import free_tcp_endpoint
from tests.helpers import store_rows

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs/experiments/james_active.yaml"
ICUB = ROOT / "configs/experiments/icub_fixation_reaching.yaml"
WAIT = 240.0  # generous: the CI machine has two busy cores
SMALL = [
    "--set=steps_per_epoch=6",
    "--set=iterations=50",
    "--set=tasks.reach.evaluation.targets=2",
    "--set=tasks.reach.evaluation.steps=1",
    "--set=tasks.reach.evaluation.prediction_samples=20",
]


def confsm(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "confsm.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def finish(proc: subprocess.Popen, timeout: float = WAIT) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"{proc.args} did not finish in {timeout} s:\n{out[-3000:]}")
    assert proc.returncode == 0, out[-3000:]
    return out


def rows(store: Path) -> list[tuple]:
    """Every stored step."""
    return store_rows(store, "task, epoch, step, time, s, s_next, u")


@pytest.mark.slow
def test_confsm_run_embedded_james_writes_store_metrics_and_figures(tmp_path):
    out = tmp_path / "run"
    log = finish(confsm("run", str(JAMES), "--out", str(out), "--set=epochs=2", *SMALL))
    assert "run folder" in log
    stored = rows(out / "samples.sqlite")
    assert [(r[1], r[2]) for r in stored] == [(e, s) for e in (1, 2) for s in range(6)]
    assert all(r[4] is not None and r[5] is not None for r in stored), "the marker was lost in a step"
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [0, 1, 2]
    assert lines[-1]["tasks"]["reach"]["samples"] == 12
    assert "heldout_reach_error" in lines[-1]["tasks"]["reach"]
    for png in ("fig5_confidence_maps.png", "fig5_s_space.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert (out / "config.yaml").exists() and list((out / "checkpoints").glob("*.pt"))


@pytest.mark.slow
def test_confsm_run_embedded_icub_learns_fixation_then_reaching(tmp_path):
    """The paper's order through the HAL: reaching's steps come after all of fixation's."""
    out = tmp_path / "run"
    small = ["epochs=1", "iterations=50", "tasks.fixation.steps_per_epoch=10", "tasks.reaching.steps_per_epoch=3"]
    for t in ("fixation", "reaching"):
        small += [f"tasks.{t}.evaluation.{k}" for k in ("targets=2", "steps=1", "prediction_samples=20")]
    small.append("tasks.reaching.evaluation.settle_steps=1")
    finish(confsm("run", str(ICUB), "--out", str(out), *[f"--set={o}" for o in small]))
    stored = rows(out / "samples.sqlite")
    fixation = [(r[1], r[2], r[3]) for r in stored if r[0] == "fixation"]
    reaching = [(r[1], r[2], r[3]) for r in stored if r[0] == "reaching"]
    assert [(e, k) for e, k, _ in fixation] == [(1, k) for k in range(10)]
    assert [(e, k) for e, k, _ in reaching] == [(2, k) for k in range(3)]
    assert max(t for *_, t in fixation) < min(t for *_, t in reaching)  # robot time: stage after stage
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    own = {
        n: [(m["epoch"], m["tasks"][n]["task_epoch"]) for m in lines if n in m["tasks"]]
        for n in ("fixation", "reaching")
    }
    assert own == {"fixation": [(0, 0), (1, 1)], "reaching": [(1, 0), (2, 1)]}
    assert "heldout_reach_error" in lines[-1]["tasks"]["reaching"]


@pytest.mark.slow
def test_learn_daemon_sigkilled_mid_epoch_resumes_without_losing_a_sample(tmp_path):
    channel = f"e2e{uuid.uuid4().hex[:8]}"
    endpoint = free_tcp_endpoint()
    robot = [
        "can.bus.interface=zenoh",
        f"can.bus.channel={channel}",
        f"zenoh.listen=[{endpoint}]",
        "sim.realtime_factor=max",
    ]
    out = tmp_path / "run"
    learn = ["learn", str(JAMES), "--out", str(out), "--set=epochs=3", *SMALL]
    learn += [f"--set=robot.{o}" for o in robot]
    sim = confsm("sim", "configs/robots/james.yaml", *[f"--set={o}" for o in robot])
    try:
        first = confsm(*learn)
        store = out / "samples.sqlite"
        deadline = time.monotonic() + WAIT
        while len(rows(store)) < 8:  # epoch 2, step 2 of 6: mid-epoch
            assert first.poll() is None, first.communicate()[0][-3000:]
            assert time.monotonic() < deadline, "the learner took no 8 steps in time"
            time.sleep(0.05)
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=30)
        before = rows(store)
        assert 8 <= len(before) < 18

        finish(confsm(*learn, "--resume"))
        after = rows(store)
        assert after[: len(before)] == before  # every committed sample is still there, unchanged
        assert [(r[1], r[2]) for r in after] == [(e, s) for e in (1, 2, 3) for s in range(6)]
        lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        assert lines[-1]["epoch"] == 3 and lines[-1]["tasks"]["reach"]["samples"] == 18
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.communicate()
