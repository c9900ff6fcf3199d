"""Held-out reaching beside the run (issue #27): learning-curve points that leave the run alone.

A run reaches for its held-out targets every `evaluation.every` epochs on its own robot: the trials cost robot
time and wall time on the run's core, and they move the robot between its steps. With `evaluation.beside` N, the
reaching trials of every N-th epoch of a task that the run does not reach at itself run on a twin instead:
`python -m confsm.evaluation.twin RUN_DIR EXPERIMENT [KEY=VALUE ...]`, a process that composes the run's
environments from its experiment file and overrides as `confsm run` does (the robot started embedded, in lockstep
and unpaced), loads each due
epoch's checkpoint and runs the trials there. Their metrics (`heldout_reach_*`, the names the run's own
evaluations give) join that epoch's line of metrics.jsonl when they come back, their trials its `eval/` file;
the run waits for the last ones before it draws its figures.

- The run's robot, steps and samples are those of the same run without `beside`: nothing of the run moves.
- The twin reaches at the due epochs in order from its own fresh world, so its points are a function of the
  checkpoints alone: a resumed run's twin evaluates every due epoch again from the first, as the run had them.
- A real robot has no twin (its world gives no state): a run on one says so at start and reaches only at its own
  evaluations (`evaluation.every`), so one experiment config serves the simulator and the hardware.
- The twin has a session of its own (a Ctrl-C of the run is not its), and Linux ends it with the run.
  What it logs goes to `RUN_DIR/beside.log`; a failure is one line, raised in the run.
"""

from __future__ import annotations

import contextlib
import json
import queue
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.teardown import die_with_parent

if TYPE_CHECKING:
    from confsm.config import EpochPlan, ExperimentConfig

LOG = "beside.log"
# The twin's robot runs as an embedded run's, whatever the robot config says for a daemon: in lockstep, unpaced,
# its cards on a bus of its own process (a daemon's CAN bus over Zenoh would put them beside the run's cards).
TWIN_ROBOT = ["sim.sync=lockstep", "sim.realtime_factor=max", "can.bus={interface: local, channel: twin}"]


def due(cfg: ExperimentConfig, tasks: set[str], plan: EpochPlan) -> dict[str, int]:
    """{task: its own epoch} of the epoch `plan` whose reaching trials run beside the run."""
    out = {}
    for name, own in plan.own.items():
        ev = cfg.tasks[name].evaluation
        if name in tasks and ev.beside and own % ev.beside == 0 and not ev.reaches(own, cfg.epochs):
            out[name] = own
    return out


def wanted(cfg: ExperimentConfig, tasks: set[str]) -> bool:
    """Whether any epoch of the run has reaching trials beside it."""
    return any(due(cfg, tasks, cfg.plan(epoch)) for epoch in range(cfg.total_epochs + 1))


def has_twin(cfg: ExperimentConfig, world: Any) -> bool:
    """Whether the run's environments can be twinned: not those of a real robot (its world gives no state)."""
    return cfg.environment != "robot" or (world is not None and world.fetch() is not None)


class BesideEvaluator:
    """The run's side of the twin (`confsm.run.experiment.LaterEvaluator`): started at the first checkpoint, handed
    each due epoch after its checkpoint is written, asked for what came back, closed with the run."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        tasks: set[str],
        run_dir: str | Path,
        twin: tuple[Path, list[str]],
        progress: Callable | None = None,
    ):
        self.cfg, self.tasks, self.run_dir = cfg, set(tasks), Path(run_dir)
        self.experiment, self.overrides = twin  # what the twin composes its environments from
        self.progress = progress  # `progress(line)`: a line per point that comes back
        self._proc: subprocess.Popen | None = None
        self._came: queue.Queue[dict] = queue.Queue()
        self._pending = 0

    def after_checkpoint(self, plan: EpochPlan) -> None:
        """Epoch `plan.epoch`'s checkpoint is written: its due reaching trials go to the twin."""
        if self._proc is None:
            self._start()  # at the first checkpoint: its start-up (imports, its world) overlaps the run's epochs
        tasks = due(self.cfg, self.tasks, plan)
        if not tasks:
            return
        assert self._proc is not None and self._proc.stdin is not None
        try:
            self._proc.stdin.write(json.dumps({"epoch": plan.epoch, "own": tasks}) + "\n")
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # it has exited: its reader says why
        self._pending += 1

    def results(self, wait: bool) -> list[tuple[int, dict[str, dict]]]:
        """(epoch, {task: metrics}) of the points that came back; with `wait`, all of those handed out."""
        out = []
        while self._pending:
            try:
                msg = self._came.get(timeout=0.5) if wait else self._came.get_nowait()
            except queue.Empty:
                if wait:
                    continue
                break
            if "error" in msg:
                raise RuntimeError(f"held-out reaching beside the run: {msg['error']} (log: {self.run_dir / LOG})")
            self._pending -= 1
            out.append((msg["epoch"], msg["tasks"]))
            if self.progress is not None:
                for name, m in msg["tasks"].items():
                    self.progress(
                        f"confsm: held-out evaluation of {name} beside the run, epoch {msg['own'][name]}: "
                        f"reach error {m['heldout_reach_error']:.2f}"
                    )
        return out

    def close(self) -> None:
        """End the twin, at once: everything it was handed is back or no longer wanted, and what it holds is a
        scratch copy of the run's world in its own process (its orderly teardown, 0.7 s, would be the run's)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.kill()
            proc.wait()
            with contextlib.suppress(OSError):  # a job line still buffered for a twin gone: nobody reads it
                proc.stdin.close()  # type: ignore[union-attr]

    def _start(self) -> None:
        cmd = [sys.executable, "-m", "confsm.evaluation.twin", str(self.run_dir), str(self.experiment), *self.overrides]
        log = open(self.run_dir / LOG, "a")  # noqa: SIM115 - the twin's stderr, closed once it has it
        try:
            self._proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                text=True,
                start_new_session=True,  # the terminal's Ctrl-C stops the run, which stops the twin
                preexec_fn=die_with_parent(),
            )
        finally:
            log.close()
        threading.Thread(target=self._read, args=(self._proc,), name="beside-reader", daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self._came.put(json.loads(line))
        code = proc.wait()
        if self._pending:
            self._came.put({"error": f"the twin exited (code {code}) with {self._pending} epoch(s) to evaluate"})
