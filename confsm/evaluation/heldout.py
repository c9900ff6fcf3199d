"""Held-out sets: data never used for training, to measure reaching, prediction and coverage on.

A held-out set (`HeldOut`) is built once per robot and task from a long random-babbling run with
its own seed (`build_heldouts`, the `confsm heldout` command) and saved beside the experiment config
(`heldout/<robot>_<task>.npz`, shared by every arm and seed of a comparison). It holds:
- `states`: every state the babbling saw: the reachable part of the state space;
- `pred_*`: random (s, u, ds) transitions for Phi's held-out prediction error;
- reaching trials: a start pose, the state seen there, and a target state. Our choice: each
  trial starts from its own fixed pose, the pose the babbling was in `horizon` steps before it
  reached the target. One command moves a joint at most G * max|Du| = 5 deg, so from one home
  pose a handful of steps could not cross the image; a start `horizon` steps away is reachable
  in `horizon` commands, and the trials cover the whole reachable space (one per reachable
  cell, spread by farthest-point sampling). For a task with a fixed goal (iCub fixation) the
  target is the goal and the trials differ in where the hand is (`scene`: the other tasks' poses).

A task whose state is joint angles moved by another task with a fixed goal (iCub reaching: the
gaze, moved by fixation) is "settled" by it: while its held-out set is built (nothing is learned
yet), a scripted `BroydenServo` of the settling task runs toward its goal after every command
before the state is read. `confsm/evaluation/metrics.py` measures the learned models on these sets.

A robot's set records what it was built on (`meta["built_on"]`: the robot's name and its simulator
model, None on a real robot); a set is only used on that body (`foreign_heldout`: a simulator's set
on the same simulator model, a real robot's on the same real robot; a set from before this record
was taken on a simulator). An evaluation uses the first `evaluation.targets` trials of its set.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from confsm.config import BUILTIN_EVALUATORS, ROBOT_ENVIRONMENTS
from confsm.core.confidence import ConfidenceMap
from confsm.core.state_space import command_box, state_distance, tolerance, u_space_command
from drivers.config import ConfigError

if TYPE_CHECKING:
    from confsm.config import ExperimentConfig, TaskConfig
    from confsm.core.env import Environment
    from drivers.robot import RobotConfig


# --- the held-out set -----------------------------------------------------------------------
@dataclass
class HeldOut:
    """One task's held-out data (see the module docstring); `scene` maps other tasks to their poses per trial."""

    task: str
    states: np.ndarray
    pred_s: np.ndarray
    pred_u: np.ndarray
    pred_ds: np.ndarray
    start_q: np.ndarray
    start_s: np.ndarray
    targets: np.ndarray
    scene: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def trials(self, idx: np.ndarray) -> HeldOut:
        """The same set with only the trials `idx`."""
        return HeldOut(
            task=self.task,
            states=self.states,
            pred_s=self.pred_s,
            pred_u=self.pred_u,
            pred_ds=self.pred_ds,
            start_q=self.start_q[idx],
            start_s=self.start_s[idx],
            targets=self.targets[idx],
            scene={k: v[idx] for k, v in self.scene.items()},
            meta=dict(self.meta),
        )

    def save(self, path: str | Path) -> None:
        from confsm.run.store import atomic_write_bytes

        arrays = {k: getattr(self, k) for k in ("states", "pred_s", "pred_u", "pred_ds", "start_q", "start_s")}
        arrays["targets"] = self.targets
        arrays.update({f"scene.{k}": v for k, v in self.scene.items()})
        arrays["meta"] = np.array(json.dumps({"task": self.task, **self.meta}))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> HeldOut:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            scene = {k[len("scene.") :]: z[k] for k in z.files if k.startswith("scene.")}
            keys = ("states", "pred_s", "pred_u", "pred_ds", "start_q", "start_s", "targets")
            return cls(task=meta.pop("task"), scene=scene, meta=meta, **{k: z[k] for k in keys})


