"""Experiment config: the paper's parameters (Table III) as defaults, one task per motor group.

Every value the paper gives is the default here; where the paper is silent the default is
marked "our choice". Loaded with `drivers.config.load(ExperimentConfig, path, overrides)`,
so a bad value fails at start naming the file, the field and what was expected.
"""

from __future__ import annotations

import importlib.metadata
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from confsm.core.env import POSTURE
from drivers import config as _config


@dataclass
class StateConfig:
    """Where a task's state comes from.

    `marker`: the marker's pixel position (x, y) in each listed camera, concatenated in list
    order (James: one eye, 2-D; iCub fixation: left and right, 4-D). `marker_params` is handed
    to the marker detector unchanged (the HAL environment validates it).
    `joints`: encoder angles (degrees) of `joints` of `part` (iCub reaching: eye angles).
    """

    kind: Literal["marker", "joints"] = "marker"
    cameras: list[str] = field(default_factory=list)
    marker_params: dict[str, Any] = field(default_factory=dict)
    part: str | None = None
    joints: list[str] = field(default_factory=list)
    # Our reading of the paper's reaching state, "the gaze when fixating the hand": with a value, a
    # joint state counts only while the task that settles it (`ExperimentConfig.settlers`) has its
    # state within `fixated_within` of its goal (pixels, mean over cameras). A read waits up to
    # `fixated_wait` robot seconds for that, else the state is not seen (the step is not learned).
    fixated_within: float | None = None
    fixated_wait: float = 1.0

    @property
    def dim(self) -> int:
        return 2 * len(self.cameras) if self.kind == "marker" else len(self.joints)

    def validate(self) -> None:
        if self.kind == "marker" and not self.cameras:
            raise ValueError("state.cameras: at least one camera for a marker state")
        if self.kind == "joints" and (not self.part or not self.joints):
            raise ValueError("state.part and state.joints for a joint-angle state")
        if self.fixated_within is not None and (self.kind != "joints" or self.fixated_within <= 0):
            raise ValueError("state.fixated_within: a positive distance, for a joint-angle state only")
        if self.fixated_wait < 0:
            raise ValueError("state.fixated_wait >= 0")


@dataclass
class NetworkConfig:
    """The three-layer MLP of eq. 13-14, trained by plain gradient descent."""

    hidden: int = 100  # nh (Table III)
    eta: float = 0.05  # learning rate (Table III)
    tau: float = 1.0  # f(v) = tanh(v / tau) (eq. 14, Table III)
    init_range: float = 1.0  # Dw = [-1, 1] (Table III)
    # Our choice: the paper does not say how samples are presented. Minibatches drawn uniformly
    # from all samples so far; the gradient is the batch mean, so eta keeps its per-sample meaning.
    batch_size: int = 16
    # Our choice: ds is normalised by ds_fraction * (state_high - state_low). One step moves the
    # state by a small part of its range, so scaling by the whole span would leave Psi's ds
    # input near zero and make plain gradient descent at eta = 0.05 crawl.
    ds_fraction: float = 0.125
    # Beyond the paper (issue #16): `posture` conditions both models on the joint positions q,
    # Phi(s, q, u) and Psi(s, q, ds): on a redundant arm s does not determine the posture.
    context: Literal["none", "posture"] = "none"
    # Beyond the paper (issue #16): `local_linear` (with context: posture) replaces the two MLPs by a local
    # linear model over the `neighbours` samples nearest the posture: Phi(s, q, u) = J u with J fitted by
    # ridge least squares, Psi(s, q, ds) = J^T (J J^T + damping tr(J J^T) / 2 I)^-1 ds, scaled (not clipped)
    # into the command box. No iterations: `learn` only re-indexes the samples.
    kind: Literal["mlp", "local_linear"] = "mlp"
    neighbours: int = 30
    damping: float = 0.01
    # Per-joint weights of the posture distance of `local_linear` (None: all 1); e.g. each joint's lever,
    # the arm length beyond it, so that the joints that move the hand most decide what is near.
    posture_weights: list[float] | None = None
    # Issue #26 (`exploration.mode: active_goal_babbling`): learn those weights from the data, each joint's
    # mean local Jacobian column norm (starting from `posture_weights`).
    learn_weights: bool = True
    # Our choice: a fit that diverges to NaN is redone at half the rate, up to this many times
    # (`SensorimotorModels.fit`); 0 keeps the paper's eta whatever happens.
    divergence_retries: int = 4
    # A run stops (exit 1) after this many fits in a row that diverged at every rate (weights left as
    # they were): learning has stopped, going on would only store samples. 0: never stop.
    diverged_fits_stop: int = 3

    def validate(self) -> None:
        if self.hidden < 1 or self.batch_size < 1 or self.divergence_retries < 0 or self.diverged_fits_stop < 0:
            raise ValueError("hidden >= 1, batch_size >= 1, divergence_retries >= 0 and diverged_fits_stop >= 0")
        if self.eta <= 0 or self.tau <= 0 or self.init_range <= 0 or self.ds_fraction <= 0:
            raise ValueError("positive eta, tau, init_range and ds_fraction")


