"""A task's state and command spaces: distances between states, the reaching tolerance, the command box,
and the two kinds of command (section II-A).

U-space: `u* ~ U(Du) * G` (eq. 7, Table III), uniform in the command box. S-space: `u = Psi(s, s* - s)`
(eq. 6), clipped to the same box (our choice: Psi may extrapolate far outside what it was trained on).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from confsm.config import MotorConfig, TaskConfig

Model = Callable[[np.ndarray, np.ndarray], np.ndarray]
Distance = Callable[[np.ndarray, np.ndarray], np.ndarray]


def default_tolerance(kind: str) -> float:
    """The reaching tolerance of a state kind without `evaluation.tolerance`: 5 pixels, or 2 degrees."""
    return 5.0 if kind == "marker" else 2.0


def tolerance(task: TaskConfig) -> float:
    """Within this distance of its target a reaching trial succeeds (`evaluation.tolerance`, or the default)."""
    t = task.evaluation.tolerance
    return t if t is not None else default_tolerance(task.state.kind)


def state_distance(task: TaskConfig) -> Distance:
    """Distance between states (rows): mean over cameras of the pixel distance, or the norm in degrees."""
    if task.state.kind == "marker":
        n = len(task.state.cameras)

        def dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            d = (np.asarray(a, float) - np.asarray(b, float)).reshape(*np.shape(a)[:-1], n, 2)
            return np.linalg.norm(d, axis=-1).mean(-1)

        return dist
    return lambda a, b: np.linalg.norm(np.asarray(a, float) - np.asarray(b, float), axis=-1)


def command_box(motor: MotorConfig) -> tuple[float, float]:
    """The command domain Du * G, per joint (U-space commands are drawn in it, S-space ones clipped to it)."""
    return motor.low * motor.gain, motor.high * motor.gain


def u_space_command(motor: MotorConfig, motor_dim: int, rng: np.random.Generator) -> np.ndarray:
    """A U-space command: u* uniform in Du, times G (eq. 7)."""
    return rng.uniform(motor.low, motor.high, motor_dim) * motor.gain


def s_space_command(psi: Model, s: np.ndarray, goal: np.ndarray, box: tuple[float, float]) -> np.ndarray:
    """An S-space command toward `goal`: `clip(Psi(s, goal - s), box)` (eq. 6; not finite if Psi diverged)."""
    return np.clip(psi(s, goal - s), *box)


def state_unit(cfg: dict, task: str) -> str:
    """The unit of a run's task state, and so of its reaching and prediction errors: px (a camera's marker),
    deg (joints), or arm lengths (the planar arm's hand point, `planar.observe: hand`)."""
    if cfg.get("environment") == "planar" and (cfg.get("planar") or {}).get("observe") == "hand":
        return "arm lengths"
    return "px" if cfg["tasks"][task]["state"]["kind"] == "marker" else "deg"
