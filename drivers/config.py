"""YAML config validated into typed dataclasses.

Every config object in the project is a plain (frozen or not) dataclass; `from_dict` builds
one from parsed YAML, checking each field against its type hint. A bad value raises
`ConfigError` naming the file, the dotted field path and what was expected, so a daemon
fails at start rather than halfway through a run.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar, Union, runtime_checkable

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value that does not fit its declared type."""

    def __init__(self, source: str, field: str, expected: str, got: Any):
        self.source, self.field, self.expected, self.got = source, field, expected, got
        where = f"{source}: " if source else ""
        super().__init__(f"{where}field '{field or '<root>'}': expected {expected}, got {got!r}")


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, path: str, source: str) -> Any:
    def fail() -> typing.NoReturn:
        raise ConfigError(source, path, _type_name(tp), value)

    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        if value not in args:
            fail()
        return value
    if origin in (Union, types.UnionType):
        for arg in args:
            try:
                return _convert(value, arg, path, source)
            except ConfigError:
                continue
        fail()
    if tp is type(None):
        if value is not None:
            fail()
        return None
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            fail()
        return from_dict(tp, value, source=source, path=path)
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            fail()
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(source, path, f"{len(args)} items", value)
            return tuple(
                _convert(v, a, f"{path}[{i}]", source) for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item = args[0] if args else Any
        items = [_convert(v, item, f"{path}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if (origin or tp) is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            fail()
        ktp, vtp = args if args else (Any, Any)
        return {
            _convert(k, ktp, f"{path}.{k}", source): _convert(v, vtp, f"{path}.{k}" if path else str(k), source)
            for k, v in value.items()
        }
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        if not math.isfinite(value):  # YAML's .nan and .inf: no field of ours means either
            raise ConfigError(source, path, "a finite number", value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
        return value
    if tp is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if tp is str:
        if not isinstance(value, str):
            fail()
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            fail()
        return value
    return value


@runtime_checkable
class Validated(Protocol):
    """A config dataclass with checks across its fields: `validate()` raises ValueError naming what is wrong."""

    def validate(self) -> None: ...


def from_dict(cls: type[T], data: Mapping[str, Any], *, source: str = "", path: str = "") -> T:
    """Build dataclass `cls` from `data`; unknown keys and missing required fields are errors."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - set(fields)
    if unknown:
        key = sorted(map(str, unknown))[0]
        raise ConfigError(source, f"{path}.{key}" if path else key, f"one of {sorted(fields)}", data[key])
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], sub, source)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(source, sub, f"a value ({_type_name(hints[name])})", "<missing>")
    obj = cls(**kwargs)
    if isinstance(obj, Validated):
        try:
            obj.validate()
        except ValueError as e:
            if isinstance(e, ConfigError):
                if e.source:
                    raise
                # a validate() names the field under its own object: here the file and the full path
                field = f"{path}.{e.field}" if path and e.field else e.field or path
                raise ConfigError(source, field, e.expected, e.got) from None
            raise ConfigError(source, path, str(e), _named_values(obj, str(e))) from None
    return obj


def _named_values(obj: Any, message: str) -> dict[str, Any] | str:
    """The values of the fields of `obj` that a `validate()` message names (what the user wrote)."""
    named = {
        f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if re.search(rf"\b{re.escape(f.name)}\b", message)
    }
    return named or "<invalid>"


def to_dict(obj: Any) -> Any:
    """Plain YAML-ready data from a config dataclass (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...], source: str = "--set") -> dict:
    """Apply `key.sub=value` overrides (values parsed as YAML) to nested dict `data` in place."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(source, item, "key=value", item)
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            elif not isinstance(nxt, dict):
                raise ConfigError(source, key, "a mapping to descend into", nxt)
            node = nxt
        node[parts[-1]] = yaml.safe_load(raw)
    return data


def read_yaml(path: str | Path) -> dict:
    """Parse a YAML mapping, with the file named in the error if it is not one."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(str(path), "", "a readable YAML file", str(e)) from None
    if not isinstance(data, dict):
        raise ConfigError(str(path), "", "a mapping at the top level", data)
    return data


def load(cls: type[T], path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> T:
    """Read `path`, apply `--set` overrides, validate into `cls`."""
    data = apply_overrides(read_yaml(path), overrides)
    return from_dict(cls, data, source=str(path))
