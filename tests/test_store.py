"""The sample store keeps every committed row through a SIGKILL; checkpoints round-trip with weights_only."""

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from confsm.config import StateConfig, TaskConfig
from confsm.core.learner import TaskLearner
from confsm.run.store import (
    BadSample,
    SampleStore,
    StepRecord,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    step_differences,
)

ROOT = Path(__file__).resolve().parents[1]


def record(step, valid=True):
    s = np.array([1.5, 2.25]) + step
    return StepRecord(
        task="reach",
        epoch=1,
        step=step,
        time=float(step),
        s=s,
        s_next=s + 1 if valid else None,
        u_cmd=np.array([3.0, -4.0]),
        u=np.array([3.0, -1.0]),
        ds=np.ones(2) if valid else None,
        mode="S",
        goal=np.array([7.0, 8.0]),
        goal_cell=9,
        clipped=True,
        valid=valid,
        e_u=0.5 if valid else None,
        e_s=1.5 if valid else None,
        e_p=2.0 if valid else None,
        cell=3,
        scored=valid,
        c_control=0.1,
        c_prediction=0.2,
    )


def same(a: StepRecord, b: StepRecord) -> bool:
    for k, v in vars(a).items():
        w = getattr(b, k)
        if isinstance(v, np.ndarray) or isinstance(w, np.ndarray):
            if v is None or w is None or not np.array_equal(v, w):
                return False
        elif v != w:
            return False
    return True


def test_rows_round_trip(tmp_path):
    with SampleStore(tmp_path / "s.sqlite") as st:
        st.add(record(0))
        st.add(record(1, valid=False))
        got = st.records()
        assert st.count("reach", 1) == 2 and st.count("other") == 0
    assert same(got[0], record(0)) and same(got[1], record(1, valid=False))
    with SampleStore(tmp_path / "s.sqlite") as st:  # reopened
        assert [r.step for r in st.records(min_epoch=1)] == [0, 1] and st.records(min_epoch=2) == []


def test_a_step_is_stored_once(tmp_path):
    import sqlite3

    with SampleStore(tmp_path / "s.sqlite") as st:
        st.add(record(0))
        with pytest.raises(sqlite3.IntegrityError):
            st.add(record(0))


CHILD = """
import sys
sys.path.insert(0, {root!r})
from tests.test_store import record
from confsm.run.store import SampleStore
st = SampleStore({path!r})
for i in range(100000):
    st.add(record(i))
    print(i, flush=True)  # only after the commit returned
"""


@pytest.mark.slow
def test_every_committed_row_survives_sigkill(tmp_path):
    path = tmp_path / "s.sqlite"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(root=str(ROOT), path=str(path))], stdout=subprocess.PIPE, text=True
    )
    try:
        last = -1
        deadline = time.monotonic() + 60
        while last < 200 and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            last = int(line)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
    assert last >= 200
    with SampleStore(path) as st:
        rows = st.records()
    steps = [r.step for r in rows]
    assert steps == list(range(len(steps)))  # no gap, no torn row
    assert len(steps) >= last + 1  # every row reported committed is there
    assert same(rows[last], record(last))


def test_checkpoint_round_trip_restores_weights_confidence_and_rng(tmp_path):
    cfg = TaskConfig(
        part="arm",
        joints=["a", "b"],
        state=StateConfig(kind="marker", cameras=["eye"]),
        state_low=[0.0, 0.0],
        state_high=[320.0, 240.0],
    )
    a = TaskLearner("reach", cfg, seed=1)
    a.control.values[1, 2] = 0.7
    a.control_global.value = 0.3
    a.explorer.given_up.add((4, 4))
    a.explorer.clipped_tries[(4, 4)] = 2
    a.explore_rng.random(5)
    a.explorer.pursuit = (np.array([40.0, 30.0]), (1, 0), 2)  # pursuit_steps: a goal pursued into the next epoch
    a.last_eta = 0.025
    folder = tmp_path / "ck"
    folder.mkdir()
    save_checkpoint(checkpoint_path(folder, 3), {"epoch": 3, "task": a.state_dict()})
    save_checkpoint(checkpoint_path(folder, 12), {"epoch": 12, "task": a.state_dict()})
    assert latest_checkpoint(folder).name == "epoch_012.pt"
    assert not list(folder.glob(".*tmp"))  # written by rename
    b = TaskLearner("reach", cfg, seed=99)
    b.load_state_dict(load_checkpoint(checkpoint_path(folder, 3))["task"])  # weights_only=True inside
    s, ds = np.array([[10.0, 20.0]]), np.array([[3.0, 1.0]])
    np.testing.assert_array_equal(a.models.control(s, ds), b.models.control(s, ds))
    assert b.control.values[1, 2] == 0.7 and b.control_global.value == 0.3
    assert b.explorer.given_up == {(4, 4)} and b.explorer.clipped_tries == {(4, 4): 2}
    goal, cell, left = b.explorer.pursuit
    assert goal.tolist() == [40.0, 30.0] and cell == (1, 0) and left == 2 and b.last_eta == 0.025
    assert a.explore_rng.random() == b.explore_rng.random()
    assert a.train_rng.random() == b.train_rng.random()
    assert b.explorer.rng is b.explore_rng  # the explorer draws from the restored generator


