"""The direct robot: the MuJoCo world in process with the emulated cards' axes and robot time, no bus, no cameras
on Zenoh.

`confsm.envs.direct` (the learner's `environment: direct`) loads `DirectRobot` by name, as the CLI loads
a robot driver, and runs each task on it the way `confsm.envs.hal.HalEnvironment` runs it on the HAL:

- joints move along the emulated card's own minimum-jerk trajectory (`drivers.can.card.Axis`: the same
  object the firmware uses, ticked every 1 ms of robot time after the physics, as the lockstep daemon
  does), to targets rounded to encoder ticks at the speed the host driver sends (`ref_speed`, quantised
  as the POSITION_MOVE speed field is); joints read as their encoders do (whole ticks);
- robot time is `sim.epoch` (default: the wall time at start) plus the world's time.

It is the HAL's baseline: the same world and control law, without CAN frames, Zenoh or a clock service.
Every MuJoCo call (and the OpenGL context of the renderers) runs in one world thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from drivers.can import protocol as p
from drivers.can.card import Axis
from drivers.robot import RobotConfig
from sim_bridge.world import MS, World


class DirectRobot:
    """The world, one firmware axis per configured joint, and robot time; MuJoCo in one thread."""

    def __init__(self, robot: RobotConfig):
        self.cfg = robot
        self._exec = ThreadPoolExecutor(1, thread_name_prefix=f"direct-{robot.name}")
        self.world: World = self.call(World, robot)
        self.epoch = self.world.sim.epoch if self.world.sim.epoch is not None else round(time.time(), 3)
        self.joint_cfg = {j.name: j for part in robot.can.parts.values() for j in part.joints}
        self.axes: dict[str, Axis] = {}
        self.ref_speed = {n: j.ref_speed for n, j in self.joint_cfg.items()}
        self.lock = threading.RLock()  # world time and axes; the scheduler holds it while advancing

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run `fn(*args)` in the world thread and return its result."""
        return self._exec.submit(fn, *args).result()

    @property
    def now(self) -> float:
        return self.epoch + self.world.time

    def enable(self, names: list[str]) -> None:
        """Put joints in position mode, holding where they are (as SET_CONTROL_MODE on their boards does)."""
        with self.lock:
            for n in names:
                if n not in self.axes:
                    ax = Axis(self.joint_cfg[n], self.world.joints[n])
                    ax.enter(p.ControlMode.POSITION, self.world.time)
                    j = self.joint_cfg[n]
                    lo, hi = p.limit_ticks(j.min, j.max, ax.tpd)  # as the host driver's open() sets them
                    ax.set_limit(p.Cmd.SET_MIN_POSITION, lo, self.world.time)
                    ax.set_limit(p.Cmd.SET_MAX_POSITION, hi, self.world.time)
                    self.axes[n] = ax

    def encoders(self, names: list[str]) -> np.ndarray:
        """Degrees, whole encoder ticks (what a POSITION broadcast carries)."""
        with self.lock:
            return np.array([self.axes[n].encoder() / self.axes[n].tpd for n in names])

    def position_move(self, targets: Sequence[float], joints: Sequence[str]) -> float:
        """Plan the moves to `targets` (deg) of `joints` as their cards would (the speed as the host driver's
        POSITION_MOVE field carries `ref_speed`); the world time (s) the last of them ends (first 1 ms tick)."""
        with self.lock:
            now, end = self.world.time, self.world.time
            for deg, n in zip(targets, joints, strict=True):
                ax = self.axes[n]
                speed = p.speed_ticks(p.speed_field(self.ref_speed[n] * ax.tpd))
                ax.move(now, float(round(deg * ax.tpd)), speed)
                end = max(end, ax.ends_at)
            return math.ceil(end / MS - 1e-6) * MS

    def advance_to(self, t_world: float) -> None:
        """Step physics and the axes 1 ms at a time up to world time `t_world`."""
        with self.lock:
            target = math.ceil(t_world / MS - 1e-6)
            if target > self.world.ms:
                self.call(self._advance, target)

    def _advance(self, target_ms: int) -> None:
        world, axes = self.world, list(self.axes.values())
        while world.ms < target_ms:
            world.step_ms()
            now = world.time
            for ax in axes:
                ax.step(now)

    def render(self, camera: str) -> np.ndarray:
        with self.lock:
            return self.call(self.world.render, camera)

    def close(self) -> None:
        if self._exec is not None:
            self.call(self.world.close)
            self._exec.shutdown()
            self._exec = None
