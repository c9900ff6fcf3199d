"""The `confsm` command line (the commands; `confsm.compose` builds what they run).

- `confsm sim ROBOT.yaml`: the robot side the robot config names (`driver: module:attr`, e.g. the
  MuJoCo simulator).
- `confsm run EXPERIMENT.yaml`: embedded, robot side and learner in one process (virtual CAN bus,
  an in-process Zenoh session).
- `confsm learn EXPERIMENT.yaml`: the learner as a daemon against a robot already up (a `confsm sim`
  daemon or a real robot), over the transports its robot config names.
- `confsm record ROBOT.yaml --out FILE.mcap`, `confsm replay FILE.mcap`: MCAP recordings of a robot
  (`confsm/robot_tools/record.py`); `confsm view ROBOT.yaml`: a live Rerun view (`confsm/robot_tools/view.py`).

Exit status: 0 done; 2 a config or run-folder error, a missing file or a missing extra (one line naming
the file and the field, or the extra to install; nothing started); 3 the robot side is gone
(`on_robot_lost: exit`, or none came up: `--resume` continues the run; `record`: nothing received);
1 a robot side that failed, or a run whose training diverged (`network.diverged_fits_stop`); 130 / 143
stopped by SIGINT / SIGTERM, in one line saying what was kept (`main` handles both itself, also in a
background job of a script, which inherits SIGINT ignored).

A run folder stands alone: its `config.yaml` names `robot.yaml` beside it (the robot config with every
override applied) and the held-out sets by absolute path, so `confsm run RUN/config.yaml --out NEW`
repeats the run from anywhere.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import gc
import importlib
import linecache
import logging
import os
import signal
import sqlite3
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from confsm.run import progress
from drivers.teardown import stop_on_signals

if TYPE_CHECKING:
    from types import FrameType

    import zenoh

    from confsm.robot_tools.record import McapLog
    from drivers.liveliness import LivelinessWatcher
    from drivers.robot import RobotConfig

log = logging.getLogger("confsm")


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """SIGINT or SIGTERM (`signum`), raised in the main thread wherever it is, a wait in robot time included,
    by the handler `main` installs. A BaseException, like KeyboardInterrupt: no `except Exception` keeps it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_raised: list[int] = []  # the stop signal raised as Interrupted: one, so that its teardown runs to its end
RETRY_S = 0.05  # wall s after which a signal that came during an import is raised again


def _interrupt(signum: int, frame: FrameType | None) -> None:
    """The handler of SIGINT and SIGTERM: raises Interrupted, once."""
    if _raised:
        return  # the first one is on its way out, closing files and stopping the world: let it
    if _importing(frame) or _keeping_a_lock(frame):
        # An exception raised inside an import can be lost (in compile()) or turned into an ImportError (a
        # C extension's init); one raised while threading takes or gives back a lock leaves it held by nobody's
        # `with` (the next `with` on it, the teardown's included, waits forever). The signal comes again.
        _again(signum)
        return
    _raised.append(signum)
    raise Interrupted(signum)


def _again(signum: int) -> None:
    """Send `signum` to the main thread again in RETRY_S wall seconds."""
    threading.Timer(RETRY_S, signal.pthread_kill, (threading.main_thread().ident, signum)).start()


def _importing(frame: FrameType | None) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _keeping_a_lock(frame: FrameType | None) -> bool:
    """The main thread is in threading's or logging's own code, other than blocked waiting: `Condition.__enter__`
    after its lock was taken and before the `with` body that releases it, a wait between giving its lock back
    and the `try` that retakes it, `logging.Handler.acquire` before `handle`'s `try`. Blocked in a wait's or a
    join's acquire, an exception is safe (their `try` restores the lock), and is what ends a long wait."""
    if frame is None or frame.f_code.co_filename not in (threading.__file__, logging.__file__):
        return False
    line = linecache.getline(frame.f_code.co_filename, frame.f_lineno)
    return not (frame.f_code.co_name in ("wait", "_wait_for_tstate_lock") and "acquire(" in line)


def watch_clients(session: zenoh.Session, robot: str, own: str = "sim") -> LivelinessWatcher:
    """Log learners (lockstep clients, `<robot>/alive/client-*`) and other daemons (not `own`, the robot
    side's own token) connecting and leaving."""
    from drivers.liveliness import LivelinessWatcher

    def on_change(daemon: str, alive: bool) -> None:
        if daemon == own:
            return
        who = f"learner {daemon.removeprefix('client-')}" if daemon.startswith("client-") else f"daemon {daemon}"
        log.info("%s %s (%s/alive/%s)", who, "connected" if alive else "left", robot, daemon)

    return LivelinessWatcher(session, robot, on_change)