def heldout_path(cfg: ExperimentConfig, experiment_path: str | Path, task: str) -> Path:
    """Where the held-out set of `task` lives: `evaluation.heldout`, or `heldout/<body>_<task>.npz`, the body
    being the robot config's file name, `planar`, or an environment factory's name (`pkg.mod:make`:
    `pkg.mod_make`)."""
    base = Path(experiment_path).resolve().parent
    given = cfg.tasks[task].evaluation.heldout
    if given:
        return base / given
    if cfg.environment in ROBOT_ENVIRONMENTS and cfg.robot:
        body = Path(cfg.robot).stem
    else:
        body = re.sub(r"[^\w.-]", "_", cfg.environment)
    return base / "heldout" / f"{body}_{task}.npz"


def built_on(robot: RobotConfig) -> dict[str, str | None]:
    """What a robot's held-out set records it was built on: the robot's name and simulator model (None: real)."""
    return {"robot": robot.name, "simulator": robot.sim.get("model") if robot.sim else None}


def foreign_heldout(ho: HeldOut, robot: RobotConfig) -> str | None:
    """Why `ho` is not a set of `robot` (None: it is): a simulator's set on another simulator model or on a
    real robot, or a real robot's on another robot."""
    now, was = built_on(robot), ho.meta.get("built_on")
    if was is None:  # a set from before the record: every one was taken on a simulator
        return None if now["simulator"] is not None else f"built on a simulator, not on {_body(now)}"
    if was == now or (now["simulator"] is not None and was["simulator"] == now["simulator"]):
        return None
    return f"built on {_body(was)}, not on {_body(now)}"


def _body(b: dict[str, str | None]) -> str:
    return f"real robot {b['robot']}" if b["simulator"] is None else f"simulator {b['simulator']}"


def needs_heldout(task: TaskConfig) -> bool:
    """Whether a task's evaluators may read a held-out set: not when it names built-ins other than `heldout`
    only (`kind: workspace` draws its targets by `evaluation.seed`: nothing to build or commit)."""
    kinds = task.evaluation.kinds()
    return "heldout" in kinds or not all(k in BUILTIN_EVALUATORS for k in kinds)


def load_heldouts(cfg: ExperimentConfig, experiment_path: str | Path) -> dict[str, HeldOut]:
    """Every task's held-out set, its first `evaluation.targets` trials; a missing file is an error that says
    how to build it, a set of other dimensions or with fewer trials a ConfigError naming the field."""
    out = {}
    for name, task in cfg.tasks.items():
        if not needs_heldout(task):
            continue
        path = heldout_path(cfg, experiment_path, name)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no held-out set for task {name}; build it with `confsm heldout`")
        ho = HeldOut.load(path)
        if ho.states.shape[1] != task.state_dim or ho.start_q.shape[1] != task.motor_dim:
            raise ConfigError(
                str(experiment_path),
                f"tasks.{name}.evaluation.heldout",
                f"a set of {task.state_dim}-D states and {task.motor_dim}-D poses (the task's); {path} has "
                f"{ho.states.shape[1]}-D and {ho.start_q.shape[1]}-D",
                str(path),
            )
        n, held = task.evaluation.targets, len(ho.targets)
        if n > held:
            raise ConfigError(
                str(experiment_path),
                f"tasks.{name}.evaluation.targets",
                f"at most {held}, the reaching trials of {path} (`confsm heldout` builds a set with more)",
                n,
            )
        # The trials are in farthest-point order: any prefix is itself spread out.
        out[name] = ho.trials(np.arange(n)) if n < held else ho
    return out


def save_heldouts(cfg: ExperimentConfig, experiment_path: str | Path, heldouts: Mapping[str, HeldOut]) -> list[Path]:
    paths = []
    for name, ho in heldouts.items():
        path = heldout_path(cfg, experiment_path, name)
        ho.save(path)
        paths.append(path)
    return paths


def write_heldouts(
    cfg: ExperimentConfig,
    experiment_path: str | Path,
    envs: Mapping[str, Environment],
    progress: Callable[[str], None] | None = None,
    tasks: Sequence[str] | None = None,
) -> list[Path]:
    """`confsm heldout EXPERIMENT.yaml`: build the held-out sets of `tasks` (default: all) on `envs` and
    save each beside the experiment file as soon as it is built; a robot's sets record the robot
    (`built_on`: its config with the experiment's `robot_overrides`). The babbling takes its seeds from
    `evaluation.seed`, not from the experiment's seed; on the planar arm (noise-free by default) the
    environments' own seed does not matter."""
    paths = []
    body = {}
    if cfg.environment in ROBOT_ENVIRONMENTS:
        from drivers.robot import load_robot

        body = {"built_on": built_on(load_robot(Path(experiment_path).parent / cfg.robot, cfg.robot_overrides))}

    def save(name: str, ho: HeldOut) -> None:
        ho.meta.update(body)
        paths.extend(save_heldouts(cfg, experiment_path, {name: ho}))

    build_heldouts(cfg, envs, progress, tasks, on_built=save)
    return paths


