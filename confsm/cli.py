"""The `confsm` command line: the composition root.

`confsm sim ROBOT.yaml` starts the robot side the robot config names (`driver: module:attr`),
loaded by name like a python-can interface, never by a static import: the learner does not
know whether a simulator or a real robot is on the other side of the bus.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from drivers.config import ConfigError
from drivers.robot import load_object, load_robot

log = logging.getLogger("confsm")


def start_robot_side(robot_cfg, session=None):
    """Construct and start the robot driver named in the robot config."""
    if not robot_cfg.driver:
        raise ConfigError("", "driver", "a robot driver 'module:attr' for a simulated robot", None)
    driver = load_object(robot_cfg.driver)(robot_cfg, session=session)
    driver.start()
    return driver


def wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass


def cmd_sim(args) -> int:
    robot_cfg = load_robot(args.robot, args.set)
    driver = start_robot_side(robot_cfg)
    print(f"confsm sim: {robot_cfg.name} up ({robot_cfg.driver}, bus {robot_cfg.can.bus})", flush=True)
    try:
        wait_for_signal()
    finally:
        driver.stop()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="confsm", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run a robot's side (a simulator daemon) from its robot config")
    s.add_argument("robot", help="robot YAML, e.g. configs/robots/james.yaml")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    s.set_defaults(func=cmd_sim)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"confsm: config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
