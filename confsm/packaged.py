"""The configs that ship with confsm, by name: `confsm run james_active` is `confsm run
<configs>/experiments/james_active.yaml`, `confsm sim james` is `<configs>/robots/james.yaml`.

`<configs>` is `confsm/configs`: in the repository a link to its `configs/`, in an installed wheel a copy of it
(package data, pyproject.toml), so the relative paths inside a config (its robot, its held-out sets) hold in both.
A path to a file is taken as it is; a name is looked up only when no such file exists.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from drivers.config import ConfigError

CONFIGS = Path(__file__).resolve().parent / "configs"
KINDS = {"experiment": "experiments", "robot": "robots"}
# the commands whose positional argument is a config file, and its kind (`replay --robot` is a robot's name)
COMMANDS = {c: "experiment" for c in ("run", "learn", "heldout", "compare")} | {
    c: "robot" for c in ("sim", "robot", "record", "view")
}


def names(kind: str) -> list[str]:
    """The names of the shipped configs of `kind` ("experiment" or "robot")."""
    return sorted(p.stem for p in (CONFIGS / KINDS[kind]).glob("*.yaml"))


def resolve(arg: str, kind: str) -> str:
    """`arg` if it names a file, else the shipped config of `kind` called `arg` (with or without `.yaml`);
    a name that is neither: a ConfigError listing the shipped names."""
    if Path(arg).is_file() or Path(arg).parent != Path("."):
        return arg  # a path (a missing one fails where it is read, naming it)
    found = CONFIGS / KINDS[kind] / (arg if arg.endswith((".yaml", ".yml")) else f"{arg}.yaml")
    if found.is_file():
        return str(found)
    a = "an" if kind[0] in "aeiou" else "a"
    raise ConfigError("", kind, f"{a} {kind} YAML file or a shipped {kind} name ({', '.join(names(kind))})", arg)


def resolve_args(args: argparse.Namespace) -> None:
    """Replace the config argument of `args.command` by the file it names (`resolve`)."""
    kind = COMMANDS.get(args.command)
    if kind is not None:
        setattr(args, kind, resolve(getattr(args, kind), kind))