@dataclass
class MotorConfig:
    """U-space: u* uniform in Du = [low, high]^Nm, times gain G, in degrees of displacement."""

    low: float = -0.5  # Du (Table III)
    high: float = 0.5
    gain: float = 10.0  # G (Table III)

    def validate(self) -> None:
        if not self.low < self.high or self.gain <= 0:
            raise ValueError("low < high and a positive gain")


@dataclass
class ConfidenceConfig:
    """Eq. 11-12. Both a map over `grid` and a global value are kept; `kind` says which one
    gives the probability of an S-space step (the map is always kept for the figures and the
    neighbour goal generators)."""

    kind: Literal["map", "global"] = "map"
    grid: list[int] = field(default_factory=lambda: [8, 8])  # James: 8x8 cells (section III-B)
    # Our choice (sigma is not given): control error e_u in degrees of the motor command,
    # about a tenth of the command range G * (high - low) = 10 deg.
    sigma_u: float = 1.0
    # Our choice: prediction error in state units (pixels for a marker state).
    sigma_s: float = 3.0
    alpha: float = 0.1  # confidence gain (Table III)
    # Beyond the paper (issue #16): `outcome` scores control by what Psi's command would do, e_u :=
    # |Phi(s, Psi(s, ds)) - ds| in state units with `sigma_outcome` (None: sigma_s), instead of the
    # command error |Psi(s, ds) - u| (eq. 8), which stays large on a redundant arm however well it reaches.
    # `prediction`: e_u := |Phi(s, u) - ds|, for a Psi that is Phi's (pseudo-)inverse (`network.kind: local_linear`).
    control_error: Literal["command", "outcome", "prediction"] = "command"
    sigma_outcome: float | None = None

    def validate(self) -> None:
        if not self.grid or any(g < 1 for g in self.grid):
            raise ValueError("grid: one positive cell count per state dimension")
        if self.sigma_u <= 0 or self.sigma_s <= 0:
            raise ValueError("positive sigma_u and sigma_s")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError("alpha in [0, 1]")


# The exploration modes that move to absolute postures (`confsm/core/baselines.py`, `confsm/core/goal_learner.py`).
POSTURE_MODES = ("motor_babbling", "goal_babbling", "lp_goal_babbling", "active_goal_babbling")

Goal = Literal["most_confident_neighbour", "least_confident_neighbour", "fixed", "uniform"]


