"""Resuming a run: the learners brought back to where the last checkpoint and the stored samples left them.

The samples of the checkpoint's epoch and before are added for learning. What happens to those stored
after it depends on the world:
- brought back to its state at the checkpoint (a simulator in lockstep: `confsm.core.env.World`), the interrupted epoch
  is run again from its start, each step already stored taken again and checked against the store: the
  resumed run is the same run, step for step;
- otherwise (a real robot, a free-running world) they are replayed (their confidence updates re-applied
  from the stored errors, so C is as it was) and the epoch goes on from the number of steps already
  stored: nothing lost, nothing duplicated, but the world and the exploration RNG go on from elsewhere.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from confsm.core.learner import TaskLearner
from confsm.core.steps import StepRecord
from confsm.run.folder import RunFolderError
from confsm.run.robot_watch import RobotLost
from confsm.run.store import BadSample, SampleStore, check_in_boxes
from drivers.sim_state import SimStateError, fetch_state, load_state

log = logging.getLogger(__name__)


class SimWorld:
    """`World` of a robot side over Zenoh (`drivers.sim_state`): a simulator gives its state, a real robot none."""

    def __init__(self, session: Any, robot: str) -> None:
        self.session, self.robot = session, robot
        self.loaded: bytes | None = None
        self._gave = False

    def fetch(self) -> bytes | None:
        """The state now (None: a robot side without the capability); RobotLost once a world that gave its
        state gives none (it went away: a checkpoint without it would resume as another run)."""
        state = fetch_state(self.session, self.robot)
        if state is None and self._gave:
            raise RobotLost(f"confsm: robot {self.robot} lost: its world gave no state at the checkpoint")
        self._gave = state is not None
        return state

    def load(self, state: bytes) -> None:
        try:
            load_state(self.session, self.robot, state)
        except SimStateError as e:  # a real robot, another learner attached: the resume keeps the weaker promise
            log.warning("robot %s did not take the run's world state: %s", self.robot, e)
            return
        self.loaded = state


def restore(
    learners: Mapping[str, TaskLearner],
    store: SampleStore,
    state: dict,
    done_epoch: int,
    where: str | Path,
    replay: bool,
) -> dict[str, list[StepRecord]]:
    """Load each learner from the checkpoint `state` of `done_epoch` and add the stored samples up to it
    (`where` names the store in errors); returns, per task, the steps of epoch `done_epoch + 1` already
    stored, replayed into the learner if `replay`, else left to be taken again."""
    after = {}
    for name, learner in learners.items():
        saved = state["tasks"][name]
        learner.load_state_dict(saved)
        learner.start_epoch()
        later = []
        boxes = (learner.cfg.state_low, learner.cfg.state_high), learner.command_box()
        for rec in store.records(name):
            try:
                check_in_boxes(rec, *boxes)
            except BadSample as e:
                raise RunFolderError(f"{where}: {e}: not a step this run took; nothing was trained on it") from None
            if rec.epoch <= done_epoch:
                learner.add_sample(rec)
            else:
                later.append(rec)
        if learner.total_steps != saved["total_steps"]:
            raise RunFolderError(
                f"{where}: task {name} has {learner.total_steps} steps up to epoch {done_epoch}, "
                f"its checkpoint counted {saved['total_steps']}"
            )
        if replay:
            for rec in later:
                learner.apply(rec)  # confidence, coverage, give-up counts, epoch counters
        after[name] = later
    return after