def cmd_sim(args: argparse.Namespace) -> int:
    from drivers.robot import load_robot

    robot_cfg = load_robot(args.robot, args.set)
    if robot_cfg.sim and "sync" not in robot_cfg.sim:  # free for loggers and viewers, lockstep for learners
        robot_cfg = dataclasses.replace(robot_cfg, sim={**robot_cfg.sim, "sync": "auto"})
    return serve_robot_side(robot_cfg, f"confsm sim: {robot_cfg.name} up ({robot_cfg.driver}, bus {robot_cfg.can.bus})")


def serve_robot_side(robot_cfg: RobotConfig, up: str) -> int:
    """Start the robot side, say `up`, log learners coming and going, and run until SIGINT or SIGTERM."""
    from confsm.compose import start_robot_side

    stop = stop_on_signals()
    driver = start_robot_side(robot_cfg)
    print(up, flush=True)
    watcher = watch_clients(driver.session, robot_cfg.name)
    try:
        while not stop.is_set() and not driver.wait(0.2):  # a signal, or the robot side's own loop ended
            pass
    finally:
        watcher.close()
        driver.stop()
    if driver.error is not None:
        print(f"confsm: {robot_cfg.name}: robot side failed: {driver.error!r}", file=sys.stderr, flush=True)
        return 1
    return 128 + stop.signum if stop.signum else 0


REAL_DRIVER = "drivers.real:RealRobot"  # `confsm robot`'s driver when a robot config names none


def cmd_robot(args: argparse.Namespace) -> int:
    """A real robot's side: wall-clock time, liveliness and OpenCV cameras (`drivers/real.py`); the joints
    are real control cards on the configured bus, so nothing runs for them here."""
    from drivers.robot import load_robot

    robot_cfg = load_robot(args.robot, args.set)
    if not robot_cfg.driver:
        robot_cfg = dataclasses.replace(robot_cfg, driver=REAL_DRIVER)
    cams = {n: c.source for n, c in robot_cfg.cameras.items() if c.source is not None}
    up = f"{robot_cfg.name} up ({robot_cfg.driver}, bus {robot_cfg.can.bus}, cameras {cams})"
    return serve_robot_side(robot_cfg, f"confsm robot: {up}")