@dataclass
class ExplorationConfig:
    """How commands are chosen.

    `active`: S-space with probability C (eq. 7 and section II-C), else U-space; `passive`: U-space only.
    `goal`: the S-space desired state. `most_confident_neighbour` is the paper's literal James rule
    and the reference; `least_confident_neighbour` is what its next sentence describes; `fixed`
    (`goal_state`, iCub fixation) and `uniform` (random over the state range, iCub reaching).
    The three fixes measured on the prototype (SPEC.md) are off by default:
    `score_only_u_space` updates confidence only on U-space steps, `skip_clipped` leaves it alone
    on steps clipped at a joint limit, `give_up_after_clipped` N > 0 stops choosing a goal cell
    after N clipped S-space steps toward it (0 = never).
    """

    mode: Literal[
        "active", "passive", "motor_babbling", "goal_babbling", "lp_goal_babbling", "active_goal_babbling"
    ] = "active"
    goal: Goal = "most_confident_neighbour"
    # `center` (a marker state): the principal points of the state's cameras, from the robot config
    # (`load_experiment` puts the numbers in).
    goal_state: list[float] | Literal["center"] | None = None
    score_only_u_space: bool = False
    skip_clipped: bool = False
    give_up_after_clipped: int = 0
    # Beyond the paper (issue #16). `motor_babbling` / `goal_babbling`: the nearest-neighbour baselines
    # (`confsm/core/baselines.py`): random absolute postures, or the stored posture whose hand point is nearest
    # a random goal plus `nn_noise` degrees of Gaussian noise per joint (after `nn_bootstrap` random ones).
    # `pursuit_steps` N > 1: an S-space goal is pursued for up to N closed-loop steps (while within the
    # S-space draw) before a new one is chosen.
    nn_noise: float | None = None
    nn_bootstrap: int = 10
    pursuit_steps: int = 1
    # Issue #26, the baselines at their authors' settings (`confsm/core/baselines.py`): goal babbling's jitter is
    # `sigma_explo_ratio` of each joint's range where `nn_noise` is None (explauto: sigma_explo_ratio 0.1);
    # `lp_goal_babbling` draws goals from explauto's `discretized_progress` interest model (`interest_cells`
    # cells, `progress_window` competences each: its `default` 400 and 10).
    sigma_explo_ratio: float = 0.1
    interest_cells: int = 400
    progress_window: int = 10
    # Issue #26, `active_goal_babbling` (`confsm/core/goal_learner.py`): goals uniform or where competence
    # progresses (`interest: progress`); S-space with probability C (`s_space: false`: U-space only); the
    # forward model's inverse from the `inverse_candidates` postures nearest the goal in
    # `inverse_iterations` Gauss-Newton steps.
    interest: Literal["uniform", "progress"] = "uniform"
    s_space: bool = True
    inverse_candidates: int = 2
    inverse_iterations: int = 3
    # `episode_steps` N > 0 (issue #16, goal babbling's episodes with the paper's switch inside): every
    # N steps the arm returns to `home` (None: the middle of the joint box) in one command, which is
    # counted but not learned from, and a goal uniform over the state range is drawn; each step of the
    # episode is S-space toward it with probability C (eq. 7's switch), else U-space.
    episode_steps: int = 0
    home: list[float] | None = None
    # `memory_start` (with network.context: posture): the learner also keeps every posture it reached with
    # the state seen there (`confsm.core.baselines.NearestNeighbourModel`); an episode then starts from the
    # stored posture whose state is nearest its goal instead of `home`, and so does a workspace reaching
    # trial (one command from the rest posture, then the closed-loop S-space steps refine it).
    memory_start: bool = False

    def validate(self) -> None:
        if self.goal == "fixed" and self.goal_state is None:
            raise ValueError("goal_state for goal: fixed")
        if self.give_up_after_clipped < 0:
            raise ValueError("give_up_after_clipped >= 0 (0 = never)")
        if self.sigma_explo_ratio < 0 or (self.nn_noise is not None and self.nn_noise < 0):
            raise ValueError("sigma_explo_ratio >= 0 and nn_noise >= 0")
        if min(self.interest_cells, self.inverse_candidates) < 1 or self.progress_window < 2:
            raise ValueError("interest_cells >= 1, inverse_candidates >= 1 and progress_window >= 2")
        if self.inverse_iterations < 0:
            raise ValueError("inverse_iterations >= 0")


