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


def from_dict(cls, data: Any, where: str = "config", complete: bool = False):
    """Rebuild dataclass `cls` from `data`.

    Arguments:
        cls: the (frozen) dataclass; nested dataclass fields are rebuilt the same way.
        data: the JSON object.
        where: where `data` came from, for the messages.
        complete: require every field (a run's record holds them all: one that lacks some is corrupt, not defaulted).

    Raises:
        BarraxError: naming an unknown, mistyped or (with `complete`) missing field.
    """
    if not isinstance(data, dict):
        raise BarraxError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(data) - fields)
    if extra:
        raise BarraxError(f"unknown field(s) {', '.join(extra)} in {where}; allowed: {', '.join(sorted(fields))}")
    missing = sorted(fields - set(data))
    if complete and missing:
        raise BarraxError(f"{where} is corrupt: it lacks the field(s) {', '.join(missing)} (a run's record holds every field)")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}", complete)
    return cls(**kwargs)


def _coerce(tp, value, where, complete=False):
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where, complete)
    origin = typing.get_origin(tp)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise BarraxError(f"{where} must be a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (Any,)
        return tuple(_coerce(inner, v, where, complete) for v in value)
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