def run_learner(args: argparse.Namespace, embedded: bool) -> int:
    from confsm.compose import (
        find_heldouts,
        load_experiment_args,
        open_environments,
        resolve_robot,
        robot_dict,
        standalone,
    )
    from confsm.core.errors import TrainingDiverged
    from confsm.evaluation.metrics import make_evaluators
    from confsm.run.folder import CONFIG, ROBOT, STORE, default_out, same_config, saved_world
    from confsm.run.robot_watch import EXIT_ROBOT_LOST, RobotLost
    from drivers.config import ConfigError

    exp_path, exp, robot_over = load_experiment_args(args)
    args.out = args.out or str(default_out(exp.name))  # named in the line of an interrupt (`stopped_at`)
    out = Path(args.out)
    what = "embedded run" if embedded else "learner"
    print(f"confsm: {exp.name}: starting the {what}, run folder {out}", file=sys.stderr, flush=True)
    if args.resume and not out.exists():
        raise ConfigError(str(out), "--out", "an existing run folder to resume", str(out))
    if out.exists() and not out.is_dir():
        raise ConfigError(str(out), "--out", "a run folder (a directory), not a file", str(out))

    robot = resolve_robot(exp, exp_path, robot_over, embedded)
    kept = standalone(exp, exp_path, robot)
    if args.resume and (out / CONFIG).exists() and not same_config(out / CONFIG, kept):
        kept = exp  # a folder written before it stood alone resumes as it was
    elif robot is not None and (args.resume or not (out / STORE).exists()):
        import yaml

        out.mkdir(parents=True, exist_ok=True)
        (out / ROBOT).write_text(yaml.safe_dump(robot_dict(robot), sort_keys=False))
    heldouts = find_heldouts(exp, exp_path, robot)
    resume = args.resume
    while True:
        try:
            with contextlib.ExitStack() as stack:
                world_state = saved_world(out) if resume else None  # the world the last checkpoint saw
                envs = open_environments(exp, exp_path, robot_over, embedded, stack, world_state, robot)
                where = f"robot {robot.name} connected" if robot is not None else f"{exp.environment} environment up"
                print(f"confsm: {where}, task(s) {', '.join(envs)}", file=sys.stderr, flush=True)
                evaluators = make_evaluators(exp, heldouts, envs, out, progress.say, (exp_path, args.set))
                if args.record:
                    _start_record(args.record, robot, stack, out / STORE, envs.world, exp)
                if args.view:
                    from confsm.robot_tools.view import RunView, close_stream, confidence_grids, open_stream

                    rec = open_stream(f"confsm-{exp.name}", args.view_save)
                    stack.callback(close_stream, rec)
                    view = RunView(rec, out / STORE, confidence_grids(exp)).start()
                    stack.callback(view.close)
                if args.foxglove is not None:
                    from confsm.robot_tools.foxglove_run import RunLive

                    session = envs.world.session if envs.world is not None else None
                    live = RunLive(exp, robot, session, out / STORE, args.foxglove)
                    stack.callback(live.close)
                    progress.say(f"confsm: Foxglove live on ws://127.0.0.1:{live.port}")
                from confsm.run.experiment import run_experiment  # torch: seconds, after the robot was found

                run_experiment(
                    kept,
                    envs,
                    out,
                    resume=resume,
                    evaluators=evaluators,
                    threads=envs.threads,
                    robot=envs.watch,
                    world=envs.world,
                    while_running=frozen_gc,
                )
            break
        except TrainingDiverged as e:
            progress.say(str(e))
            return 1
        except RobotLost as e:
            if not e.said:
                progress.say(str(e))
            if exp.on_robot_lost == "exit" or not e.said:
                return EXIT_ROBOT_LOST
            resume = (out / STORE).exists()  # every step taken is in the store: go on from it
    from confsm.evaluation.metrics import summary_lines

    for line in summary_lines(exp, out):
        print(line, flush=True)
    print(f"confsm: run folder {out}", flush=True)
    return 0


def _start_record(
    path: str, robot: RobotConfig | None, stack: contextlib.ExitStack, store_path: Path, world: Any, exp: Any
) -> None:
    """A run's recording: the camera frames the learner used with their marker detections, the clock, the CAN
    frames and joint angles on the robot's bus while it runs (none for the planar arm), then the learner's
    steps from the store, also when the run fails."""
    from confsm.robot_tools.record import McapLog, RobotRecorder, robot_metadata, run_markers
    from drivers.can.bus import make_bus

    out = McapLog(path, robot_metadata(robot) if robot is not None else None)
    stack.callback(_finish_record, out, store_path)  # last: after the recorder and its bus
    if robot is not None:
        bus = make_bus(robot.can.bus)
        stack.callback(bus.shutdown)
        session = world.session if world is not None else None  # the run's own session to the robot
        stack.callback(RobotRecorder(out, robot, session, bus, run_markers(exp)).close)


def _finish_record(out: McapLog, store_path: Path) -> None:
    from confsm.robot_tools.record import write_steps
    from confsm.run.store import SampleStore

    try:
        if store_path.exists():
            with SampleStore(store_path) as store:
                write_steps(out, store.records())
    finally:
        out.close()
    counts = ", ".join(f"{k} {v}" for k, v in sorted(out.counts.items()))
    print(f"confsm: recorded {out.path} ({out.path.stat().st_size} bytes: {counts})", flush=True)


def interrupted_line(command: str, args: argparse.Namespace | None) -> str:
    """What `command` says when a signal stopped it (record, replay and view say it themselves)."""
    from confsm.run.folder import stopped_at

    out = vars(args).get("out") if args is not None else None  # not every command has --out
    if command in ("run", "learn"):
        return stopped_at(Path(out)) if out else "confsm: interrupted before the run started; nothing to resume"
    if command == "compare" and out:
        return f"confsm compare: interrupted; the runs in flight were stopped, the same command resumes them ({out})"
    return f"confsm {command}: interrupted" if command else "confsm: interrupted"


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


