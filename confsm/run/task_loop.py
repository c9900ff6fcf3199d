"""One epoch's exploration over the tasks: the learning tasks' K steps, and the side tasks beside them.

Each task of the epoch's stage explores in its own thread (tasks run concurrently, each environment
pacing itself in robot time), every step stored as it is taken. The tasks of earlier stages run as
servos toward their goals and later ones hold or babble, in threads beside them, nothing recorded,
until the last learning task is done. A task whose state is unseen `home_after_lost` steps in a row
is moved home (the pose the run started from). A resumed run in a world brought back to its checkpoint
takes the interrupted epoch's stored steps again: each is checked against the stored one, not stored twice.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from confsm.config import EpochPlan, ExperimentConfig
from confsm.core.env import Environment, TaskThreads
from confsm.core.learner import TaskLearner
from confsm.core.steps import StepRecord
from confsm.run.folder import RunFolderError
from confsm.run.progress import Progress
from confsm.run.robot_watch import RobotWatch
from confsm.run.store import SampleStore, step_differences


class TaskLoop:
    """The tasks' threads of one run: `explore(plan, started, store)` runs an epoch's exploration."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        learners: Mapping[str, TaskLearner],
        envs: Mapping[str, Environment],
        threads: TaskThreads,
        progress: Progress,
        robot: RobotWatch | None = None,
    ) -> None:
        self.cfg, self.learners, self.envs, self.threads = cfg, learners, envs, threads
        self.progress, self.robot = progress, robot
        self.home = {n: env.joint_positions() for n, env in envs.items()}  # the pose the run started from

    def homing(self, name: str) -> Callable[[np.ndarray | None], np.ndarray | None]:
        """`seen(s)` for one task's loop: after `home_after_lost` unseen states in a row it moves the
        task's joints home and returns the state observed there, else it returns `s`."""
        n, env, lost = self.cfg.tasks[name].home_after_lost, self.envs[name], [0]

        def seen(s: np.ndarray | None) -> np.ndarray | None:
            lost[0] = 0 if s is not None else lost[0] + 1
            if not n or lost[0] < n:
                return s
            lost[0] = 0
            env.move_to(self.home[name])
            return env.observe()

        return seen

    def explore(
        self,
        plan: EpochPlan,
        started: Mapping[str, int],
        store: SampleStore,
        again: Mapping[str, Sequence[StepRecord]] | None = None,
    ) -> None:
        """Run the steps of `plan`'s epoch from `started` (per task) on, each stored in `store`; the first steps
        of a task in `again` are taken again: each must be the stored one there (else a RunFolderError)."""
        epoch = plan.epoch

        def run(name: str) -> None:
            learner, env, seen = self.learners[name], self.envs[name], self.homing(name)
            k_total, stored = self.cfg.steps(name), (again or {}).get(name, ())
            s = env.observe()
            for step in range(started[name], k_total):
                choice = learner.choose(s)
                tr = env.step(choice.u)
                rec = learner.make_record(tr, choice, epoch, step)
                if self.robot is not None:
                    self.robot.check()  # a step of a robot that vanished is not stored
                    rec.robot = self.robot.instance
                learner.apply(rec)
                if step < len(stored):
                    differ = step_differences(rec, stored[step])
                    if differ:
                        raise RunFolderError(
                            f"{store.path}: task {name}, epoch {epoch} step {step} taken again is not the stored "
                            f"step ({', '.join(differ)} differ): the world is not as it was at the checkpoint"
                        )
                else:
                    store.add(rec)
                s = seen(tr.s_next)
                st = learner.epoch_stats
                self.progress.live(
                    f"epoch {epoch}/{self.cfg.total_epochs} {name} step {step + 1}/{k_total} "
                    f"S-space {st['s_space'] / st['steps']:.0%} C {learner.control.mean():.3f}"
                )

        done = threading.Event()

        def side(name: str, how: str) -> None:
            """Servo toward the goal, or babble, unrecorded, until the learning tasks are done."""
            learner, env = self.learners[name], self.envs[name]
            seen = self.homing(name) if how == "servo" else (lambda s: s)  # babbling is free to roam
            s = env.observe()
            while not done.is_set():
                s = seen(env.step(learner.servo_command(s) if how == "servo" else learner.explorer.u_space()).s_next)

        names = [n for n in plan.learning if started[n] < self.cfg.steps(n)]
        sides = plan.sides if names else {}
        if len(names) == 1 and not sides:
            run(names[0])
            return
        if not names:
            return
        order = {n: f"{i:03d}" for i, n in enumerate(self.cfg.tasks)}  # the turn order of a lockstep robot
        left, lock = [len(names)], threading.Lock()

        def learning(name: str) -> None:
            with self.threads.participant(order[name]):
                try:
                    run(name)
                except BaseException:
                    done.set()
                    raise
                with lock:  # the last one ends the side tasks while it still has its turn: a fixed step
                    left[0] -= 1
                    if not left[0]:
                        done.set()

        def serving(name: str, how: str) -> None:
            with self.threads.participant(order[name]):
                side(name, how)

        workers = len(names) + len(sides)
        with self.threads.fork(workers), ThreadPoolExecutor(workers, thread_name_prefix="confsm-task") as pool:
            futures = [pool.submit(serving, n, how) for n, how in sides.items()]
            futures += [pool.submit(learning, n) for n in names]
            for f in futures:
                f.result()  # re-raises a task's error
