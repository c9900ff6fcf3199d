"""Nothing lost: every step committed to SQLite as it is taken, and atomic per-epoch checkpoints.

The sample store is SQLite in WAL mode with `synchronous=FULL`: each commit is fsynced, so a row
survives not only a killed process (which WAL with NORMAL already guarantees) but also a power
cut on a real robot. It costs about 0.3 ms per commit here, against one step per robot second.
Vectors are stored as JSON text (NULL when the marker was not visible) so the database is
readable with the `sqlite3` shell. One connection is shared by the task threads behind a lock.

Each row names the robot instance that produced it (`robot`: the Zenoh id in the robot side's
liveliness token, `drivers.liveliness`); a store written before that column existed gets it on open
(NULL for its rows).

Checkpoints are `torch.save` files written to a temporary name, fsynced and renamed
(`os.replace`), loaded with `torch.load(weights_only=True)`: they hold only tensors and plain
Python values (RNG states as dicts of ints). A checkpoint names its epoch and the store's digest at
that epoch (`SampleStore.digest`), so a checkpoint of another epoch or run is refused on resume.
A damaged store or checkpoint is a `RunFolderError` naming the file. A resumed run that takes the
steps of its interrupted epoch again checks each against the stored one (`step_differences`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sqlite3
import threading
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from confsm.core.steps import StepRecord
from confsm.run.folder import CHECKPOINT_GLOB, RunFolderError

_SCHEMA = """
CREATE TABLE IF NOT EXISTS samples (
    id INTEGER PRIMARY KEY,
    task TEXT NOT NULL,
    epoch INTEGER NOT NULL,
    step INTEGER NOT NULL,
    time REAL NOT NULL,
    s TEXT, s_next TEXT, u_cmd TEXT NOT NULL, u TEXT NOT NULL, ds TEXT,
    mode TEXT NOT NULL,
    goal TEXT,
    goal_cell INTEGER,
    clipped INTEGER NOT NULL,
    valid INTEGER NOT NULL,
    e_u REAL, e_s REAL, e_p REAL,
    cell INTEGER,
    scored INTEGER NOT NULL,
    c_control REAL, c_prediction REAL,
    robot TEXT,
    UNIQUE (task, epoch, step)
)
"""

_VECTORS = ("s", "s_next", "u_cmd", "u", "ds", "goal")


_COLUMNS = [f.name for f in fields(StepRecord)]
_FLOATS = ("time", "e_u", "e_s", "e_p", "c_control", "c_prediction")


class BadSample(ValueError):
    """A step with a non-finite number (NaN, inf) in a field, or one outside its box: refused, never stored
    nor trained on."""


def _check_finite(rec: StepRecord) -> None:
    for name in _VECTORS + _FLOATS:
        v = getattr(rec, name)
        if v is None:
            continue
        try:
            ok = bool(np.all(np.isfinite(np.asarray(v, dtype=float))))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise BadSample(f"sample {rec.task}/{rec.epoch}/{rec.step}: field {name} is not finite: {v!r}")


def check_in_boxes(rec: StepRecord, state: tuple[np.ndarray, np.ndarray], command: tuple[float, float]) -> None:
    """BadSample unless `rec` is finite and plausible for its task: states and goal within the state box,
    commands within the command box, each widened by its own span on either side (what a sensor or an
    executed move may exceed it by), confidences in [0, 1]. What a resume checks of every row it reads back:
    a row written by another hand after the last checkpoint never trains."""
    _check_finite(rec)
    low, high = (np.asarray(b, float) for b in state)
    boxes = {n: (2 * low - high, 2 * high - low) for n in ("s", "s_next", "goal")}
    c_low, c_high = command
    boxes.update({n: (2 * c_low - c_high, 2 * c_high - c_low) for n in ("u_cmd", "u")})
    boxes.update({n: (0.0, 1.0) for n in ("c_control", "c_prediction")})
    for name, (lo, hi) in boxes.items():
        v = getattr(rec, name)
        if v is not None and not (np.all(np.asarray(v, float) >= lo) and np.all(np.asarray(v, float) <= hi)):
            raise BadSample(f"sample {rec.task}/{rec.epoch}/{rec.step}: field {name} is outside its box: {v!r}")


def _encode(name: str, v: Any) -> Any:
    if name in _VECTORS:
        return None if v is None else json.dumps([float(x) for x in v])
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _decode(name: str, v: Any) -> Any:
    if name in _VECTORS:
        return None if v is None else np.asarray(json.loads(v), dtype=float)
    if name in ("clipped", "valid", "scored"):
        return bool(v)
    return v


def step_differences(a: StepRecord, b: StepRecord) -> list[str]:
    """The fields in which two steps differ as stored, the robot instance aside (a resumed run's is another)."""
    return [n for n in _COLUMNS if n != "robot" and _encode(n, getattr(a, n)) != _encode(n, getattr(b, n))]


class SampleStore:
    """The run's samples, one row per step, committed as it is written."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        existed = self.path.exists()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        try:
            if existed and self._db.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                raise sqlite3.DatabaseError("quick_check failed")
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute(_SCHEMA)
            if "robot" not in {row[1] for row in self._db.execute("PRAGMA table_info(samples)")}:
                self._db.execute("ALTER TABLE samples ADD COLUMN robot TEXT")  # a store from before the column
        except sqlite3.DatabaseError as e:
            self._db.close()
            raise RunFolderError(f"{self.path}: not a readable sample store ({e})") from None

    def add(self, rec: StepRecord) -> None:
        """Commit one step; a NaN or infinite number in any field raises BadSample (nothing is written)."""
        _check_finite(rec)
        row = [_encode(n, getattr(rec, n)) for n in _COLUMNS]
        sql = f"INSERT INTO samples ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(_COLUMNS))})"
        with self._lock:
            self._db.execute(sql, row)  # autocommit: one transaction per row

    def records(self, task: str | None = None, min_epoch: int = 0) -> list[StepRecord]:
        """Stored steps in the order they were taken, optionally of one task and from `min_epoch` on."""
        sql = f"SELECT {', '.join(_COLUMNS)} FROM samples WHERE epoch >= ?"
        args: list[Any] = [min_epoch]
        if task is not None:
            sql += " AND task = ?"
            args.append(task)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY id", args).fetchall()
        return [StepRecord(**{n: _decode(n, v) for n, v in zip(_COLUMNS, r, strict=True)}) for r in rows]

    def count(self, task: str | None = None, epoch: int | None = None) -> int:
        sql, args = "SELECT COUNT(*) FROM samples WHERE 1", []
        if task is not None:
            sql, args = sql + " AND task = ?", [*args, task]
        if epoch is not None:
            sql, args = sql + " AND epoch = ?", [*args, epoch]
        with self._lock:
            return int(self._db.execute(sql, args).fetchone()[0])

    def digest(self, epoch: int) -> str:
        """SHA-256 of every row of epochs up to `epoch`, in the order taken: what a checkpoint of that
        epoch was trained on."""
        sql = f"SELECT {', '.join(_COLUMNS)} FROM samples WHERE epoch <= ? ORDER BY id"
        h = hashlib.sha256()
        with self._lock:
            for row in self._db.execute(sql, (epoch,)):
                h.update(json.dumps(row).encode())
        return h.hexdigest()

    def robots(self) -> list[str | None]:
        """The robot instances of the stored rows, in the order they first appear."""
        with self._lock:
            rows = self._db.execute("SELECT robot FROM samples GROUP BY robot ORDER BY MIN(id)").fetchall()
        return [r[0] for r in rows]

    def delete_after(self, epoch: int) -> int:
        """Remove rows of epochs after `epoch` (a fresh start over an old folder); returns how many."""
        with self._lock:
            return self._db.execute("DELETE FROM samples WHERE epoch > ?", (epoch,)).rowcount

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> SampleStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` so that a reader sees the old file or the new one, never a part."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)  # make the rename itself durable
    finally:
        os.close(dfd)


def save_checkpoint(path: str | Path, state: dict) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint's state; a file torch cannot read is a RunFolderError naming it."""
    try:
        return torch.load(path, weights_only=True)
    except Exception as e:  # torch raises RuntimeError, pickle and zip errors, EOFError for a damaged file
        first = (str(e).strip().splitlines() or [""])[0].split(". ")[0]  # torch's first sentence says it
        raise RunFolderError(f"{path}: damaged checkpoint ({type(e).__name__}: {first})") from None


def checkpoint_path(folder: str | Path, epoch: int) -> Path:
    return Path(folder) / f"epoch_{epoch:03d}.pt"


def latest_checkpoint(folder: str | Path) -> Path | None:
    found = sorted(Path(folder).glob(CHECKPOINT_GLOB))
    return found[-1] if found else None


def comparable_rows(path: str | Path) -> list[tuple]:
    """The rows of the store at `path` as two runs of the same experiment and seed share them: every column
    but the row id and the robot instance, time from the run's first step (a simulator's epoch is its own),
    in task, epoch, step order. What says that a daemon pair, or a resumed run, stored the embedded run."""
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        cols = [r[1] for r in con.execute("PRAGMA table_info(samples)") if r[1] not in ("id", "robot")]
        rows = con.execute(f"SELECT {', '.join(cols)} FROM samples ORDER BY task, epoch, step").fetchall()
    finally:
        con.close()
    t = cols.index("time")
    t0 = min((r[t] for r in rows), default=0.0)
    return [(*r[:t], round(r[t] - t0, 6), *r[t + 1 :]) for r in rows]
