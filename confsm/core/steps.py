"""One exploration step as the learner records it (and the sample store keeps it: `confsm.run.store`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StepRecord:
    """One exploration step as stored.

    `mode` is "U" or "S"; `goal` the S-space desired state and `goal_cell` its flat cell index
    (neighbour generators). `e_u` (eq. 8), `e_s` (prediction error) and `e_p` (eq. 9-10: distance
    from the goal to the reached state, S-space steps) are None when not defined. `cell` is the
    flat confidence-grid index of `s`; `scored` says whether the step updated the confidence,
    and `c_control`, `c_prediction` are that cell's confidences after the step. `robot` is the
    instance of the robot that took the step (None: not known, e.g. the planar arm).
    """

    task: str
    epoch: int
    step: int
    time: float
    s: np.ndarray | None
    s_next: np.ndarray | None
    u_cmd: np.ndarray
    u: np.ndarray
    ds: np.ndarray | None
    mode: str
    goal: np.ndarray | None
    goal_cell: int | None
    clipped: bool
    valid: bool
    e_u: float | None
    e_s: float | None
    e_p: float | None
    cell: int | None
    scored: bool
    c_control: float | None
    c_prediction: float | None
    robot: str | None = None
