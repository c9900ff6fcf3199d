"""The environment protocol: all the learner core knows about a robot.

One environment serves one task (a motor group and its state). The HAL-backed robot
(`confsm/hal_env.py`) and the numpy planar arm (`confsm/planar.py`) implement it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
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
    the command was sent.
    """

    s: np.ndarray | None
    s_next: np.ndarray | None
    u_commanded: np.ndarray
    u_executed: np.ndarray
    clipped: bool
    time: float

    @property
    def valid(self) -> bool:
        return self.s is not None and self.s_next is not None

    @property
    def ds(self) -> np.ndarray | None:
        return self.s_next - self.s if self.valid else None


@runtime_checkable
class Environment(Protocol):
    """A robot as the learner sees it; the environment paces itself in robot time."""

    state_dim: int
    motor_dim: int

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
