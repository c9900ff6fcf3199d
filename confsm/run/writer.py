"""The one process writing a run folder (`confsm/run/folder.py` names its files): the lock, the config,
the checkpoints and the world states beside them, `metrics.jsonl` and `confidence.npz`.

`RunFolder.open` takes the folder's lock (a second process resuming the same run would interleave
its steps), refuses a fresh run in a folder that already holds one and, on resume, a config that
differs from the saved one in more than `RESUMABLE`; nothing is written before the checkpoint and
the store are known to be this run's.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from confsm.config import ExperimentConfig
from confsm.run.folder import (
    CHECKPOINTS,
    CONFIDENCE,
    CONFIG,
    LOCK,
    METRICS,
    RESUMABLE,
    STORE,
    RunFolderError,
    RunFolderInUse,
    RunFolderTaken,
    read_config,
    same_run,
    world_file,
)
from confsm.run.store import (
    SampleStore,
    atomic_write_bytes,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from drivers import config as _config


class RunFolder:
    """A run folder opened to write: its store (`store`) and, on resume, its last checkpoint (`state`)."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.store: SampleStore | None = None
        self.state: dict | None = None  # the checkpoint resumed from
        self._lock: IO[str] | None = None
        self._config = b""

    def open(self, cfg: ExperimentConfig, resume: bool) -> int | None:
        """Lock the folder and open its store; returns the epoch of the checkpoint to resume from (its
        state in `state`), None for a fresh run (its config written, the store emptied)."""
        (self.out / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
        self._lock = open(self.out / LOCK, "w")  # noqa: SIM115 (held for the run's life)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderInUse(f"{self.out} is in use by another process") from None
        cfg_file = self.out / CONFIG
        ckpt = self.latest_checkpoint() if resume else None
        if not resume and ((self.out / STORE).exists() or self.latest_checkpoint()):
            raise RunFolderTaken(f"{self.out} already holds a run: resume it (--resume) or choose another folder")
        mine = _config.to_dict(cfg)
        if ckpt is not None and cfg_file.exists():
            saved = read_config(self.out)
            if same_run(saved) != same_run(mine):
                raise RunFolderError(f"{cfg_file} differs from this config (only {RESUMABLE} may change on resume)")
        self._config = yaml.safe_dump(mine, sort_keys=False).encode()
        self.state = load_checkpoint(ckpt) if ckpt is not None else None
        self.store = SampleStore(self.out / STORE)
        if ckpt is None:
            self.write_config()
            self.store.delete_after(-1)  # a run killed before its first checkpoint took no steps
            return None
        return self.check_checkpoint(ckpt, self.state)

    def write_config(self) -> None:
        """`config.yaml`: the config of this session (a resume may have changed `RESUMABLE`)."""
        atomic_write_bytes(self.out / CONFIG, self._config)

    def latest_checkpoint(self) -> Path | None:
        return latest_checkpoint(self.out / CHECKPOINTS)

    def check_checkpoint(self, path: Path, state: dict) -> int:
        """The checkpoint's epoch, once it is the one its file name says and was saved with the samples
        the store holds up to it (a checkpoint without a digest predates them: its epoch alone is checked)."""
        epoch = int(path.stem.rsplit("_", 1)[1])
        if int(state["epoch"]) != epoch:
            raise RunFolderError(f"{path}: holds epoch {state['epoch']}, its name says epoch {epoch}")
        digest = state.get("store_digest")
        if digest is not None and digest != self.store.digest(epoch):
            raise RunFolderError(
                f"{path}: saved with other samples than {self.out / STORE} holds up to epoch {epoch} (store digest)"
            )
        return epoch

    def save_checkpoint(self, epoch: int, state: dict[str, Any], world: bytes | None = None) -> None:
        """`checkpoints/epoch_NNN.pt`: `state`, the store's digest up to `epoch` and the digest of `world`, the
        robot side's world state, written first beside it (`epoch_NNN.world`): a checkpoint never names a
        world file that is not there."""
        path = world_file(self.out, epoch)
        if world is None:
            path.unlink(missing_ok=True)  # one of an earlier session that died before this epoch's checkpoint
        else:
            atomic_write_bytes(path, world)
        digest = None if world is None else hashlib.sha256(world).hexdigest()
        state = {"epoch": epoch, **state, "store_digest": self.store.digest(epoch), "world_digest": digest}
        save_checkpoint(checkpoint_path(self.out / CHECKPOINTS, epoch), state)

    def saved_with(self, world: bytes) -> bool:
        """Whether `world` is the world state the checkpoint resumed from was saved with."""
        return self.state is not None and self.state.get("world_digest") == hashlib.sha256(world).hexdigest()

    def write_metrics(self, metrics: list[dict]) -> None:
        text = "".join(json.dumps(m) + "\n" for m in metrics)
        atomic_write_bytes(self.out / METRICS, text.encode())

    def write_confidence(self, snapshots: dict[str, dict[str, list]]) -> None:
        """`confidence.npz` from each task's snapshots (epochs, control and prediction tensors)."""
        arrays = {}
        for name, snap in snapshots.items():
            if not snap["epochs"]:
                continue  # a later stage's task, not started yet
            arrays[f"{name}.epochs"] = np.asarray(snap["epochs"])
            arrays[f"{name}.control"] = np.stack([t.numpy() for t in snap["control"]])
            arrays[f"{name}.prediction"] = np.stack([t.numpy() for t in snap["prediction"]])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(self.out / CONFIDENCE, buf.getvalue())

    def close(self) -> None:
        if self.store is not None:
            self.store.close()
        if self._lock is not None:
            self._lock.close()