@contextlib.contextmanager
def robot_link(robot: RobotConfig) -> Iterator[tuple[Any, Any]]:
    """(session, bus): a Zenoh session connected to where the robot's side listens and a node on its CAN bus,
    for the robot tools (record, view); closed after the block."""
    from confsm.compose import learner_zenoh
    from drivers.can.bus import make_bus
    from drivers.zenoh_session import open_session

    session = open_session(learner_zenoh(robot.zenoh))
    try:
        bus = make_bus(robot.can.bus)
        try:
            yield session, bus
        finally:
            bus.shutdown()
    finally:
        session.close()


def cmd_record(args: argparse.Namespace) -> int:
    from confsm.compose import learner_zenoh
    from confsm.envs.vision import MarkerConfig
    from confsm.robot_tools.record import NothingReceived, record_robot
    from confsm.run.robot_watch import EXIT_ROBOT_LOST
    from drivers.robot import load_robot

    robot = load_robot(args.robot, args.set)
    stop = stop_on_signals()  # from here a signal ends the recording, which closes its file
    until = "Ctrl-C ends" if args.duration is None else f"for {args.duration:g} s"
    try:
        with robot_link(robot) as (session, bus):
            progress.say(f"confsm record: {robot.name} to {args.out} ({until})")
            counts = record_robot(robot, args.out, args.duration, session, bus, MarkerConfig(), stop)
    except NothingReceived as e:
        where = ", ".join(learner_zenoh(robot.zenoh).connect) or "the local Zenoh network"
        bus_cfg = robot.can.bus
        progress.say(
            f"confsm record: nothing received from robot {robot.name} on {where} and CAN bus "
            f"{bus_cfg.get('interface')} {bus_cfg.get('channel')} within {e.within:g} s (is its side up?); "
            "no file written"
        )
        return EXIT_ROBOT_LOST
    size = Path(args.out).stat().st_size
    if stop.signum:
        progress.say(f"confsm record: interrupted; wrote {args.out} ({sum(counts.values())} messages, {size} bytes)")
        return 128 + stop.signum
    print(f"confsm: recorded {args.out} ({size} bytes: {_counts(counts)})")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from mcap.exceptions import McapError

    from confsm.compose import check_host, robot_dict
    from confsm.robot_tools.record import read_robot_config, replay
    from drivers import config as _config
    from drivers.can.bus import make_bus
    from drivers.config import ConfigError
    from drivers.robot import RobotConfig
    from drivers.zenoh_session import open_session

    if not Path(args.file).is_file():
        progress.say(f"confsm replay: no such file: {args.file}")
        return 2
    stop = stop_on_signals()  # from here a signal ends the replay between two messages
    try:
        robot = read_robot_config(args.file)
        if robot is None:
            raise ConfigError(args.file, "metadata.robot", "a recording made by confsm record", None)
        if args.set:
            data = _config.apply_overrides(robot_dict(robot), args.set)
            robot = _config.from_dict(RobotConfig, data, source=args.file)
        check_host(robot, listen=True)
        session = open_session(robot.zenoh)  # listens where the robot would
        bus = make_bus(robot.can.bus)
        try:
            speed = None if args.speed == 0 else args.speed
            pace = "as fast as it goes" if speed is None else f"at {speed:g} x robot time"
            progress.say(f"confsm replay: {args.file} as robot {args.robot or robot.name}, {pace} (Ctrl-C ends)")
            sent = replay(args.file, session, bus, robot=args.robot, speed=speed, stop=stop, robot_cfg=robot)
        finally:
            bus.shutdown()
            session.close()
    except McapError as e:
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        progress.say(f"confsm replay: {args.file}: not a readable MCAP file ({why})")
        return 2
    return _ended("confsm replay: sent", sent, stop.signum)


def cmd_view(args: argparse.Namespace) -> int:
    from confsm.robot_tools.view import RobotView, close_stream, open_stream
    from drivers.robot import load_robot

    robot = load_robot(args.robot, args.set)
    stop = stop_on_signals()  # from here a signal ends the view, which closes its stream
    with robot_link(robot) as (session, bus):
        rec = open_stream(f"confsm-{robot.name}", args.save)
        with RobotView(rec, robot, session, bus) as view:
            until = "Ctrl-C ends" if args.duration is None else f"for {args.duration:g} s"
            progress.say(f"confsm view: {robot.name} ({until})")
            stop.wait(args.duration)
        close_stream(rec)
    return _ended("confsm view: logged", view.counts, stop.signum)