# --- a scripted controller (nothing is learned yet) -----------------------------------------
class BroydenServo:
    """A scripted controller toward a fixed goal for building held-out sets (nothing is learned yet).

    The Jacobian ds/du is first estimated by finite differences (one probe and its return per
    joint), then refined by Broyden's rank-one update after every step; it is kept from one call to
    the next. `__call__` runs up to `steps` commands `-pinv(J) (s - goal)`, clipped to the command
    box, stopping early once `done(s)`, and returns the final state (None if the state was lost).
    """

    def __init__(
        self,
        env: Environment,
        goal: np.ndarray,
        box: tuple[float, float],
        done: Callable[[np.ndarray], bool] | None = None,
        probe: float = 2.0,
    ):
        self.env, self.goal, self.box, self.probe = env, np.asarray(goal, float), box, probe
        self.done = done or (lambda s: False)
        self.jac: np.ndarray | None = None

    def _estimate(self, s: np.ndarray) -> bool:
        cols = []
        for j in range(self.env.motor_dim):
            e = np.zeros(self.env.motor_dim)
            e[j] = self.probe
            tr = self.env.step(e)
            if not tr.u_executed[j]:  # at the upper limit: probe downward
                tr = self.env.step(-e)
            back = self.env.step(-tr.u_executed)
            if tr.s_next is None or back.s_next is None or not tr.u_executed[j]:
                return False
            cols.append((tr.s_next - s) / tr.u_executed[j])
        self.jac = np.stack(cols, 1)
        return True

    def __call__(self, steps: int) -> np.ndarray | None:
        s = self.env.observe()
        if s is None or (self.jac is None and not self._estimate(s)):
            return s
        s = self.env.observe()
        for _ in range(steps):
            if s is None or self.done(s):
                return s
            u = np.clip(-np.linalg.pinv(self.jac) @ (s - self.goal), *self.box)
            tr = self.env.step(u)
            if tr.s_next is not None and np.any(tr.u_executed):
                du = tr.u_executed
                self.jac += np.outer((tr.s_next - s) - self.jac @ du, du) / float(du @ du)
            s = tr.s_next
        return s


# --- building -------------------------------------------------------------------------------
@dataclass
class _Babble:
    q: np.ndarray  # (n + 1, nm) poses, before each step and after the last
    s: np.ndarray  # (n + 1, ns) states there, NaN rows where not seen
    u: np.ndarray  # (n, nm) executed commands
    scene: dict[str, np.ndarray]  # other tasks' poses at each of the n + 1 instants
    clean: np.ndarray  # (n,) whether step k's state change is its command's alone (no scene move in between)


def _babble(
    env: Environment,
    task: TaskConfig,
    n: int,
    rng: np.random.Generator,
    settle: Callable[[], np.ndarray | None] | None = None,
    scene_envs: Mapping[str, Environment] | None = None,
    between: Callable[[int], bool] | None = None,
) -> _Babble:
    """`n` U-space steps (`u* ~ U(Du) * G`); `between(k)` runs before step k and says whether it moved the scene."""
    scene_envs = scene_envs or {}
    nan = np.full(task.state_dim, np.nan)

    def state(s: np.ndarray | None) -> np.ndarray:
        return nan if s is None else np.asarray(s, float)

    q, s, u = [env.joint_positions()], [state(settle() if settle else env.observe())], []
    scene = {k: [e.joint_positions()] for k, e in scene_envs.items()}
    clean = np.ones(n, bool)
    for k in range(n):
        if between is not None and between(k):
            q[-1], s[-1] = env.joint_positions(), state(settle() if settle else env.observe())
            for name, e in scene_envs.items():
                scene[name][-1] = e.joint_positions()
            if k:
                clean[k - 1] = False
        tr = env.step(u_space_command(task.motor, task.motor_dim, rng))
        u.append(tr.u_executed)
        q.append(env.joint_positions())
        s.append(state(settle() if settle else tr.s_next))
        for name, e in scene_envs.items():
            scene[name].append(e.joint_positions())
    return _Babble(np.array(q), np.array(s), np.array(u), {k: np.array(v) for k, v in scene.items()}, clean)


