"""The twin of `confsm.evaluation.beside`: `python -m confsm.evaluation.twin RUN_DIR`, a process that reaches for
a run's held-out targets at the epochs the run hands it, on environments of its own composed from the run folder."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from confsm.evaluation.beside import TWIN_ROBOT


def twin(run_dir: Path, experiment: Path, overrides: list[str], jobs: Any, out: Any) -> None:
    """The twin's loop: the run's environments composed from `experiment` and `overrides` (`--set` items, robot
    ones included), then for each job line of `jobs` (`{"epoch": k, "own": {task: own epoch}}`) the learners
    loaded from checkpoint k and their reaching trials run, one result line on `out` each."""
    from confsm.compose import open_environments, split_overrides
    from confsm.config import load_experiment
    from confsm.evaluation.heldout import load_heldouts
    from confsm.evaluation.metrics import HeldOutEvaluator
    from confsm.run.experiment import make_learners
    from confsm.run.folder import CHECKPOINTS
    from confsm.run.store import checkpoint_path, load_checkpoint

    exp_over, robot_over = split_overrides(overrides)
    cfg = load_experiment(experiment, exp_over)
    with contextlib.ExitStack() as stack:
        if cfg.environment == "robot":
            robot_over = [*robot_over, *TWIN_ROBOT]
        envs = open_environments(cfg, experiment, robot_over, True, stack)
        learners = make_learners(cfg)
        evaluator = HeldOutEvaluator(cfg, load_heldouts(cfg, experiment), envs, run_dir)
        evaluator.bind(learners)
        for line in jobs:
            job = json.loads(line)
            state = load_checkpoint(checkpoint_path(run_dir / CHECKPOINTS, job["epoch"]))
            for name, learner in learners.items():
                learner.load_state_dict(state["tasks"][name])
            got: Mapping[str, dict] = {
                name: evaluator.reaching(learners[name], envs[name], own) for name, own in job["own"].items()
            }
            out.write(json.dumps({"epoch": job["epoch"], "own": job["own"], "tasks": got}) + "\n")
            out.flush()


def main(argv: list[str]) -> int:
    """`python -m confsm.evaluation.twin RUN_DIR EXPERIMENT [KEY=VALUE ...]`: results on stdout, everything else on
    stderr. It renders as `confsm` does (`confsm.cli.RENDERING`, where the environment does not say otherwise)."""
    from confsm.cli import RENDERING

    for name, value in RENDERING.items():
        os.environ.setdefault(name, value)
    # Beside, not against: where the run and its twin want the same core, the run's threads get it (the twin
    # catches up while the run learns, and the run waits at its end only for what is still out).
    os.nice(10)
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # a library's print must not land in the results
    try:
        twin(Path(argv[0]), Path(argv[1]), argv[2:], sys.stdin, out)
    except Exception as e:  # one line for the run to raise; the traceback stays in the log
        import traceback

        traceback.print_exc()
        out.write(json.dumps({"error": f"{type(e).__name__}: {e}".splitlines()[0]}) + "\n")
        out.flush()
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