def _ended(what: str, counts: dict[str, int], signum: int | None) -> int:
    """The last line of a robot tool that ran until its end or a signal (`signum`), and its exit status."""
    done, _, verb = what.partition(": ")
    if signum:
        progress.say(f"{done}: interrupted; {verb} {_counts(counts)}")
        return 128 + signum
    print(f"{what} {_counts(counts)}", flush=True)
    return 0


def cmd_heldout(args: argparse.Namespace) -> int:
    from confsm.compose import load_experiment_args, open_environments
    from confsm.evaluation.heldout import write_heldouts

    exp_path, exp, robot_over = load_experiment_args(args)
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, exp_path, robot_over, True, stack)
        for path in write_heldouts(exp, exp_path, envs, progress=lambda m: print(m, file=sys.stderr, flush=True)):
            print(f"confsm: held-out set {path}", flush=True)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    return run_learner(args, embedded=True)


def cmd_learn(args: argparse.Namespace) -> int:
    return run_learner(args, embedded=False)


def add_set(p: argparse.ArgumentParser, text: str = "override a config value (robot.KEY for the robot config)"):
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=text)


def build_parser(full: bool = True) -> argparse.ArgumentParser:
    """The parser; without `full`, `report` and `compare` are listed but not built (a fast start)."""
    p = argparse.ArgumentParser(prog="confsm", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run a robot's side (a simulator daemon) from its robot config")
    s.add_argument("robot", help="robot YAML or a shipped name, e.g. james")
    add_set(s, "override a config value")
    s.set_defaults(func=cmd_sim)

    rb = sub.add_parser("robot", help="run a real robot's side (wall clock, liveliness, OpenCV cameras)")
    rb.add_argument("robot", help="robot YAML, e.g. configs/robots/james_hardware.yaml")
    add_set(rb, "override a config value")
    rb.set_defaults(func=cmd_robot)

    for name, func, text in (
        ("run", cmd_run, "run an experiment embedded: robot side and learner in one process"),
        ("learn", cmd_learn, "run the learner as a daemon against a robot that is already up"),
    ):
        r = sub.add_parser(name, help=text)
        r.add_argument("experiment", help="experiment YAML or a shipped name, e.g. james_active")
        r.add_argument("--out", help="run folder (default runs/<name>-<time>)")
        r.add_argument("--resume", action="store_true", help="continue the run in --out from its store")
        r.add_argument(
            "--record", metavar="FILE.mcap", help="record the run (frames used, detections, CAN, joints, steps) in MCAP"
        )
        r.add_argument("--view", action="store_true", help="log the confidence maps and step modes to Rerun")
        r.add_argument("--view-save", metavar="FILE.rrd", help="with --view: write the Rerun stream to a file")
        r.add_argument(
            "--foxglove",
            type=int,
            metavar="PORT",
            help="serve the run live to Foxglove on ws://127.0.0.1:PORT (0: any)",
        )
        add_set(r)
        r.set_defaults(func=func)

    rec = sub.add_parser("record", help="record a running robot (cameras, clock, CAN, joints, marker) to MCAP")
    rec.add_argument("robot", help="robot YAML")
    rec.add_argument("--out", required=True, metavar="FILE.mcap")
    rec.add_argument("--duration", type=float, help="wall seconds (default: until Ctrl-C)")
    add_set(rec, "override a robot config value")
    rec.set_defaults(func=cmd_record)

    rep = sub.add_parser("replay", help="republish a recording's cameras, clock and CAN frames, paced in robot time")
    rep.add_argument("file", metavar="FILE.mcap")
    rep.add_argument("--robot", help="robot name to publish under (default: the recorded one)")
    rep.add_argument("--speed", type=float, default=1.0, help="x robot time (0: as fast as possible)")
    add_set(rep, "override the recorded robot config (e.g. can.bus.interface=zenoh)")
    rep.set_defaults(func=cmd_replay)

    v = sub.add_parser("view", help="a live Rerun view of a robot: cameras with the marker, joint angles")
    v.add_argument("robot", help="robot YAML")
    v.add_argument("--save", metavar="FILE.rrd", help="write an .rrd file (default without a display)")
    v.add_argument("--duration", type=float, help="wall seconds (default: until Ctrl-C)")
    add_set(v, "override a robot config value")
    v.set_defaults(func=cmd_view)

    h = sub.add_parser("heldout", help="build an experiment's held-out sets (long random babbling, embedded)")
    h.add_argument("experiment", help="experiment YAML")
    add_set(h)
    h.set_defaults(func=cmd_heldout)

    for name, module, text in (
        ("report", "confsm.evaluation.report", "write a run's figures (PNG) and report.md"),
        ("compare", "confsm.evaluation.compare", "run experiment arms over seeds and compare them"),
    ):
        c = sub.add_parser(name, help=text)
        if full:  # their modules import torch, matplotlib and scipy (seconds): only when they may run
            module = importlib.import_module(module)
            module.add_arguments(c)
            c.set_defaults(func=module.run)
    return p


# The simulator's world loop releases the GIL a thousand times per robot second (every mj_step);
# with the default 5 ms switch interval each release can cost it a whole interval whenever another
# thread is busy (measured: mj_step 2.9 us alone, 1.7 ms beside a busy thread, 8 us at 0.1 ms).
SWITCH_INTERVAL = 0.0002
# How a simulator that a command starts in this process renders: as `python -m sim_bridge.daemon` does (its
# `RENDERING` says why), chosen before anything imports MuJoCo (it picks its OpenGL backend at import).
RENDERING = {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "0"}


@contextlib.contextmanager
def frozen_gc() -> Iterator[None]:
    """A run's `while_running` (`confsm.run.experiment.run_experiment`): what is alive once the run is set up
    (modules, torch, the robot's drivers) lives as long as the run, so the collector's full passes skip it
    (0.8 s of GC in the 28 s main job, 0.1 s frozen)."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def main(argv: list[str] | None = None) -> int:
    """Run one command; every failure a user can cause is one line on stderr and an exit status (above).

    The process's choices are the command line's, made here: the switch interval, the rendering, the signal
    handlers (and, for a run, the frozen collector `run_learner` hands it: `frozen_gc`)."""
    sys.setswitchinterval(SWITCH_INTERVAL)
    for name, value in RENDERING.items():
        os.environ.setdefault(name, value)
    # Handlers of our own, installed first: a job started with `&` by a script inherits SIGINT ignored (it
    # would run on), and Python's default makes Ctrl-C a KeyboardInterrupt traceback.
    _raised.clear()
    for sig in STOP_SIGNALS:
        signal.signal(sig, _interrupt)
    words = sys.argv[1:] if argv is None else argv
    command = next((w for w in words if not w.startswith("-")), "")
    args = None
    try:
        args = build_parser(full=command in ("report", "compare")).parse_args(argv)
        logging.basicConfig(
            level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
        )
        logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's INFO note on optional accelerators
        from confsm.packaged import resolve_args

        resolve_args(args)  # `confsm run james_active`: a shipped config by name
        return args.func(args)
    except Interrupted as e:
        progress.say(interrupted_line(command, args))
        return 128 + e.signum
    except Exception as e:
        line = user_error(e, command)
        if line is None:
            raise  # not a failure a user can cause: a bug or a broken install, its traceback says more
        progress.say(line)
        return 2


# OSErrors of the disk and the folders a command writes: one line, not a traceback
USER_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS}
    | {errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENOENT}
)


def user_error(e: Exception, command: str) -> str | None:
    """The one line of a failure a user can cause (a config, a run folder, a bus that does not open, a missing
    extra), else None. The error types are imported here, not at start: `confsm --help` stays fast."""
    from confsm.run.folder import RunFolderError
    from drivers.can.bus import BusOpenError
    from drivers.can.motion_control import MotionControlError
    from drivers.config import ConfigError
    from drivers.extras import extra_for

    if isinstance(e, ConfigError):
        return f"confsm: config error: {e}"
    if isinstance(e, (RunFolderError, BusOpenError, MotionControlError)):  # a part or joint: boards, wiring, a claim
        return f"confsm: {e}"
    if isinstance(e, OSError) and e.errno in USER_ERRNOS:  # the disk, the folder: what a user can mend
        return f"confsm: {command}: {e.strerror}: {e.filename}" if e.filename else f"confsm: {command}: {e}"
    if isinstance(e, sqlite3.OperationalError) and any(
        w in str(e) for w in ("full", "disk I/O", "readonly", "unable to open")
    ):
        return f"confsm: {command}: the sample store: {e} (every step stored before it is kept: --resume continues)"
    extra = extra_for(e) if isinstance(e, ModuleNotFoundError) else None
    if extra is None:
        return None
    return f"confsm: {command} needs the [{extra}] extra ({e}): pip install 'confsm[{extra}]'"


if __name__ == "__main__":
    sys.exit(main())
