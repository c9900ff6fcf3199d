"""A run folder's file names, and the readers of what a run wrote there (`confsm/run/writer.py` writes them).

- `config.yaml` (`CONFIG`): the experiment config the run used;
- `samples.sqlite` (`STORE`): every step (`confsm/run/store.py`);
- `checkpoints/` (`CHECKPOINTS`): `epoch_NNN.pt`, one per epoch, and beside each the world state the robot
  side gave then (`epoch_NNN.world`, `world_file`; a simulator's, none for a real robot);
- `metrics.jsonl` (`METRICS`): one JSON object per epoch;
- `confidence.npz` (`CONFIDENCE`): per task, the control and prediction maps at the end of each of its epochs;
- `eval/` (`EVAL`): the held-out evaluations, `<task>_epoch_NNN.npz` (`eval_file`);
- `.lock` (`LOCK`): held by the one process writing the run;
- `robot.yaml` (`ROBOT`): beside `config.yaml`, the robot config the run used (every override applied).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml


class RunFolderError(ValueError):
    """A run folder's file that cannot be used (damaged, or not of this run): one line naming the file."""


class RunFolderInUse(RunFolderError, RuntimeError):
    """Another process holds the run folder's lock."""


class RunFolderTaken(RunFolderError, FileExistsError):
    """A new run asked for a folder that holds a run already."""


STORE = "samples.sqlite"
CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"
CONFIDENCE = "confidence.npz"
CONFIG = "config.yaml"
LOCK = ".lock"
EVAL = "eval"
ROBOT = "robot.yaml"
CHECKPOINT_GLOB = "epoch_[0-9][0-9][0-9].pt"


RESUMABLE = ("epochs", "on_robot_lost")  # what a resume may change in a run's config


def same_run(cfg: dict[str, Any]) -> dict[str, Any]:
    """A run's config as plain data, less what a resume may change (`RESUMABLE`)."""
    return {k: v for k, v in cfg.items() if k not in RESUMABLE}


def read_config(run: str | Path) -> dict[str, Any]:
    """The run's `config.yaml` as plain values; a RunFolderError naming it when it is no experiment config."""
    path = Path(run) / CONFIG
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise RunFolderError(f"{path}: not readable YAML ({' '.join(str(e).split())})") from None
    if not isinstance(data, dict):
        raise RunFolderError(f"{path}: not an experiment config (empty, or not a mapping)")
    return data


def read_metrics(run: str | Path, missing_ok: bool = False) -> list[dict[str, Any]]:
    """The lines of `metrics.jsonl`, one per epoch; none for a run without the file if `missing_ok`."""
    path = Path(run) / METRICS
    if missing_ok and not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def read_confidence(run: str | Path) -> dict[str, np.ndarray]:
    """`confidence.npz`: `<task>.epochs`, `<task>.control`, `<task>.prediction` (epochs x grid)."""
    with np.load(Path(run) / CONFIDENCE) as z:
        return {k: z[k] for k in z.files}


def world_file(run: str | Path, epoch: int) -> Path:
    """Where the world state saved with the checkpoint of `epoch` goes."""
    return Path(run) / CHECKPOINTS / f"epoch_{epoch:03d}.world"


def saved_world(run: str | Path) -> bytes | None:
    """The world state saved with the run's last checkpoint, to load into the robot side before a resume
    connects to it; None without a checkpoint or when the robot side gave none."""
    found = sorted((Path(run) / CHECKPOINTS).glob(CHECKPOINT_GLOB))
    world = found[-1].with_suffix(".world") if found else None
    return world.read_bytes() if world is not None and world.exists() else None


def eval_file(run: str | Path, task: str, epoch: int) -> Path:
    """Where the held-out evaluation of `task` at its epoch `epoch` goes."""
    return Path(run) / EVAL / f"{task}_epoch_{epoch:03d}.npz"


def eval_files(run: str | Path, task: str) -> list[tuple[int, Path]]:
    """(epoch, file) of every held-out evaluation of `task`, in epoch order."""
    files = sorted((Path(run) / EVAL).glob(f"{task}_epoch_[0-9][0-9][0-9].npz"))
    return [(int(f.stem.rsplit("_", 1)[1]), f) for f in files]


def default_out(name: str) -> Path:
    """`runs/<name>-<time>`: a run folder of its own for a run started without `--out`."""
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def same_config(path: Path, cfg: Any) -> bool:
    """Whether the run folder's config.yaml (`path`) is `cfg` but for what a resume may change (`epochs`, ...)."""
    from drivers import config as _config

    return same_run(read_config(path.parent)) == same_run(_config.to_dict(cfg))


def stopped_at(out: Path) -> str:
    """The line of an interrupted run or learner: the last step committed to its store in `out`, else its
    last checkpoint (read without torch: a signal may come before the learner imported it)."""
    if not out.exists():
        return f"confsm: interrupted before the run folder {out} was made; nothing to resume"
    found = sorted((out / CHECKPOINTS).glob(CHECKPOINT_GLOB))
    saved = int(found[-1].stem.rsplit("_", 1)[1]) if found else None
    last = None
    if (out / STORE).exists():
        try:
            db = sqlite3.connect(f"file:{out / STORE}?mode=ro", uri=True, timeout=5)
            try:
                last = db.execute("SELECT epoch, step FROM samples ORDER BY id DESC LIMIT 1").fetchone()
            finally:
                db.close()
        except sqlite3.Error:
            pass  # a store the signal caught being made holds no step
    resume = f"--resume continues it (run folder {out})"
    if last is not None and (saved is None or last[0] > saved):
        return f"confsm: interrupted after epoch {last[0]}, step {last[1] + 1}; {resume}"
    if saved is not None:
        return f"confsm: interrupted after epoch {saved}; {resume}"
    return f"confsm: interrupted before epoch 0 was saved; --resume starts it again (run folder {out})"
