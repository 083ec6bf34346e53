"""Validated configuration dataclasses loaded from YAML.

A scenario section is a frozen dataclass whose fields carry their allowed range or
choices in ``field(metadata=...)``; :func:`from_mapping` builds it from a YAML
mapping and fails with a :class:`ConfigError` that names the file, the key and
what is allowed - unknown keys (with a "did you mean"), wrong types and
out-of-range values alike.  Nothing falls back to a silent default.

    @dataclass(frozen=True)
    class PlantConfig:
        cabin_temp_c: float = spec(25.0, range=(-40, 60), doc="inlet air temperature")
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "spec", "from_mapping", "load_yaml", "describe"]


class ConfigError(ValueError):
    """A configuration problem, phrased for the user: '<file>: <key>: <problem>'."""


def spec(default: Any = dataclasses.MISSING, *, range: tuple | None = None,
         choices: tuple | None = None, doc: str = "", default_factory: Any = dataclasses.MISSING):
    """A dataclass field with its allowed range (inclusive) or choices."""
    md = {"range": range, "choices": choices, "doc": doc}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=md)
    return dataclasses.field(default=default, metadata=md)


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; a missing file or bad YAML is a ConfigError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read scenario file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}:{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value, tp, where: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and type(None) in typing.get_args(tp):
            return None
        errors = []
        for a in args:
            try:
                return _convert(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_mapping(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)[:1] or (Any,)
        conv = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(conv) if origin is tuple else conv
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {_type_name(tp)}")


def from_mapping(cls, data: dict, where: str):
    """Build dataclass ``cls`` from ``data``; ``where`` prefixes errors ('file.yaml: plant')."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("internal")}
    hints = typing.get_type_hints(cls)
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), fields, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}.{key}: unknown key{hint}; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key_where = f"{where}.{name}"
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{key_where}: required key is missing")
            continue
        value = _convert(data[name], hints[name], key_where)
        rng, choices = f.metadata.get("range"), f.metadata.get("choices")
        if rng is not None and value is not None:
            lo, hi = rng
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ConfigError(f"{key_where}: {value!r} is out of range (allowed: {_fmt_range(rng)})")
        if choices is not None and value is not None and value not in choices:
            raise ConfigError(f"{key_where}: {value!r} is not allowed (choose one of: {', '.join(map(str, choices))})")
        kwargs[name] = value
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if callable(check):
        try:
            check()
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return obj


def _fmt_range(rng) -> str:
    lo, hi = rng
    return f"{'-inf' if lo is None else lo} .. {'inf' if hi is None else hi}"


def describe(cls) -> list[tuple[str, str, str, str]]:
    """(key, default, allowed, doc) rows for documentation and --help output."""
    rows = []
    for f in dataclasses.fields(cls):
        allowed = ""
        if f.metadata.get("range") is not None:
            allowed = _fmt_range(f.metadata["range"])
        elif f.metadata.get("choices") is not None:
            allowed = " | ".join(map(str, f.metadata["choices"]))
        default = "" if f.default is dataclasses.MISSING else repr(f.default)
        rows.append((f.name, default, allowed, f.metadata.get("doc", "")))
    return rows
