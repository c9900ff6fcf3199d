"""`confsm compare` on a Dask distributed cluster (loopback only): the runs as cluster tasks, a worker
killed mid-run, its run resubmitted by the scheduler and resumed from its store; the comparison completes.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from confsm.evaluation.compare import compare, parse_arms
from confsm.evaluation.runners import CliRunner, InProcessRunner, RunSpec, open_executor, run_one

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[1]
PLANAR = ROOT / "configs/experiments/planar_active.yaml"
# Long enough (about 0.5 s an epoch) for a worker to be killed between two checkpoints.
SETTINGS = ["epochs=6", "steps_per_epoch=10", "iterations=600"]


@pytest.fixture
def experiment(tmp_path: Path) -> Path:
    exp = tmp_path / "planar.yaml"
    shutil.copy(PLANAR, exp)
    (tmp_path / "heldout").mkdir()
    shutil.copy(ROOT / "configs/experiments/heldout/planar_reach.npz", tmp_path / "heldout")
    return exp


@pytest.fixture
def cluster():
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        worker_dashboard_address=None,
        scheduler_port=0,
        silence_logs=40,
    ) as c:
        yield c


def _listening(pids: set[int]) -> list[str]:
    return [
        c.laddr.ip
        for pid in pids
        for c in psutil.Process(pid).net_connections("inet")
        if c.status == psutil.CONN_LISTEN and psutil.pid_exists(pid)
    ]


def _held_run(pid: int, runs: Path) -> tuple[Path, int] | None:
    """(the run folder, the process holding its `.lock`) for the run worker `pid` is in: its own
    (`InProcessRunner`) or that of its `confsm run` subprocess (`CliRunner`)."""
    try:
        procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    except psutil.Error:
        return None
    for proc in procs:
        try:
            files = proc.open_files()
        except psutil.Error:
            continue
        for f in files:
            p = Path(f.path)
            if p.name == ".lock" and runs in p.parents:
                return p.parent, proc.pid
    return None


def kill_one_mid_run(client, runs: Path, killed: dict, epochs: int, timeout: float = 90) -> None:
    """Once a run has two checkpoints and is not done, SIGKILL the worker that is in it (into `killed`)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for addr, pid in client.run(os.getpid).items():
            held = _held_run(pid, runs)
            if held is None:
                continue
            run, holder = held
            ckpts = run / "checkpoints"
            if not (ckpts / "epoch_002.pt").exists() or (ckpts / f"epoch_{epochs - 1:03d}.pt").exists():
                continue
            killed.update(
                worker=addr, pid=pid, holder=holder, run=run, ckpt_ns=(ckpts / "epoch_001.pt").stat().st_mtime_ns
            )
            os.kill(pid, signal.SIGKILL)
            return
        time.sleep(0.05)


def _steps(store: Path) -> list[tuple[int, int]]:
    con = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        return con.execute("SELECT epoch, step FROM samples ORDER BY id").fetchall()
    finally:
        con.close()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_compare_on_a_local_cluster_survives_a_killed_worker(experiment, cluster):
    out = experiment.parent / "out"
    runs = out / "runs"
    client = distributed.Client(cluster, set_as_default=False)
    try:
        pids = set(client.run(os.getpid).values())
        ips = _listening(pids | {os.getpid()})
        assert ips and set(ips) == {"127.0.0.1"}, f"the cluster listens beyond loopback: {ips}"

        killed: dict = {}
        killer = threading.Thread(target=kill_one_mid_run, args=(client, runs, killed, 6), daemon=True)
        killer.start()
        log: list[str] = []
        t0 = time.monotonic()
        res = compare(experiment, parse_arms("passive,literal", experiment), [0, 1], out, InProcessRunner(),
                      extra=SETTINGS, progress=log.append, scheduler=client)  # fmt: skip
        took = time.monotonic() - t0
        killer.join(5)
    finally:
        client.close()

    assert killed, f"no worker was caught mid-run: {log}"
    assert res["failed"] == [], res["failed"]
    assert sum(" ran" in x for x in log) == 4, log
    assert any(" runs (" in x and " on " in x for x in log), log
    # The killed run was run again (the scheduler resubmits a dead worker's task) and resumed from its
    # store and checkpoints: epoch 1's checkpoint is the one written before the kill, and every step
    # is stored once.
    run = killed["run"]
    assert killed["holder"] == killed["pid"]  # InProcessRunner: the run is in the worker
    assert (run / "checkpoints" / "epoch_001.pt").stat().st_mtime_ns == killed["ckpt_ns"]
    assert (run / "checkpoints" / "epoch_006.pt").exists()
    assert _steps(run / "samples.sqlite") == [(e, k) for e in range(1, 7) for k in range(10)]
    for arm in ("passive", "literal"):
        for seed in (0, 1):
            assert RunSpec(arm, seed, experiment, [], runs / arm / f"seed_{seed}", out / "l").state() != "new"
    assert "literal" in res["tasks"]["reach"]["tests"]["heldout_reach_error"]
    assert (out / "compare.md").exists()
    print(f"4 runs on the 2-worker cluster, one worker killed: {took:.1f} s")


