"""Resuming a run: the learners brought back to where the last checkpoint and the stored samples left them.

The samples of the checkpoint's epoch and before are added for learning; those stored after it are
replayed (their confidence updates re-applied from the stored errors, so C is as it was), and the
interrupted epoch goes on from the number of steps already stored.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from confsm.learner import TaskLearner
from confsm.run_folder import RunFolderError
from confsm.store import SampleStore


def restore(
    learners: Mapping[str, TaskLearner], store: SampleStore, state: dict, done_epoch: int, where: str | Path
) -> dict[str, int]:
    """Load each learner from the checkpoint `state` of `done_epoch` and replay the store (`where`, for
    errors) into it; returns, per task, the steps of epoch `done_epoch + 1` already stored."""
    started = {}
    for name, learner in learners.items():
        learner.load_state_dict(state["tasks"][name])
        learner.start_epoch()
        for rec in store.records(name):
            if rec.epoch <= done_epoch:
                learner.add_sample(rec)
            else:
                learner.apply(rec)  # replay: confidence, coverage, give-up counts, epoch counters
        kept = store.count(name) - learner.epoch_stats["steps"]
        if kept != state["tasks"][name]["total_steps"]:
            raise RunFolderError(
                f"{where}: task {name} has {kept} steps up to epoch {done_epoch}, "
                f"its checkpoint counted {state['tasks'][name]['total_steps']}"
            )
        started[name] = learner.epoch_stats["steps"]
    return started