@dataclass
class EvaluationConfig:
    """Held-out evaluation of one task (all values our choice; the paper has no held-out metric).

    `heldout`: the held-out file, relative to the experiment file; None: `heldout/<robot>_<task>.npz`
    (`planar_<task>` on the planar arm, `<factory>_<task>` for an environment factory's). Building:
    `babbling_steps` U-space steps with `seed` (None: 3000, or 400 for a settled task, each of whose
    steps costs up to 2 `settle_steps` more motions),
    `targets` reaching trials whose start lies `horizon` babbling steps before the target,
    `prediction_samples` transitions. Evaluating: the set's first `targets` trials (a set with fewer is
    refused; `confsm.evaluation.heldout.load_heldouts`), `steps` closed-loop commands per trial, success
    within `tolerance` (None: 5 px for a marker state, 2 deg for joint angles), reaching every
    `every` epochs (and at the last one; each trial step costs robot time), `settle_steps` steps of
    the settling task after each command of a settled task. The defaults cost 16 x (1 + 4) = 80
    motions per evaluation: about 7 s wall on the unpaced James simulator, 80 s of robot time.
    """

    heldout: str | None = None
    babbling_steps: int | None = None
    seed: int = 2009
    targets: int = 16
    horizon: int = 3
    prediction_samples: int = 400
    steps: int = 4
    tolerance: float | None = None
    every: int = 1
    settle_steps: int = 5
    # Beyond the paper (issue #27): `beside` N > 0 adds the reaching trials of every N-th epoch the run does not
    # reach at itself, run on a twin of the run's environments in another process from that epoch's checkpoint
    # (`confsm.evaluation.beside`): a learning curve that leaves the run's robot, steps and samples untouched
    # and costs its wall time almost nothing on a second core. A simulated robot only (a real one has no twin).
    beside: int = 0
    # Beyond the paper (issue #16): `workspace_targets` > 0 adds the workspace evaluation of a planar
    # arm (`confsm.evaluation.metrics.WorkspaceEvaluator`): targets uniform over the reachable workspace, each
    # reached from the rest posture `home` in `workspace_steps` steps; error = distance from the target
    # to the (noise-free) hand point reached. Measured at the sample counts `at_samples` (empty: every epoch).
    workspace_targets: int = 0
    workspace_steps: int = 25
    at_samples: list[int] = field(default_factory=list)
    # Beyond the paper (issue #16): `start: rest` builds trials that all start from the rest pose (the
    # task's joints where the robot starts), with `targets` babbling states far apart over the reachable
    # state space (farthest-point order), each kept only if a scripted servo reaches it from rest within
    # `tolerance` in `steps - 1` commands. `babbling`: each trial starts `horizon` babbling steps before its target.
    start: Literal["babbling", "rest"] = "babbling"
    # The evaluators of this task, named as environments are (`confsm.evaluation.metrics.make_evaluators`): a
    # built-in (`heldout`, `workspace`: `BUILTIN_EVALUATORS`) or a `package.module:Class` subclassing
    # `confsm.evaluation.metrics.Evaluator`; one name or a list. None: `heldout`, and `workspace` with
    # workspace_targets.
    kind: str | list[str] | None = None

    def reaches(self, epoch: int, last: int) -> bool:
        """Whether the run's own evaluation at the task's epoch `epoch` (of `last`) runs the reaching trials."""
        return epoch % self.every == 0 or epoch == last

    def kinds(self) -> list[str]:
        """The names of this task's evaluators, in the order their metrics are merged."""
        if self.kind is None:
            return ["heldout", *(["workspace"] if self.workspace_targets > 0 else [])]
        return [self.kind] if isinstance(self.kind, str) else list(self.kind)

    def validate(self) -> None:
        if min(self.babbling_steps or 1, self.targets, self.horizon, self.prediction_samples, self.steps) < 1:
            raise ValueError("babbling_steps, targets, horizon, prediction_samples and steps >= 1")
        if self.every < 1 or self.settle_steps < 1:
            raise ValueError("every >= 1 and settle_steps >= 1")
        if self.beside < 0:
            raise _config.ConfigError("", "beside", "0 (none) or every how many epochs, >= 1", self.beside)
        if self.tolerance is not None and self.tolerance <= 0:
            raise ValueError("a positive tolerance")
        for name in self.kinds():
            if name not in BUILTIN_EVALUATORS and not is_object_name(name):
                raise _config.ConfigError("", "kind", f"{sorted(BUILTIN_EVALUATORS)} or 'package.module:Class'", name)
        if "workspace" in self.kinds() and self.workspace_targets < 1:
            raise _config.ConfigError("", "workspace_targets", ">= 1 for kind: workspace", self.workspace_targets)