def test_step_differences_name_the_fields_that_differ_as_stored_the_robot_aside(tmp_path):
    with SampleStore(tmp_path / "s.sqlite") as store:
        store.add(record(0))
        (back,) = store.records()
    taken = dataclasses.replace(record(0), robot="another-instance")
    assert step_differences(taken, back) == []  # a value read back equals the one stored
    moved = dataclasses.replace(taken, s_next=taken.s_next + 1e-12, time=0.5, valid=False)
    assert step_differences(moved, back) == ["time", "s_next", "valid"]


@pytest.mark.parametrize(
    ("field", "value"),
    [("u", np.array([np.nan, 1.0])), ("s_next", np.array([1.0, np.inf])), ("e_u", float("nan")), ("time", np.inf)],
)
def test_a_non_finite_sample_is_refused_naming_the_field(tmp_path, field, value):
    """Old code: NaN went in as JSON 'NaN' and came back into training."""
    with SampleStore(tmp_path / "samples.sqlite") as store:
        rec = dataclasses.replace(record(0), **{field: value})
        with pytest.raises(BadSample, match=f"sample reach/1/0: field {field} is not finite") as e:
            store.add(rec)
        assert "\n" not in str(e.value)
        assert store.count() == 0
        store.add(record(0))  # a good one still goes in
        assert store.count() == 1


OLD_SCHEMA = """
CREATE TABLE samples (
    id INTEGER PRIMARY KEY, task TEXT NOT NULL, epoch INTEGER NOT NULL, step INTEGER NOT NULL, time REAL NOT NULL,
    s TEXT, s_next TEXT, u_cmd TEXT NOT NULL, u TEXT NOT NULL, ds TEXT, mode TEXT NOT NULL, goal TEXT,
    goal_cell INTEGER, clipped INTEGER NOT NULL, valid INTEGER NOT NULL, e_u REAL, e_s REAL, e_p REAL,
    cell INTEGER, scored INTEGER NOT NULL, c_control REAL, c_prediction REAL, UNIQUE (task, epoch, step)
)
"""


def test_a_store_from_before_the_robot_column_is_migrated_and_rows_name_their_robot(tmp_path):
    import sqlite3

    path = tmp_path / "samples.sqlite"
    db = sqlite3.connect(path)
    db.execute(OLD_SCHEMA)
    db.execute(
        "INSERT INTO samples (task, epoch, step, time, u_cmd, u, mode, clipped, valid, scored)"
        " VALUES ('reach', 1, 0, 0.0, '[1.0, 2.0]', '[1.0, 2.0]', 'U', 0, 0, 0)"
    )
    db.commit()
    db.close()
    with SampleStore(path) as store:
        store.add(dataclasses.replace(record(1), robot="instance-b"))
        got = store.records()
        assert [(r.step, r.robot) for r in got] == [(0, None), (1, "instance-b")]
        assert store.robots() == [None, "instance-b"]


def test_a_damaged_store_is_one_line_naming_the_file(tmp_path):
    from confsm.run.folder import RunFolderError

    path = tmp_path / "samples.sqlite"
    path.write_bytes(b"not a database at all" * 100)
    with pytest.raises(RunFolderError, match=f"{path}: not a readable sample store") as e:
        SampleStore(path)
    assert "\n" not in str(e.value)


def test_a_damaged_checkpoint_is_one_line_naming_the_file(tmp_path):
    from confsm.run.folder import RunFolderError

    path = checkpoint_path(tmp_path, 2)
    save_checkpoint(path, {"epoch": 2, "w": np.arange(1000.0)})
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(RunFolderError, match=f"{path}: damaged checkpoint") as e:
        load_checkpoint(path)
    assert "\n" not in str(e.value)


def test_the_digest_covers_the_rows_up_to_an_epoch(tmp_path):
    with SampleStore(tmp_path / "samples.sqlite") as store:
        store.add(record(0))
        store.add(dataclasses.replace(record(0), epoch=2))
        d1, d2 = store.digest(1), store.digest(2)
        store.add(dataclasses.replace(record(1), epoch=2))
        assert store.digest(1) == d1 and store.digest(2) != d2 and d1 != d2
