"""Choosing a command: U-space babbling or an S-space goal, switched by confidence (section II-A, II-C).

U-space: `u* ~ U(Du) * G` (eq. 7, Table III). S-space: a desired state `s*` from a goal generator,
then `u = Psi(s, s* - s)` (eq. 6). In `active` mode a step is S-space with probability C (of the
current cell or the global value); `passive` is U-space only.

Our choices where the paper is silent: an S-space command is clipped to the U-space domain
`[low, high] * G` (Psi may extrapolate far outside what it was trained on); a step whose state is
not visible, or for which no goal cell is left, is a U-space step.

Beyond the paper (issue #16): with `pursuit_steps` N > 1 an S-space goal, once drawn, is pursued
in closed loop for the next N - 1 steps too (while the state is seen), then a new draw is made.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from confsm.config import ExplorationConfig, MotorConfig
from confsm.core.confidence import ConfidenceMap
from confsm.core.state_space import command_box, s_space_command, u_space_command

GoalGenerator = Callable[["Explorer", np.ndarray, ConfidenceMap], "tuple[np.ndarray, tuple[int, ...] | None] | None"]


def _neighbour(explorer: Explorer, s: np.ndarray, cmap: ConfidenceMap, best: Callable) -> tuple | None:
    cells = [c for c in cmap.neighbours(cmap.cell(s)) if c not in explorer.given_up]
    if not cells:
        return None
    values = np.array([cmap[c] for c in cells])
    ties = np.flatnonzero(values == best(values))
    cell = cells[int(explorer.rng.choice(ties))] if len(ties) > 1 else cells[int(ties[0])]
    return cmap.centre(cell), cell


def most_confident_neighbour(explorer: Explorer, s: np.ndarray, cmap: ConfidenceMap):
    """The paper's literal James rule: the centre of the most confident neighbouring cell (ties at random)."""
    return _neighbour(explorer, s, cmap, np.max)


def least_confident_neighbour(explorer: Explorer, s: np.ndarray, cmap: ConfidenceMap):
    """What the rule's next sentence describes: the centre of the least confident neighbouring cell."""
    return _neighbour(explorer, s, cmap, np.min)


def fixed_goal(explorer: Explorer, s: np.ndarray, cmap: ConfidenceMap):
    """A fixed desired state (iCub fixation: the centre of both views)."""
    return np.asarray(explorer.cfg.goal_state, dtype=float), None


def uniform_goal(explorer: Explorer, s: np.ndarray, cmap: ConfidenceMap):
    """A desired state uniform at random over the state range (iCub reaching), new at every S-space step."""
    return explorer.rng.uniform(explorer.state_low, explorer.state_high), None


GOALS: dict[str, GoalGenerator] = {
    "most_confident_neighbour": most_confident_neighbour,
    "least_confident_neighbour": least_confident_neighbour,
    "fixed": fixed_goal,
    "uniform": uniform_goal,
}


@dataclass
class Choice:
    """A command chosen for one step. `goal` and `goal_cell` are set for S-space steps (a cell
    only for the neighbour generators)."""

    u: np.ndarray
    mode: str  # "U" or "S"
    goal: np.ndarray | None = None
    goal_cell: tuple[int, ...] | None = None


class Explorer:
    """Command selection for one task; `rng` is the task's exploration generator.

    `given_up` holds the goal cells abandoned after `give_up_after_clipped` clipped S-space
    steps toward them (the neighbour generators skip them for the rest of the run).
    """

    def __init__(
        self,
        cfg: ExplorationConfig,
        motor: MotorConfig,
        motor_dim: int,
        state_low: np.ndarray,
        state_high: np.ndarray,
        rng: np.random.Generator,
    ):
        self.cfg, self.motor, self.motor_dim, self.rng = cfg, motor, motor_dim, rng
        self.state_low, self.state_high = np.asarray(state_low, float), np.asarray(state_high, float)
        self.goal_fn = GOALS[cfg.goal]
        self.clipped_tries: dict[tuple[int, ...], int] = {}
        self.given_up: set[tuple[int, ...]] = set()
        self.pursuit: tuple[np.ndarray, tuple[int, ...] | None, int] | None = None  # goal, cell, steps left

    def u_space(self) -> np.ndarray:
        """u* uniform in Du, times G."""
        return u_space_command(self.motor, self.motor_dim, self.rng)

    def choose(
        self,
        s: np.ndarray | None,
        p_s_space: float,
        cmap: ConfidenceMap,
        psi: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> Choice:
        """U-space, or with probability `p_s_space` (active mode, visible state) S-space toward a goal."""
        box = command_box(self.motor)
        if self.pursuit is not None and s is not None and self.cfg.mode == "active":
            s_star, cell, left = self.pursuit
            self.pursuit = (s_star, cell, left - 1) if left > 1 else None
            return Choice(s_space_command(psi, s, s_star, box), "S", s_star, cell)
        self.pursuit = None
        if self.cfg.mode == "passive" or s is None or not self.rng.random() < p_s_space:
            return Choice(self.u_space(), "U")
        goal = self.goal_fn(self, s, cmap)
        if goal is None:
            return Choice(self.u_space(), "U")
        s_star, cell = goal
        if self.cfg.pursuit_steps > 1:
            self.pursuit = (s_star, cell, self.cfg.pursuit_steps - 1)
        return Choice(s_space_command(psi, s, s_star, box), "S", s_star, cell)

    def record(self, choice_mode: str, goal_cell: tuple[int, ...] | None, clipped: bool) -> None:
        """Count clipped S-space steps toward a goal cell; give the cell up after N of them."""
        n = self.cfg.give_up_after_clipped
        if n <= 0 or choice_mode != "S" or goal_cell is None or not clipped:
            return
        self.clipped_tries[goal_cell] = self.clipped_tries.get(goal_cell, 0) + 1
        if self.clipped_tries[goal_cell] >= n:
            self.given_up.add(goal_cell)