@dataclass
class TaskConfig:
    """One learning process: a motor group (`joints` of `part`, in motor order) and a state."""

    part: str
    joints: list[str]
    state: StateConfig
    # Normalisation and confidence-grid range, one value per state dimension. Left out for a marker state:
    # each camera's image box, [0, 0] to [width, height], from the robot config (`load_experiment`).
    state_low: list[float] | None = None
    state_high: list[float] | None = None
    interval: float | None = None  # robot seconds between commands; None = the experiment's dt
    steps_per_epoch: int | None = None  # None = the experiment's K
    network: NetworkConfig = field(default_factory=NetworkConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    confidence: ConfidenceConfig = field(default_factory=ConfidenceConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    # The paper's iCub order, "fixation was run firstly, followed by the learning of the arm
    # reaching": a task `after` another runs its E epochs once that task's have ended; that task
    # (which needs a fixed goal) then acts as a servo toward its goal, learning nothing more, while
    # this one learns. Until its turn a task `waiting: hold`s still, or `babble`s in U-space with
    # nothing recorded (iCub: the arm shows the eyes its hand in varied poses).
    after: str | None = None
    waiting: Literal["hold", "babble"] = "hold"
    # Our choice: after this many steps in a row whose state was not seen (the hand out of view),
    # the task's joints go back to where they were when the run started, where the robot saw it;
    # also while serving. 0 = never (a random walk may then stay lost for long).
    home_after_lost: int = 0
    # Beyond the paper (issue #16): the task's absolute joint box (degrees, motor order), for the
    # posture-conditioned models (`network.context: posture`) and the nearest-neighbour baselines.
    joint_low: list[float] | None = None
    joint_high: list[float] | None = None

    @property
    def state_dim(self) -> int:
        return self.state.dim

    @property
    def motor_dim(self) -> int:
        return len(self.joints)

    def needed_capabilities(self) -> dict[str, tuple[Any, str]]:
        """{field: (its value, the environment capability it needs)} for the options of this task that
        need more of an environment than the protocol's methods (`confsm.core.env`)."""
        ex, out = self.exploration, {}
        if self.network.context == "posture":
            out["network.context"] = (self.network.context, POSTURE)
        if ex.mode in POSTURE_MODES:
            out["exploration.mode"] = (ex.mode, POSTURE)  # postures to remember and to move to
        if ex.memory_start:
            out["exploration.memory_start"] = (ex.memory_start, POSTURE)
        if ex.episode_steps > 0:
            out["exploration.episode_steps"] = (ex.episode_steps, POSTURE)  # the way home is from the posture
        return out

    def validate(self) -> None:
        n = self.state_dim
        if not self.joints:
            raise ValueError("joints: at least one joint")
        if (self.state_low is None or self.state_high is None) and self.state.kind != "marker":
            raise ValueError("state_low and state_high for a joint-angle state (only a marker state has defaults)")
        for box in (self.state_low, self.state_high):
            if box is not None and len(box) != n:
                raise ValueError(f"state_low and state_high with {n} values (the state dimension)")
        both = self.state_low is not None and self.state_high is not None
        if both and any(lo >= hi for lo, hi in zip(self.state_low, self.state_high, strict=True)):
            raise ValueError("state_low < state_high in every dimension")
        if len(self.confidence.grid) != n:
            raise ValueError(f"confidence.grid with {n} cell counts (the state dimension)")
        g = self.exploration.goal_state
        if g == "center" and self.state.kind != "marker":
            raise ValueError("exploration.goal_state: center for a marker state only")
        if isinstance(g, list) and len(g) != n:
            raise ValueError(f"exploration.goal_state with {n} values (the state dimension)")
        if self.interval is not None and self.interval <= 0:
            raise ValueError("a positive interval")
        if self.steps_per_epoch is not None and self.steps_per_epoch < 1:
            raise ValueError("steps_per_epoch >= 1")
        if self.home_after_lost < 0:
            raise ValueError("home_after_lost >= 0 (0 = never)")
        if self.network.kind == "local_linear" and self.network.context != "posture":
            raise ValueError("network.kind: local_linear needs network.context: posture")
        needs_box = self.network.context == "posture" or self.exploration.mode in POSTURE_MODES
        if needs_box and (self.joint_low is None or self.joint_high is None):
            raise ValueError("joint_low and joint_high for network.context: posture and the baselines")
        for box in (self.joint_low, self.joint_high):
            if box is not None and len(box) != self.motor_dim:
                raise ValueError(f"joint_low and joint_high with {self.motor_dim} values (one per joint)")


@dataclass
class PlanarConfig:
    """The pure-numpy planar arm (`confsm/envs/planar.py`), James-like by default.

    Links rotate in a vertical plane seen face-on by a pinhole camera at `distance`; joint 0 at
    `base` (metres in the plane, y up). Joint angles in degrees, relative to the previous link;
    0 points straight up. The defaults are our choice, James-like: a narrow joint box (60 and 80 deg,
    like the James config) moving the marker 3-5 px per degree over 41 of the 64 cells of an 8x8
    grid on a 320x240 image; the marker leaves the image in about a tenth of the joint box.
    """

    links: list[float] = field(default_factory=lambda: [0.3, 0.3])
    joint_min: list[float] = field(default_factory=lambda: [-30.0, 20.0])
    joint_max: list[float] = field(default_factory=lambda: [30.0, 100.0])
    home: list[float] = field(default_factory=lambda: [0.0, 60.0])
    base: list[float] = field(default_factory=lambda: [-0.2, -0.4])
    distance: float = 1.0  # camera to plane, metres
    focal: float = 600.0  # pixels
    width: int = 320
    height: int = 240
    noise_px: float = 0.0  # Gaussian pixel noise on the observed marker, standard deviation
    # Beyond the paper (issue #16, the redundant-arm benchmark): `hand` observes the hand point itself
    # (metres in the plane, no camera, always seen), angles measured from the x axis (0: the arm
    # straight along +x), with Gaussian noise of `hand_noise` (metres, standard deviation).
    observe: Literal["camera", "hand"] = "camera"
    hand_noise: float = 0.0

    def validate(self) -> None:
        if self.hand_noise < 0:
            raise ValueError("hand_noise >= 0")
        n = len(self.links)
        if n < 1 or any(v <= 0 for v in self.links):
            raise ValueError("links: at least one positive length")
        if not (len(self.joint_min) == len(self.joint_max) == len(self.home) == n):
            raise ValueError(f"joint_min, joint_max and home with {n} values (one per link)")
        if any(not lo <= h <= hi for lo, h, hi in zip(self.joint_min, self.home, self.joint_max, strict=True)):
            raise ValueError("joint_min <= home <= joint_max")
        if len(self.base) != 2 or self.distance <= 0 or self.focal <= 0 or self.width < 1 or self.height < 1:
            raise ValueError("base (x, y), positive distance, focal, width and height")
        if self.noise_px < 0:
            raise ValueError("noise_px >= 0")


# Environments built in, by name: `robot` and `planar` are composed by `confsm.compose`; an alias maps to
# the factory `confsm.compose` loads by name (a string, never an import: confsm does not import sim_bridge).
BUILTIN_ENVIRONMENTS: dict[str, str | None] = {
    "robot": None,
    "planar": None,
    "direct": "confsm.envs.direct:DirectEnvironments",
}
ROBOT_ENVIRONMENTS = frozenset({"robot", "direct"})  # the environments that need `robot:`
ENVIRONMENT_GROUP = "confsm.environments"  # entry points: name = "package.module:Class"
# Evaluators built in, by name (`EvaluationConfig.kind`), loaded by name as the environments are.
BUILTIN_EVALUATORS: dict[str, str] = {
    "heldout": "confsm.evaluation.metrics:HeldOutEvaluator",
    "workspace": "confsm.evaluation.metrics:WorkspaceEvaluator",
}
_DOTTED = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


def is_object_name(name: str) -> bool:
    """Whether `name` has the form `package.module:attr` (whether it imports is the composition root's)."""
    module, sep, attr = name.partition(":")
    return bool(sep and _DOTTED.match(module) and _DOTTED.match(attr))


def environment_entry_points() -> dict[str, str]:
    """{name: "module:attr"} of the installed `confsm.environments` entry points."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENVIRONMENT_GROUP)}


def check_environment_name(name: str) -> None:
    """A built-in name, an entry point of `confsm.environments`, or `package.module:Class` (form only: the
    composition root imports it)."""
    if name in BUILTIN_ENVIRONMENTS or is_object_name(name):
        return
    if ":" not in name and name in environment_entry_points():
        return
    known = sorted({*BUILTIN_ENVIRONMENTS, *environment_entry_points()})
    raise ValueError(f"environment: one of {known} or 'package.module:Class' (got {name!r})")


@dataclass
class ExperimentConfig:
    """E epochs of (K exploration steps on line per task, then L learning iterations off line)."""

    name: str
    tasks: dict[str, TaskConfig]
    # Where the tasks run, loaded by name (`confsm.compose.open_environments`): `robot` (the HAL: CAN
    # cards, cameras, robot clock), `direct` (the same MuJoCo world in process, no bus, no cameras:
    # `confsm.envs.direct:DirectEnvironments` on `sim_bridge.direct:DirectRobot`), `planar` (the numpy
    # arm), a `package.module:Class`, or a name in the entry-point group `confsm.environments`. A
    # factory is called with (experiment config, experiment path) and returns one environment per task.
    environment: str = "robot"
    # Path to a robot YAML, relative to this file (the CLI resolves it): for `robot` and `direct`.
    robot: str | None = None
    # `--set`-style overrides applied to the robot config for this experiment (e.g. run the
    # simulator unpaced, `sim.realtime_factor=max`); command-line `--set robot.X=V` come after.
    robot_overrides: list[str] = field(default_factory=list)
    planar: PlanarConfig = field(default_factory=PlanarConfig)
    seed: int = 0
    epochs: int = 20  # E (Table III)
    steps_per_epoch: int = 30  # K (Table III)
    iterations: int = 10000  # L (Table III)
    dt: float = 1.0  # seconds between commands (Table III)
    # The end-of-run figures (`confsm/run/figures.py`; `confsm report` draws them later from the run folder):
    # off, a run costs about its algorithm (issue #26 point 5).
    figures: bool = True
    # When the robot side's liveliness token vanishes (`confsm.run.robot_watch`): `exit` stops the run (exit
    # status 3, `--resume` continues it), `wait` waits for a robot side to come back and resumes then.
    # Also how long a learner started without a robot waits: `ClientTimeouts.connect`, or for ever.
    on_robot_lost: Literal["wait", "exit"] = "exit"

    def validate(self) -> None:
        if not self.tasks:
            raise ValueError("tasks: at least one task")
        check_environment_name(self.environment)
        if self.environment in ROBOT_ENVIRONMENTS and not self.robot:
            raise ValueError(f"robot: a robot YAML path for environment: {self.environment}")
        if self.epochs < 0 or self.steps_per_epoch < 1 or self.iterations < 0 or self.dt <= 0:
            raise ValueError("epochs >= 0, steps_per_epoch >= 1, iterations >= 0, dt > 0")
        if self.environment == "planar":
            for name, t in self.tasks.items():
                if t.state_dim != 2 or t.motor_dim != len(self.planar.links):
                    raise ValueError(
                        f"task {name}: a planar arm has a 2-D marker state and {len(self.planar.links)} joints"
                    )
        for name, t in self.tasks.items():
            if t.after is not None:
                if t.after not in self.tasks or t.after == name:
                    raise ValueError(f"tasks.{name}.after: another task's name (tasks: {sorted(self.tasks)})")
                if self.tasks[t.after].exploration.goal != "fixed":
                    raise ValueError(f"tasks.{name}.after: task {t.after} serves as a servo, so it needs goal: fixed")
            if t.state.fixated_within is not None and name not in self.settlers():
                raise ValueError(f"tasks.{name}.state.fixated_within: no task with a fixed goal moves {t.state.joints}")
        for name in self.tasks:
            self.stage(name)  # raises on a cycle of `after`

    def interval(self, task: str) -> float:
        t = self.tasks[task].interval
        return self.dt if t is None else t

    def steps(self, task: str) -> int:
        k = self.tasks[task].steps_per_epoch
        return self.steps_per_epoch if k is None else k

    def stage(self, task: str) -> int:
        """0 for a task that learns from the start, else one more than the stage of its `after` task."""
        seen = [task]
        while (after := self.tasks[seen[-1]].after) is not None:
            if after in seen:
                raise ValueError(f"tasks.{task}.after: a cycle ({' -> '.join([*seen, after])})")
            seen.append(after)
        return len(seen) - 1

    @property
    def total_epochs(self) -> int:
        """The run's epochs: E per stage."""
        return self.epochs * (1 + max(self.stage(n) for n in self.tasks))

    def task_epoch(self, task: str, epoch: int) -> int | None:
        """The task's own epoch (0 = untrained .. E) at run epoch `epoch`; None outside its stage."""
        return self.plan(epoch).own.get(task)

    def plan(self, epoch: int) -> EpochPlan:
        """What run epoch `epoch` does: the stage schedule, worked out once for the whole epoch."""
        stages = {n: self.stage(n) for n in self.tasks}
        own = {n: k for n, st in stages.items() if 0 <= (k := epoch - self.epochs * st) <= self.epochs}
        learning = [n for n, k in own.items() if k != 0]
        sides: dict[str, str] = {}
        if learning:
            stage = stages[learning[0]]
            for name, t in self.tasks.items():
                if stages[name] < stage:
                    sides[name] = "servo"
                elif stages[name] > stage and t.waiting == "babble":
                    sides[name] = "babble"
        return EpochPlan(epoch, own, learning, sides)

    def settlers(self) -> dict[str, str]:
        """{task: the task that settles its state}: a joint-angle state whose joints another task with a
        fixed goal moves (iCub: the gaze of reaching is settled by fixation)."""
        out = {}
        for name, t in self.tasks.items():
            if t.state.kind != "joints":
                continue
            for other, o in self.tasks.items():
                moves_it = other != name and o.part == t.state.part and set(t.state.joints) <= set(o.joints)
                if moves_it and o.exploration.goal == "fixed":
                    out[name] = other
        return out


@dataclass(frozen=True)
class EpochPlan:
    """What one run epoch does (`ExperimentConfig.plan`), handed to its exploration, learning, evaluation
    and record. `own`: the task's own epoch (0 = untrained .. E) for each task of the epoch's stage;
    `learning`: the tasks that explore and learn (none at epoch 0); `sides`: {task: "servo" | "babble"},
    what the tasks outside the stage do while it explores."""

    epoch: int
    own: dict[str, int]
    learning: list[str]
    sides: dict[str, str]


def load_experiment(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """The experiment, with the image geometry a marker state leaves out filled in from its cameras
    (`state_low`/`state_high`: the image box; `goal_state: center`: the principal points)."""
    cfg = _config.load(ExperimentConfig, path, overrides)
    for name, task in cfg.tasks.items():
        unset = task.state_low is None or task.state_high is None or task.exploration.goal_state == "center"
        if not unset:
            continue
        cams = _image_geometry(cfg, Path(path), name)
        boxes = [cams[c] for c in task.state.cameras]
        if task.state_low is None:
            task.state_low = [0.0 for _ in range(task.state_dim)]
        if task.state_high is None:
            task.state_high = [float(v) for w, h, _, _ in boxes for v in (w, h)]
        if task.exploration.goal_state == "center":
            task.exploration.goal_state = [float(v) for _, _, cx, cy in boxes for v in (cx, cy)]
        try:
            task.validate()
        except ValueError as e:
            raise _config.ConfigError(str(path), f"tasks.{name}", "state ranges from the cameras", str(e)) from None
    return cfg


def _image_geometry(cfg: ExperimentConfig, path: Path, task: str) -> dict[str, tuple[int, int, float, float]]:
    """{camera: (width, height, cx, cy)} of the cameras a task's marker state may name: the robot config's
    (with the experiment's `robot_overrides`), or the planar arm's one camera under any name."""
    if cfg.environment == "planar":
        p = cfg.planar
        return dict.fromkeys(cfg.tasks[task].state.cameras, (p.width, p.height, (p.width - 1) / 2, (p.height - 1) / 2))
    if cfg.environment not in ROBOT_ENVIRONMENTS:
        raise _config.ConfigError(
            str(path), f"tasks.{task}.state_low", f"values (environment {cfg.environment} has no robot cameras)", None
        )
    from drivers.robot import load_robot

    robot = load_robot(path.parent / cfg.robot, list(cfg.robot_overrides))
    missing = [c for c in cfg.tasks[task].state.cameras if c not in robot.cameras]
    if missing:
        expected = f"cameras of robot {robot.name} ({sorted(robot.cameras)})"
        raise _config.ConfigError(str(path), f"tasks.{task}.state.cameras", expected, missing)
    return {n: (c.width, c.height, *c.principal_point) for n, c in robot.cameras.items()}
