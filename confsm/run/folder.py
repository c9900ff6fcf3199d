"""A run folder's file names, and the readers of what a run wrote there (`confsm/run/writer.py` writes them).

- `config.yaml` (`CONFIG`): the experiment config the run used;
- `samples.sqlite` (`STORE`): every step (`confsm/run/store.py`);
- `checkpoints/` (`CHECKPOINTS`): `epoch_NNN.pt`, one per epoch, and beside each the world state the robot
  side gave then (`epoch_NNN.world`, `world_file`; a simulator's, none for a real robot);
- `metrics.jsonl` (`METRICS`): one JSON object per epoch;
- `confidence.npz` (`CONFIDENCE`): per task, the control and prediction maps at the end of each of its epochs;
- `eval/` (`EVAL`): the held-out evaluations, `<task>_epoch_NNN.npz` (`eval_file`);
- `.lock` (`LOCK`): held by the one process writing the run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml


class RunFolderError(ValueError):
    """A run folder's file that cannot be used (damaged, or not of this run): one line naming the file."""


STORE = "samples.sqlite"
CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"
CONFIDENCE = "confidence.npz"
CONFIG = "config.yaml"
LOCK = ".lock"
EVAL = "eval"
CHECKPOINT_GLOB = "epoch_[0-9][0-9][0-9].pt"


RESUMABLE = ("epochs", "on_robot_lost")  # what a resume may change in a run's config


def same_run(cfg: dict[str, Any]) -> dict[str, Any]:
    """A run's config as plain data, less what a resume may change (`RESUMABLE`)."""
    return {k: v for k, v in cfg.items() if k not in RESUMABLE}


def read_config(run: str | Path) -> dict[str, Any]:
    """The run's `config.yaml` as plain values."""
    return yaml.safe_load((Path(run) / CONFIG).read_text())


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
