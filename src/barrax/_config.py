"""Frozen-dataclass configs to and from JSON, with strict checking of field names and types."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any

from ._errors import BarraxError


def to_dict(config) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) dataclass config."""
    return dataclasses.asdict(config)


def from_dict(cls, data: Any, where: str = "config"):
    """Rebuild dataclass `cls` from `data`; an unknown or mistyped field raises `BarraxError` naming it."""
    if not isinstance(data, dict):
        raise BarraxError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(data) - fields)
    if extra:
        raise BarraxError(f"unknown field(s) {', '.join(extra)} in {where}; allowed: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}")
    return cls(**kwargs)


def _coerce(tp, value, where):
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    origin = typing.get_origin(tp)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise BarraxError(f"{where} must be a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (Any,)
        return tuple(_coerce(inner, v, where) for v in value)
    if tp is bool:
        if not isinstance(value, bool):
            raise BarraxError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BarraxError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BarraxError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is str and not isinstance(value, str):
        raise BarraxError(f"{where} must be a string, got {value!r}")
    return value


def differing_fields(cls, stored: Any, want, where: str = "config") -> list[str]:
    """The top-level fields in which `stored` (a JSON config of `cls`; a field it lacks counts with its default, as
    `from_dict` restores it) differs from the config `want`, compared as JSON; [] if they are the same."""
    got = json.loads(json.dumps(to_dict(from_dict(cls, stored, where))))
    expected = json.loads(json.dumps(to_dict(want)))
    return sorted(k for k in expected.keys() | got.keys() if got.get(k) != expected.get(k))
