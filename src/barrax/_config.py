"""Frozen-dataclass configs to and from JSON, with strict checking of field names and types."""

from __future__ import annotations

import dataclasses
import json
import math
import types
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
    if origin in (typing.Union, types.UnionType):  # X | None
        if value is None:
            return None
        (inner, *_) = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(inner, value, where, complete)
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


def differing_fields(cls, stored: Any, want, where: str = "config", complete: bool = False) -> list[str]:
    """The top-level fields in which `stored` (a JSON config of `cls`) differs from the config `want`, compared as
    JSON; [] if they are the same. A field `stored` lacks counts with its default, unless `complete` (a run's record,
    which `barrax.load` reads strictly): then it is a `BarraxError`."""
    got = json.loads(json.dumps(to_dict(from_dict(cls, stored, where, complete))))
    expected = json.loads(json.dumps(to_dict(want)))
    return sorted(k for k in expected.keys() | got.keys() if got.get(k) != expected.get(k))


def check_fields(config, what: str, checks: dict[str, bool], allowed: dict[str, str], unbounded: tuple[str, ...] = ()) -> None:
    """Validate a config: every float field finite, then each named check; the one helper every config's `validate` calls.

    Arguments:
        config: the dataclass config.
        what: its name in messages (e.g. "DQN").
        checks: field name -> whether its value is allowed (cross-field conditions included).
        allowed: field name -> what is allowed (default: "a number > 0").
        unbounded: float fields that may be +-inf (never NaN), e.g. a clip bound that is off at inf.

    Raises:
        BarraxError: `bad {what} config value {field}={value!r}; allowed: ...` for the first non-finite float field or
            failed check. Why here: a NaN or inf rate would otherwise surface only as "training diverged", after training.
    """
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        floats = value if isinstance(value, tuple) else (value,)
        ok = math.isfinite if f.name not in unbounded else (lambda v: not math.isnan(v))
        if hints[f.name] in (float, float | None, tuple[float, ...]) and not all(
            v is None or (isinstance(v, (int, float)) and ok(v)) for v in floats
        ):
            raise BarraxError(f"bad {what} config value {f.name}={value!r}; allowed: a finite number")
    for name, ok in checks.items():
        if not ok:
            raise BarraxError(f"bad {what} config value {name}={getattr(config, name)!r}; allowed: {allowed.get(name, '> 0')}")


def integer(value, low: int = 1) -> bool:
    """Whether `value` is an int (not a bool) >= `low`."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def widths(value, empty: bool = False) -> bool:
    """Whether `value` is a tuple of layer widths, each an integer >= 1 (and non-empty unless `empty`)."""
    return isinstance(value, tuple) and (empty or len(value) > 0) and all(integer(w) for w in value)


def merged(config, *changes: dict[str, Any]):
    """`config` with each of `changes` applied in order: a field's new value, or, for a dataclass field, a dict of
    changes to its own fields (applied the same way). Presets are written as such dicts: a budget table and a
    per-system table, merged here.

    Raises:
        BarraxError: a change names a field that `config` does not have, naming the allowed ones.
    """
    for change in changes:
        fields = {f.name for f in dataclasses.fields(config)}
        unknown_ = sorted(set(change) - fields)
        if unknown_:
            raise BarraxError(
                f"unknown field(s) {', '.join(unknown_)} of {type(config).__name__}; allowed: {', '.join(sorted(fields))}"
            )
        new = {}
        for name, value in change.items():
            current = getattr(config, name)
            nested = dataclasses.is_dataclass(current) and isinstance(value, dict)
            new[name] = merged(current, value) if nested else value
        config = dataclasses.replace(config, **new)
    return config