@pytest.mark.slow
def test_open_executor_takes_any_concurrent_futures_executor(experiment, tmp_path):
    spec = RunSpec(
        "passive", 0, experiment, ["epochs=1", "steps_per_epoch=3", "iterations=10"], tmp_path / "r", tmp_path / "l"
    )
    with ThreadPoolExecutor(1) as ex, open_executor(InProcessRunner(), 2, ex) as pool:
        assert pool is ex
        assert pool.submit(run_one, InProcessRunner(), spec, 0).result() == ("passive", 0, "ran")
    assert spec.state() == "done"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_confsm_compare_scheduler_flag_runs_confsm_run_subprocesses_on_the_cluster(experiment, cluster):
    """The command line: `confsm compare --scheduler ADDRESS`, each run a `confsm run` subprocess of a worker."""
    out = experiment.parent / "cli"
    sets = [a for o in ["epochs=1", "steps_per_epoch=4", "iterations=20"] for a in ("--set", o)]
    cmd = [sys.executable, "-m", "confsm.cli", "compare", str(experiment), "--arms", "passive", "--seeds", "1"]
    proc = subprocess.run(
        [*cmd, "--out", str(out), "--scheduler", cluster.scheduler_address, *sets],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=200,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"on {cluster.scheduler_address}" in proc.stdout
    assert (out / "logs" / "passive_seed_0.log").read_text().startswith("$ ")  # a CliRunner subprocess
    assert (out / "runs" / "passive" / "seed_0" / "metrics.jsonl").exists()
    assert (out / "compare.md").exists()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_confsm_run_subprocess_dies_with_its_killed_worker_and_its_run_resumes(experiment, cluster):
    """The real path (`CliRunner`): the worker's `confsm run` subprocess dies with it (no second writer
    next to the resubmitted run), and the run is resumed (`--resume`) from its store."""
    out = experiment.parent / "out"
    runs = out / "runs"
    client = distributed.Client(cluster, set_as_default=False)
    try:
        killed: dict = {}
        killer = threading.Thread(target=kill_one_mid_run, args=(client, runs, killed, 6, 180), daemon=True)
        killer.start()
        log: list[str] = []
        res = compare(experiment, parse_arms("passive", experiment), [0], out, CliRunner(timeout=180),
                      extra=SETTINGS, progress=log.append, scheduler=client)  # fmt: skip
        killer.join(5)
    finally:
        client.close()
    assert killed, f"no worker was caught mid-run: {log}"
    assert killed["holder"] != killed["pid"]  # the lock was the subprocess's
    assert res["failed"] == [], res["failed"]
    holder = killed["holder"]
    assert not psutil.pid_exists(holder) or psutil.Process(holder).status() == psutil.STATUS_ZOMBIE
    run = killed["run"]
    seed = int(run.name.removeprefix("seed_"))
    commands = [x for x in (out / "logs" / f"passive_seed_{seed}.log").read_text().splitlines() if x.startswith("$ ")]
    assert len(commands) == 2 and commands[-1].endswith("--resume"), commands
    assert (run / "checkpoints" / "epoch_001.pt").stat().st_mtime_ns == killed["ckpt_ns"]
    assert _steps(run / "samples.sqlite") == [(e, k) for e in range(1, 7) for k in range(10)]