def _farthest(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of `k` rows spread by farthest-point sampling (first row at random), in the order picked:
    any prefix is itself spread out."""
    if len(points) <= k:
        return np.arange(len(points))
    chosen = [int(rng.integers(len(points)))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < k:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.array(chosen)


def _seen_and_picked(
    task: TaskConfig, b: _Babble, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The instants whose state was seen (mask), the clean seen transitions, and the prediction samples
    drawn from them (indices of their first instant)."""
    seen = ~np.isnan(b.s).any(1)
    trans = np.flatnonzero(seen[:-1] & seen[1:] & b.clean)
    return seen, trans, rng.permutation(trans)[: task.evaluation.prediction_samples]


def _heldout_from(
    name: str, task: TaskConfig, b: _Babble, rng: np.random.Generator, meta: dict[str, Any], n_trials: int | None
) -> HeldOut:
    """Pick `n_trials` trials (all candidates if None), in farthest-point order, and the prediction
    samples from a babbling run."""
    ev, dist = task.evaluation, state_distance(task)
    seen, trans, pick = _seen_and_picked(task, b, rng)
    cmap = ConfidenceMap(task.confidence.grid, np.asarray(task.state_low), np.asarray(task.state_high))
    h = ev.horizon
    fixed = task.exploration.goal == "fixed"
    if fixed:
        # The target is the goal; a start is any pose the state is seen from, within what `horizon`
        # babbling steps cover (h times the 90th percentile of one step's state change).
        goal = np.asarray(task.exploration.goal_state, float)
        reach = h * np.quantile(dist(b.s[trans + 1], b.s[trans]), 0.9) if len(trans) else 0.0
        starts = np.flatnonzero(seen)
        starts = starts[dist(b.s[starts], goal) <= reach]
        ends = starts
        targets = np.tile(goal, (len(starts), 1))
    else:
        broken = np.concatenate([[0], np.cumsum(~b.clean)])  # scene moves before each instant
        ends = np.flatnonzero(seen[h:] & seen[:-h] & (broken[h:] == broken[:-h])) + h
        starts = ends - h
        targets = b.s[ends]
    if len(starts) == 0:
        raise RuntimeError(f"task {name}: the babbling run gave no usable reaching trial")
    if fixed:
        cand = np.arange(len(starts))  # spread over where the start states lie
    else:  # one candidate per cell of the target: the pair farthest apart
        d = dist(b.s[starts], targets)
        best: dict[int, int] = {}
        for i, e in enumerate(ends):
            c = cmap.index(cmap.cell(b.s[e]))
            if c not in best or d[i] > d[best[c]]:
                best[c] = i
        cand = np.array(sorted(best.values()))
    sel = cand[_farthest(b.s[ends[cand]], len(cand) if n_trials is None else n_trials, rng)]
    return HeldOut(
        task=name,
        states=b.s[seen],
        pred_s=b.s[pick],
        pred_u=b.u[pick],
        pred_ds=b.s[pick + 1] - b.s[pick],
        start_q=b.q[starts[sel]],
        start_s=b.s[starts[sel]],
        targets=targets[sel],
        scene={k: v[starts[sel]] for k, v in b.scene.items()},
        meta={**meta, "horizon": h, "babbling_steps": len(b.u), "seen": int(seen.sum())},
    )


def _servo_checked(
    ho: HeldOut, env: Environment, task: TaskConfig, scene_envs: Mapping[str, Environment], n: int
) -> HeldOut:
    """For a fixed goal: keep the first `n` trials that a scripted servo completes within `tolerance` in
    `steps - 1` commands, one to spare (a start's state distance to the goal says little about how far
    the joints must go)."""
    ev, dist = task.evaluation, state_distance(task)
    goal = np.asarray(task.exploration.goal_state, float)
    servo = BroydenServo(env, goal, command_box(task.motor))
    keep = []
    for i in range(len(ho.targets)):
        for k, e in scene_envs.items():
            e.move_to(ho.scene[k][i])
        env.move_to(ho.start_q[i])
        s = servo(max(1, ev.steps - 1))
        if s is not None and dist(s, goal) <= tolerance(task):
            keep.append(i)
            if len(keep) == n:
                break
    if not keep:
        raise RuntimeError(f"task {ho.task}: the scripted servo completed none of the candidate trials")
    return ho.trials(np.array(keep))


def _rest_trials(
    name: str, task: TaskConfig, b: _Babble, env: Environment, rng: np.random.Generator, meta: dict[str, Any]
) -> HeldOut:
    """`evaluation.start: rest` (issue #16): every trial starts from the rest pose `b.q[0]` (where the babbling
    started); the targets are seen states in farthest-point order, each kept if a `BroydenServo` (its
    Jacobian estimated at rest, reset before each try) reaches it within `tolerance` in `steps - 1`
    commands, one to spare, until `targets` are kept or 4 x `targets` were tried."""
    ev, dist, tol = task.evaluation, state_distance(task), tolerance(task)
    seen, _, pick = _seen_and_picked(task, b, rng)
    states, rest = b.s[seen], b.q[0]
    env.move_to(rest)
    start_s = env.observe()
    if start_s is None:
        raise RuntimeError(f"task {name}: the state is not seen at the rest pose {rest.tolist()}")
    servo = BroydenServo(env, start_s, command_box(task.motor), done=lambda s: float(dist(s, servo.goal)) <= tol)
    servo(0)  # only the finite-difference Jacobian at rest
    if servo.jac is None:
        raise RuntimeError(f"task {name}: the state was lost while probing the joints at the rest pose")
    jac_rest, keep = servo.jac.copy(), []
    for i in _farthest(states, 4 * ev.targets, rng):
        env.move_to(rest)
        servo.goal, servo.jac = states[i], jac_rest.copy()
        s = servo(max(1, ev.steps - 1))
        if s is not None and float(dist(s, states[i])) <= tol:
            keep.append(i)
            if len(keep) == ev.targets:
                break
    if not keep:
        raise RuntimeError(f"task {name}: the scripted servo reached none of the targets from the rest pose")
    n = len(keep)
    return HeldOut(
        task=name,
        states=states,
        pred_s=b.s[pick],
        pred_u=b.u[pick],
        pred_ds=b.s[pick + 1] - b.s[pick],
        start_q=np.tile(rest, (n, 1)),
        start_s=np.tile(start_s, (n, 1)),
        targets=states[np.array(keep)],
        scene={k: np.tile(v[0], (n, 1)) for k, v in b.scene.items()},
        meta={**meta, "start": "rest", "rest": rest.tolist(), "babbling_steps": len(b.u), "seen": int(seen.sum())},
    )


def _check_rest(name: str, task: TaskConfig, settled: bool) -> None:
    """Rest-pose trials need targets of the task's own (a fixed goal or a settled state has none to spread)."""
    if task.evaluation.start == "rest" and (settled or task.exploration.goal == "fixed"):
        raise ValueError(f"tasks.{name}.evaluation.start: rest needs targets of its own (no fixed goal, not settled)")


def build_heldout(env: Environment, task: TaskConfig, n_samples: int, seed: int, name: str = "task") -> HeldOut:
    """The held-out set of one independent task (James, the planar arm) from `n_samples` babbling steps."""
    rng = np.random.default_rng(seed)
    q0, ev = env.joint_positions(), task.evaluation
    _check_rest(name, task, False)
    b = _babble(env, task, n_samples, rng)
    if ev.start == "rest":
        ho = _rest_trials(name, task, b, env, rng, {"seed": seed})
        env.move_to(q0)
        return ho
    fixed = task.exploration.goal == "fixed"
    ho = _heldout_from(name, task, b, rng, {"seed": seed}, None if fixed else ev.targets)
    if fixed:
        ho = _servo_checked(ho, env, task, {}, ev.targets)
    env.move_to(q0)
    return ho


def _settled_state(
    cfg: ExperimentConfig, envs: Mapping[str, Environment], name: str, steps: int
) -> Callable[[], np.ndarray | None]:
    """The state of the settled task `name` after a `BroydenServo` of its settler has run up to `steps`
    commands: seen only once the settler is within twice its tolerance of its goal."""
    f = cfg.settlers()[name]
    t_f, env = cfg.tasks[f], envs[name]
    dist_f, goal_f = state_distance(t_f), np.asarray(t_f.exploration.goal_state, float)
    # Settled well inside the settling task's tolerance, or not seen (2x tolerance at worst).
    tight, tol = tolerance(t_f) / 5, 2 * tolerance(t_f)
    servo = BroydenServo(envs[f], goal_f, command_box(t_f.motor), lambda s: float(dist_f(s, goal_f)) <= tight)

    def settle() -> np.ndarray | None:
        s_f = servo(steps)
        return env.observe() if s_f is not None and dist_f(s_f, goal_f) <= tol else None

    return settle


def _moving_scene(
    cfg: ExperimentConfig, envs: Mapping[str, Environment], name: str, mover: str, seed: int
) -> Callable[[int], bool]:
    """`between(k)` for the babbling of `name`: a U-space step of the task `mover` (whose state `name`
    settles) every `interval ratio` steps, so that its part is seen in many places."""
    ratio = max(1, round(cfg.interval(mover) / cfg.interval(name)))
    rng, t_m, env = np.random.default_rng([seed, 7919]), cfg.tasks[mover], envs[mover]

    def between(k: int) -> bool:
        if k % ratio:
            return False
        env.step(u_space_command(t_m.motor, t_m.motor_dim, rng))
        return True

    return between


def build_heldouts(
    cfg: ExperimentConfig,
    envs: Mapping[str, Environment],
    progress: Callable[[str], None] | None = None,
    tasks: Sequence[str] | None = None,
    on_built: Callable[[str, HeldOut], None] | None = None,
) -> dict[str, HeldOut]:
    """The held-out sets of `tasks` (default: all), each from its own babbling run
    (`evaluation.babbling_steps`, `.seed`); `on_built(name, heldout)` is called as each is done.

    A settled task (iCub reaching) babbles with its state settled by a `BroydenServo` of its settler;
    the settler (iCub fixation) babbles while the settled task's joints take a U-space step every
    `interval ratio` of its steps, so the hand is seen in many places. Poses are restored after.
    """
    say = progress or (lambda _msg: None)
    settled = cfg.settlers()
    unknown = set(tasks or ()) - set(cfg.tasks)
    if unknown:
        raise ValueError(f"no task(s) {sorted(unknown)} in {cfg.name}")
    home = {n: e.joint_positions() for n, e in envs.items()}
    out: dict[str, HeldOut] = {}
    try:
        for name, task in cfg.tasks.items():
            if tasks is not None and name not in tasks:
                continue
            ev = task.evaluation
            _check_rest(name, task, name in settled)
            rng = np.random.default_rng([ev.seed, list(cfg.tasks).index(name)])
            n_babble = ev.babbling_steps or (400 if name in settled else 3000)
            say(f"held-out set for {name}: {n_babble} babbling steps")
            for n, e in envs.items():
                e.move_to(home[n])
            env = envs[name]
            others = {n: envs[n] for n in cfg.tasks if n != name}
            settle = _settled_state(cfg, envs, name, 2 * ev.settle_steps) if name in settled else None
            movers = [n for n, s in settled.items() if s == name]
            between = _moving_scene(cfg, envs, name, movers[0], ev.seed) if movers else None
            b = _babble(env, task, n_babble, rng, settle=settle, scene_envs=others, between=between)
            fixed = task.exploration.goal == "fixed"
            meta = {"seed": ev.seed, "settled_by": settled.get(name)}
            if ev.start == "rest":
                out[name] = _rest_trials(name, task, b, env, rng, meta)
            else:
                ho = _heldout_from(name, task, b, rng, meta, None if fixed else ev.targets)
                out[name] = _servo_checked(ho, env, task, others, ev.targets) if fixed else ho
            if on_built is not None:
                on_built(name, out[name])
            say(f"held-out set for {name}: {int(out[name].meta['seen'])} states seen, {len(out[name].targets)} trials")
    finally:
        for n, e in envs.items():
            e.move_to(home[n])
    return out
