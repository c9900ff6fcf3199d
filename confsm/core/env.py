"""The environment protocol: all the learner core knows about a robot.

One environment serves one task (a motor group and its state). The HAL-backed robot
(`confsm/envs/hal.py`), the direct simulator (`confsm/envs/direct.py`) and the numpy planar arm
(`confsm/envs/planar.py`) implement it; so can a user's own arm (docs/adding-an-environment.md).

What an environment offers beyond the protocol's methods it declares in `capabilities` (checked at
start against the options and evaluators a run uses, `confsm.compose.check_environments`):
- `POSTURE`: its transitions carry the joint positions `q` and `q_next`, which the posture-conditioned
  models, `memory_start`, `episode_steps` and the nearest-neighbour baselines read;
- `WORKSPACE`: it implements `WorkspaceEnvironment` (`workspace_targets`, `project`, `home`), which the
  workspace evaluator (`confsm.evaluation.metrics.WorkspaceEvaluator`) needs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Transition:
    """One executed step.

    `s` is the state the environment last observed before moving (by `observe()` or as the
    previous step's `s_next`), i.e. the state the command was chosen from; `s_next` the state
    after the motion. Either is None when the marker was not visible: such a step is recorded
    but not learned from. `u_commanded` is the displacement asked for (degrees, motor order),
    `u_executed` the measured displacement (the card stops a target beyond a limit at the limit);
    `clipped` says whether any joint's target lay beyond a limit. `time` is the robot time (seconds)
    the command was sent. `q` and `q_next` are the joint positions (degrees, motor order) before and
    after the motion, given by an environment with the `POSTURE` capability (else None).
    `unconfirmed` is why the robot did not confirm the motion (the step is then stored invalid), or None.
    """

    s: np.ndarray | None
    s_next: np.ndarray | None
    u_commanded: np.ndarray
    u_executed: np.ndarray
    clipped: bool
    time: float
    q: np.ndarray | None = None
    q_next: np.ndarray | None = None
    unconfirmed: str | None = None

    @property
    def valid(self) -> bool:
        return self.s is not None and self.s_next is not None

    @property
    def ds(self) -> np.ndarray | None:
        return self.s_next - self.s if self.valid else None


POSTURE = "posture"
WORKSPACE = "workspace"
CAPABILITIES = {  # what each capability means, for the messages that name one an environment lacks
    POSTURE: "transitions that carry the joint positions q and q_next",
    WORKSPACE: "a WorkspaceEnvironment: workspace_targets(n, seed), project(q), home",
}


@runtime_checkable
class Environment(Protocol):
    """A robot as the learner sees it; the environment paces itself in robot time.

    Subclass it to inherit the default `capabilities` (none) or declare your own (a class attribute,
    or a property where they depend on the configuration).
    """

    state_dim: int
    motor_dim: int
    capabilities: frozenset[str] = frozenset()

    def observe(self) -> np.ndarray | None:
        """The current state, or None when it cannot be seen."""

    def step(self, u: np.ndarray) -> Transition:
        """Move the joints by `u` degrees from where they are (clipped to the joint limits) and
        return the transition; waits until the motion is done and the next state is observed."""

    def joint_positions(self) -> np.ndarray:
        """Joint angles in degrees, motor order."""

    def move_to(self, q: np.ndarray) -> None:
        """Move to absolute joint angles `q` (degrees) and wait (evaluation from a fixed start)."""

    def close(self) -> None:
        """Release the environment's resources."""


def declared(env: Environment | type[Environment]) -> tuple[str, frozenset[str]]:
    """What the start checks read of an environment (or of its class, where its capabilities are the class's):
    its class name and the capabilities it declares."""
    cls = env if isinstance(env, type) else type(env)
    return cls.__name__, frozenset(env.capabilities)


@runtime_checkable
class WorkspaceEnvironment(Environment, Protocol):
    """An environment with the `WORKSPACE` capability: goals over its whole reachable workspace."""

    def workspace_targets(self, n: int, seed: int) -> np.ndarray:
        """`n` states (rows) uniform over the reachable workspace, the same for the same `seed`."""

    def project(self, q: np.ndarray) -> np.ndarray:
        """The noise-free state at joint angles `q` (degrees): what a reaching error is measured on."""

    @property
    def home(self) -> np.ndarray:
        """The rest posture (degrees, motor order) each workspace reaching trial starts from."""


class TaskThreads(Protocol):
    """How the tasks' threads share a robot: a lockstep robot's clock (`drivers.clock.Clock`) runs them
    one at a time in the order of their keys, so that a run does not depend on thread scheduling."""

    def fork(self, n: int) -> AbstractContextManager[None]:
        """The calling thread hands its turn to `n` threads started in the block."""

    def participant(self, key: str) -> AbstractContextManager[None]:
        """Run the block in one of those threads."""


class FreeThreads:
    """`TaskThreads` for environments that need no coordination (the planar arm, a free-running robot)."""

    @contextlib.contextmanager
    def fork(self, n: int) -> Iterator[None]:
        yield

    @contextlib.contextmanager
    def participant(self, key: str) -> Iterator[None]:
        yield


class World(Protocol):
    """The robot side's whole state at a stop (a simulated world in lockstep: physics, cards, cameras, time).

    Fetched at each checkpoint, while every task thread is idle (a lockstep world stands still then), and
    loaded into the robot side before a resumed run's environments connect to it."""

    loaded: bytes | None  # the state loaded before the environments connected (None: none was)

    def fetch(self) -> bytes | None:
        """The state now; None when the robot side cannot give it (a real robot)."""

    def load(self, state: bytes) -> None:
        """Start the world from `state` when the learner's clock attaches; `loaded` stays None if it cannot."""


class RobotCheck(Protocol):
    """The watch on a robot side (`confsm.run.robot_watch.RobotWatch`) as a run sees it."""

    def check(self) -> None:
        """Raise `RobotLost` if the robot side has vanished."""


class Environments(Mapping[str, Environment]):
    """What an environment factory gives: {task: Environment}, with what a run needs of them together.

    `threads` says how the tasks' threads share the robot (default `FreeThreads`), `watch` is the watch on
    the robot side (None: nothing to watch), `world` the robot side's state saved with each checkpoint
    (None: none). `close()` releases them; by default each environment's `close`. A factory may return a
    plain mapping: it is taken as `Environments(mapping)`.
    """

    def __init__(
        self,
        envs: Mapping[str, Environment],
        threads: TaskThreads | None = None,
        watch: RobotCheck | None = None,
        world: World | None = None,
    ) -> None:
        self._envs = dict(envs)
        self.threads: TaskThreads = threads if threads is not None else FreeThreads()
        self.watch, self.world = watch, world

    def __getitem__(self, name: str) -> Environment:
        return self._envs[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._envs)

    def __len__(self) -> int:
        return len(self._envs)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
