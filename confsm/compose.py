"""Building a robot connection and the learner's environments from config: what `confsm run`,
`confsm learn`, `confsm heldout` and `confsm compare` share.

The robot side a robot config names (`driver: module:attr`) is loaded by name like a python-can
interface, never by a static import: the learner does not know whether a simulator or a real
robot is on the other side of the bus.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import socket
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from confsm.config import (
    BUILTIN_ENVIRONMENTS,
    ROBOT_ENVIRONMENTS,
    ExperimentConfig,
    environment_entry_points,
    load_experiment,
)
from confsm.core.env import CAPABILITIES, Environment, Environments, declared
from confsm.run.folder import ROBOT
from confsm.run.robot_watch import RobotWatch
from drivers.config import ConfigError
from drivers.robot import RobotConfig, RobotSide, load_object, load_robot
from drivers.zenoh_session import ZenohConfig, open_session

log = logging.getLogger("confsm")


def start_robot_side(robot_cfg: RobotConfig, session: Any = None) -> RobotSide:
    """Construct and start the robot driver named in the robot config (without a `session`, the driver
    opens its own, listening on the config's Zenoh endpoints: they are checked free first)."""
    if not robot_cfg.driver:
        raise ConfigError("", "driver", "a robot driver 'module:attr' for a simulated robot", None)
    check_host(robot_cfg, listen=session is None)
    driver: RobotSide = load_object(robot_cfg.driver)(robot_cfg, session=session)
    driver.start()
    return driver


def check_host(robot: RobotConfig, listen: bool) -> None:
    """What the robot config needs of this host, checked before anything starts: socketcan (the kernel's
    AF_CAN and the device) for a socketcan bus and, for a process that listens, free TCP ports on the
    Zenoh endpoints. A ConfigError names the robot and the field."""
    where, bus = f"robot {robot.name}", robot.can.bus
    if bus["interface"] == "socketcan":
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        except (AttributeError, OSError) as e:
            raise ConfigError(
                where, "can.bus.interface", "an interface this host has (no AF_CAN socket)", str(e)
            ) from None
        channel = str(bus.get("channel"))
        if not Path("/sys/class/net", channel).exists():
            raise ConfigError(where, "can.bus.channel", "a CAN device of this host (`ip link show`)", channel)
    for endpoint in robot.zenoh.listen if listen else []:
        proto, _, addr = endpoint.split("#", 1)[0].partition("/")
        host, _, port = addr.rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit() or port == "0":
            continue
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
            # SO_REUSEADDR as Zenoh sets it: only a listener there makes the bind fail, not a closing link
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((host.strip("[]"), int(port)))
            except OSError as e:
                raise ConfigError(where, "zenoh.listen", f"a free port ({e.strerror})", endpoint) from None


def _no_none(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _no_none(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_no_none(x) for x in v]
    return v


def robot_dict(robot: RobotConfig) -> dict[str, Any]:
    """The robot config as plain data that `load_robot` reads back to the same config (unset fields left out)."""
    from drivers import config as _config

    out = _no_none(_config.to_dict(robot))
    out["sim"] = _config.to_dict(robot.sim)  # opaque to the HAL: kept as it is, None values included
    # The sessions' security is derived from the `security:` section again when the file is loaded;
    # an inline password is not written to the run folder (a `password_file` is).
    out.get("zenoh", {}).pop("security", None)
    out["can"]["bus"].pop("security", None)
    out.get("security", {}).get("auth", {}).pop("password", None)
    return out


def split_overrides(items: list[str]) -> tuple[list[str], list[str]]:
    """`--set robot.X=V` goes to the robot config, every other `--set` to the experiment."""
    robot = [i.removeprefix("robot.") for i in items if i.startswith("robot.")]
    return [i for i in items if not i.startswith("robot.")], robot


def learner_zenoh(robot: ZenohConfig) -> ZenohConfig:
    """The learner daemon's session: connect to where the robot side listens, listen nowhere.

    It presents the robot config's security (TLS certificate, user/password) when it connects.
    """
    return ZenohConfig(
        mode="peer" if robot.mode == "router" else robot.mode,
        connect=[*robot.listen, *robot.connect],
        multicast_scouting=robot.multicast_scouting,
        shared_memory=robot.shared_memory,
        lease_ms=robot.lease_ms,
        extra=robot.extra,
        security=robot.security,
    )


def load_experiment_args(args: argparse.Namespace) -> tuple[Path, ExperimentConfig, list[str]]:
    """(experiment path, experiment config, robot overrides) from `EXPERIMENT.yaml --set ...`."""
    exp_over, robot_over = split_overrides(args.set)
    exp_path = Path(args.experiment)
    return exp_path, load_experiment(exp_path, exp_over), robot_over


def find_heldouts(exp: ExperimentConfig, exp_path: Path, robot: RobotConfig | None = None) -> dict:
    """The tasks' held-out sets for the metrics (`load_heldouts`); none, and a one-line warning, when they were
    never built, and on a robot none for a task whose set was built on another body (`foreign_heldout`: a
    real robot evaluates on a set of its own or on none). `robot`: the robot config the run resolved (with
    `--set robot.*`), else the experiment's."""
    from confsm.evaluation.heldout import foreign_heldout, heldout_path, load_heldouts

    try:
        sets = load_heldouts(exp, exp_path)
    except FileNotFoundError as e:
        log.warning("no held-out metrics: %s", e)
        return {}
    if exp.environment not in ROBOT_ENVIRONMENTS:
        return sets
    robot = robot or load_robot(exp_path.parent / exp.robot, exp.robot_overrides)
    for name in list(sets):
        why = foreign_heldout(sets[name], robot)
        if why is not None:
            del sets[name]
            log.warning(
                "no held-out metrics for task %s: %s was %s; build one there with `confsm heldout` and name it "
                "in tasks.%s.evaluation.heldout",
                name,
                heldout_path(exp, exp_path, name),
                why,
                name,
            )
    return sets


def open_environments(
    exp: ExperimentConfig,
    exp_path: Path,
    robot_over: list[str],
    embedded: bool,
    stack: contextlib.ExitStack,
    world_state: bytes | None = None,
    robot: RobotConfig | None = None,
) -> Environments:
    """One environment per task (`confsm.core.env.Environments`: with how their threads share the robot, the
    watch on the robot side and its world); closed with `stack`.

    `exp.environment` names them: `robot` (the HAL, `open_robot`), `planar` (the numpy arm), or a factory
    loaded by name like a python-can interface: a built-in alias (`direct`), an entry point of the group
    `confsm.environments`, or `package.module:Class` importable from `sys.path` (the user's PYTHONPATH; a
    run folder's config.yaml names it the same way). The factory is called as `factory(exp, exp_path)`
    (`robot_overrides` and `--set robot.X=V` come in `exp.robot_overrides`) and returns a mapping
    {task: Environment}, or an `Environments` that declares its threads and its `close()` (which runs with
    `stack`). What the tasks' options and
    evaluators need of their environments is checked before anything moves (`check_environments`; for the
    HAL, whose capabilities are its class's, before the robot side starts or a board goes to position mode).
    `world_state` (a resume's, `confsm.run.folder.saved_world`) is loaded into a robot's world before the
    learner connects to it (`open_robot`). `robot` is the robot config `resolve_robot` gave for these
    arguments, where the caller has it already.
    """
    if exp.environment == "robot":
        from confsm.envs.hal import HalEnvironment

        check_capabilities(exp, exp_path, lambda _: declared(HalEnvironment))
        robot = robot or resolve_robot(exp, exp_path, robot_over, embedded)
        return open_robot(robot, exp, embedded, stack, world_state)
    if exp.environment == "planar":
        from confsm.envs.planar import make_planar_envs

        envs = Environments(make_planar_envs(exp))
    else:
        envs = open_factory(exp, exp_path, robot_over, stack)
    check_environments(exp, exp_path, envs)
    return envs


def open_factory(
    exp: ExperimentConfig, exp_path: Path, robot_over: list[str], stack: contextlib.ExitStack
) -> Environments:
    """The environments of the factory `exp.environment` names (`open_environments`)."""
    factory = load_environment_factory(exp.environment, exp_path)
    if robot_over:
        exp = dataclasses.replace(exp, robot_overrides=[*exp.robot_overrides, *robot_over])
    made = factory(exp, exp_path)
    envs = made if isinstance(made, Environments) else Environments(made)
    stack.callback(envs.close)
    missing = sorted(set(exp.tasks) - set(envs))
    if missing:
        raise ConfigError(
            str(exp_path),
            "environment",
            f"a factory giving every task an environment (no {missing})",
            exp.environment,
        )
    if set(envs) == set(exp.tasks):
        return envs
    return Environments({name: envs[name] for name in exp.tasks}, envs.threads, envs.watch, envs.world)


def check_environments(exp: ExperimentConfig, exp_path: Path, envs: Mapping[str, Any]) -> None:
    """Each task's environment is a `confsm.core.env.Environment` (else a ConfigError naming the experiment file,
    `environment` and the members it lacks) with the capabilities its task needs (`check_capabilities`)."""
    for name in exp.tasks:
        env = envs[name]
        if not isinstance(env, Environment):
            members = {*Environment.__annotations__, *(m for m in vars(Environment) if not m.startswith("_"))}
            lacks = sorted(m for m in members if not hasattr(env, m))
            raise ConfigError(
                str(exp_path),
                "environment",
                f"a factory giving task {name} a confsm.core.env.Environment ({type(env).__name__} has no {lacks}: "
                "subclass confsm.core.env.Environment)",
                exp.environment,
            )
    check_capabilities(exp, exp_path, lambda name: declared(envs[name]))


def check_capabilities(
    exp: ExperimentConfig, exp_path: Path, declared_by: Callable[[str], tuple[str, frozenset[str]]]
) -> None:
    """Each task's environment, which `declared_by(task)` names with its capabilities (`confsm.core.env.declared`),
    offers what the task's options (`TaskConfig.needed_capabilities`) and evaluators
    (`confsm.evaluation.metrics.check_evaluators`) need; else a ConfigError naming the experiment file, the option and
    the capability the environment lacks."""
    from confsm.evaluation.metrics import check_evaluators

    for name, task in exp.tasks.items():
        for field, (value, capability) in task.needed_capabilities().items():
            what, capabilities = declared_by(name)
            if capability not in capabilities:
                raise ConfigError(
                    str(exp_path),
                    f"tasks.{name}.{field}",
                    f"an environment declaring {capability!r} ({CAPABILITIES[capability]}): environment "
                    f"{exp.environment} gives task {name} a {what}, which declares {sorted(capabilities)}",
                    value,
                )
    check_evaluators(exp, declared_by, str(exp_path))


def resolve_robot(exp: ExperimentConfig, exp_path: Path, robot_over: list[str], embedded: bool) -> RobotConfig | None:
    """The robot config a run uses, every override applied (the experiment's, then `--set robot.*`), its
    tasks checked against it (`check_tasks`); None where the environment names no robot (the planar arm, an
    environment factory without `robot:`)."""
    if exp.environment == "planar" or exp.robot is None:
        return None
    robot = load_robot(exp_path.parent / exp.robot, [*exp.robot_overrides, *robot_over])
    if embedded and robot.sim and "sync" not in robot.sim:
        # Embedded runs default to lockstep with the simulator: the same seed gives the same run.
        robot = dataclasses.replace(robot, sim={**robot.sim, "sync": "lockstep"})
    check_tasks(exp, exp_path, robot)
    check_host(robot, listen=False)
    if not embedded:
        check_reachable_bus(robot)
    return robot


IN_PROCESS_BUSES = ("local", "virtual")  # python-can interfaces whose frames never leave their process


def check_reachable_bus(robot: RobotConfig) -> None:
    """A learner daemon reaches the robot's cards from its own process: not over an in-process bus (the robot
    side's `local` or `virtual` bus is its process's alone; the boards would never answer discovery)."""
    bus = robot.can.bus
    while isinstance(bus, dict) and bus.get("interface") == "faulty":
        bus = bus.get("wrapped")
    if isinstance(bus, dict) and bus.get("interface") in IN_PROCESS_BUSES:
        raise ConfigError(
            f"robot {robot.name}",
            "can.bus.interface",
            "a bus another process reaches for `confsm learn` (zenoh, socketcan, udp_multicast: "
            f"--set robot.can.bus.interface=zenoh, as `confsm sim` is given); {bus['interface']} is for `confsm run`",
            bus["interface"],
        )


def check_tasks(exp: ExperimentConfig, exp_path: Path, robot: RobotConfig) -> None:
    """Every part, joint and camera a task names is the robot's: a ConfigError naming the experiment file
    and the field, before anything starts (no daemon up, no board switched to position mode)."""
    parts = robot.can.parts
    where = f"{exp_path.parent / exp.robot}"

    def joints_of(field: str, part: str | None, joints: list[str]) -> None:
        if part not in parts:
            raise ConfigError(
                str(exp_path), field.rsplit(".", 1)[0] + ".part", f"a part of {where} {sorted(parts)}", part
            )
        known = [j.name for j in parts[part].joints]
        for i, j in enumerate(joints):
            if j not in known:
                raise ConfigError(str(exp_path), f"{field}[{i}]", f"a joint of part {part} in {where} {known}", j)

    for name, task in exp.tasks.items():
        joints_of(f"tasks.{name}.joints", task.part, task.joints)
        st = task.state
        if st.kind == "joints":
            joints_of(f"tasks.{name}.state.joints", st.part, st.joints)
        for i, cam in enumerate(st.cameras if st.kind == "marker" else []):
            if cam not in robot.cameras:
                field = f"tasks.{name}.state.cameras[{i}]"
                raise ConfigError(str(exp_path), field, f"a camera of {where} {sorted(robot.cameras)}", cam)


def load_environment_factory(name: str, exp_path: Path | str = "") -> Any:
    """The environment factory `name` stands for: an alias, an entry point of `confsm.environments`, or
    `package.module:Class`; a name that does not load is a ConfigError naming the file and the field."""
    spec = BUILTIN_ENVIRONMENTS.get(name) or environment_entry_points().get(name) or name
    expected = "an environment factory: " + (
        f"{name!r} is {spec!r}, which did not import"
        if spec != name
        else "a 'package.module:Class' importable from sys.path (PYTHONPATH)"
    )
    try:
        factory = load_object(spec)
    except ConfigError as e:
        cause = e.__cause__
        raise ConfigError(str(exp_path), "environment", f"{expected} ({cause})", name) from cause
    if not callable(factory):
        raise ConfigError(str(exp_path), "environment", "a callable factory(exp, exp_path)", name)
    return factory


def open_robot(
    robot: RobotConfig,
    exp: ExperimentConfig,
    embedded: bool,
    stack: contextlib.ExitStack,
    world_state: bytes | None = None,
) -> Environments:
    """Connect to the robot (starting its side first when embedded): one environment per task, the robot's
    clock scheduling their threads, the watch on its side and its world; everything closes with `stack`.

    The robot client's life cycle is explicit (`drivers.robot_client`): connect (session, bus, the clock's
    first tick), configure (a MotionControl per part the tasks use, boards discovered), activate (position
    mode); a simulator and a real robot (`drivers.real:RealRobot`, or cards and cameras already up) alike.
    """
    from confsm.envs.hal import HalRobot
    from confsm.run.resume import SimWorld
    from drivers.robot_client import ClientTimeouts, RobotClient

    # Embedded, both sides share one in-process session that opens no socket (so parallel runs never collide).
    zenoh_cfg = dataclasses.replace(robot.zenoh, listen=[], connect=[]) if embedded else learner_zenoh(robot.zenoh)
    session = open_session(zenoh_cfg)
    stack.callback(session.close)
    # The robot side's token, watched from before it is up: a learner without a robot says so within
    # seconds, and one whose robot vanishes says so at once (`confsm.run.robot_watch`).
    then = {
        "exit": "exiting (on_robot_lost: exit); `--resume` continues the run",
        "wait": "waiting for it to return (on_robot_lost: wait)",
    }[exp.on_robot_lost]
    watch = RobotWatch(session, robot.name, then, where=", ".join(zenoh_cfg.connect))
    if embedded:
        try:
            driver = start_robot_side(robot, session=session)
        except BaseException:
            watch.close()
            raise
        stack.callback(driver.stop)
    stack.callback(watch.close)  # unwound before the embedded robot side stops: its end is not a loss
    timeouts = ClientTimeouts()
    watch.find(None if exp.on_robot_lost == "wait" else timeouts.connect)
    world = SimWorld(session, robot.name)
    if world_state is not None:
        world.load(world_state)  # armed before the clock attaches: the world starts this learner from it
    client = RobotClient(robot, session=session, timeouts=timeouts)
    stack.callback(client.close)
    watch.cancels(client)  # once the robot is lost, every wait in its time raises RobotLost (connecting too)
    client.connect()
    parts = HalRobot.parts(exp)
    client.configure(parts)
    client.activate(parts)
    hal = HalRobot(client)
    return Environments({name: hal.environment(exp, name) for name in exp.tasks}, client.clock, watch, world)


def standalone(exp: ExperimentConfig, exp_path: Path, robot: RobotConfig | None) -> ExperimentConfig:
    """The experiment config as a run folder keeps it: the robot is `robot.yaml` beside it (every
    override applied there) and the held-out sets are named by absolute path."""
    from confsm.evaluation.heldout import heldout_path

    tasks = {}
    for name, task in exp.tasks.items():
        path = heldout_path(exp, exp_path, name)
        if path.exists():
            task = dataclasses.replace(
                task, evaluation=dataclasses.replace(task.evaluation, heldout=str(path.resolve()))
            )
        tasks[name] = task
    changes: dict = {"tasks": tasks}
    if robot is not None:
        changes.update(robot=ROBOT, robot_overrides=[])
    return dataclasses.replace(exp, **changes)
