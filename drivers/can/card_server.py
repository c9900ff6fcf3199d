"""Standalone emulated control cards on a python-can bus, from a robot config.

    python -m drivers.can.card_server configs/robots/james.yaml [--set can.bus.channel=x ...]
        [--part right_arm] [--backend ideal|follower] [--tau 0.05]

Every joint of the robot (or of one part) gets its board's card; all cards tick in one
real-time loop on one bus node (`make_bus(cfg.can.bus)`). Backends: `ideal` (the joint is
where the card wants it) or `follower` (first-order lag with time constant `--tau`).
Prints `ready` on stdout once the bus is open; SIGINT or SIGTERM stop it cleanly (exit 0).

Commands on stdin, one per line (fault injection from another process, e.g. a test):
    fault BOARD CHANNEL BITS     raise protocol.Fault BITS (decimal or 0x..) on that joint
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
from collections.abc import Callable, Iterable
from typing import TextIO

from drivers.can.backend import IdealJoint, JointBackend
from drivers.can.bus import make_bus
from drivers.can.card import CONTROL_PERIOD, MotorCard, cards_for
from drivers.can.config import JointConfig
from drivers.can.rack import CardRack
from drivers.config import ConfigError
from drivers.robot import RobotConfig, load_robot
from drivers.teardown import stop_on_signals


class FollowerJoint:
    """A joint lagging its set point by a first-order response with time constant `tau` seconds.

    The card writes the set point once per control tick while it drives the joint, so each
    write advances the joint by one tick; an undriven joint stays where it is.
    """

    def __init__(self, position: float, tau: float, dt: float = CONTROL_PERIOD):
        self.position = position
        self._alpha = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0

    def read_position(self) -> float:
        return self.position

    def set_desired_position(self, deg: float) -> None:
        self.position += self._alpha * (deg - self.position)


def robot_joints(cfg: RobotConfig, part: str | None = None) -> list[JointConfig]:
    """The joints of every part, or of one part, of a robot config."""
    if part is None:
        return [j for p in cfg.can.parts.values() for j in p.joints]
    if part not in cfg.can.parts:
        raise ConfigError("", "can.parts", f"a part named {part!r} (have {sorted(cfg.can.parts)})", part)
    return list(cfg.can.parts[part].joints)


def backend_factory(kind: str, tau: float) -> Callable[[JointConfig], JointBackend]:
    if kind == "ideal":
        return lambda j: IdealJoint(j.home)
    if kind == "follower":
        return lambda j: FollowerJoint(j.home, tau)
    raise ValueError(f"backend 'ideal' or 'follower', got {kind!r}")


def apply_command(line: str, rack: CardRack) -> None:
    """Run one stdin command in the rack's thread; ValueError if it is not one."""
    words = line.split()
    if not words:
        return
    if words[0] != "fault" or len(words) != 4:
        raise ValueError(f"expected 'fault BOARD CHANNEL BITS', got {line.strip()!r}")
    board, channel, bits = int(words[1], 0), int(words[2], 0), int(words[3], 0)
    card = next((c for c in rack.cards if c.address == board), None)
    if card is None or channel not in card.axes or not 0 < bits <= 0x7F:
        raise ValueError(f"no joint at board {board} channel {channel}, or bad fault bits {bits:#x}")
    rack.call_soon(lambda: card.inject_fault(channel, bits))


def read_commands(stream: TextIO, rack: CardRack) -> None:
    for line in stream:
        try:
            apply_command(line, rack)
        except ValueError as e:
            print(f"card_server: {e}", file=sys.stderr, flush=True)


def serve(
    bus_kwargs: dict,
    cards: Iterable[MotorCard],
    stop: threading.Event,
    commands: TextIO | None = None,
    ready: Callable[[], None] = lambda: None,
) -> CardRack:
    """Open the bus, call `ready()`, tick the cards in real time until `stop` is set, shut the bus down."""
    bus = make_bus(bus_kwargs)
    try:
        rack = CardRack(bus, cards)
        if commands is not None:
            threading.Thread(target=read_commands, args=(commands, rack), name="commands", daemon=True).start()
        ready()
        rack.run_realtime(stop)
        return rack
    finally:
        bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.can.card_server", description=__doc__.splitlines()[0])
    ap.add_argument("robot", help="robot config YAML")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--part", help="serve only this part's boards")
    ap.add_argument("--backend", choices=["ideal", "follower"], default="ideal")
    ap.add_argument("--tau", type=float, default=0.05, help="follower time constant, s")
    args = ap.parse_args(argv)
    try:
        cfg = load_robot(args.robot, args.set)
        joints = robot_joints(cfg, args.part)
        cards = cards_for(joints, backend_factory(args.backend, args.tau))
    except (ConfigError, ValueError) as e:
        print(f"card_server: {e}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    boards = ", ".join(str(c.address) for c in cards)
    print(f"card_server: {cfg.name}: boards {boards} on {cfg.can.bus}", file=sys.stderr)
    try:
        serve(cfg.can.bus, cards, stop, commands=sys.stdin, ready=lambda: print("ready", flush=True))
    except Exception as e:  # the bus went away or a backend failed: one line, and the boards are gone
        print(f"card_server: {cfg.name}: the card rack stopped: {e!r}", file=sys.stderr, flush=True)
        return 1
    return 128 + stop.signum if stop.signum else 0


if __name__ == "__main__":
    raise SystemExit(main())
