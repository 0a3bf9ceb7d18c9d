"""`_config`: configs to and from JSON, and the comparison a resumed experiment makes against stored runs."""

from dataclasses import dataclass, field

import pytest

from barrax._config import differing_fields, from_dict, to_dict
from barrax._errors import BarraxError


@dataclass(frozen=True)
class Inner:
    lr: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)


@dataclass(frozen=True)
class Outer:
    env: str = "hopper"
    steps: int = 10
    inner: Inner = field(default_factory=Inner)


def test_a_stored_config_equal_after_the_json_round_trip_differs_in_nothing():
    stored = to_dict(Outer(steps=5))  # tuples are lists once written as JSON
    stored["inner"]["hidden"] = list(stored["inner"]["hidden"])
    assert differing_fields(Outer, stored, Outer(steps=5)) == []


def test_a_field_the_stored_config_lacks_counts_with_its_default():
    assert differing_fields(Outer, {"env": "hopper"}, Outer()) == []
    assert differing_fields(Outer, {"env": "hopper"}, Outer(steps=11)) == ["steps"]


def test_differences_are_named_by_their_top_level_field_nested_ones_included():
    stored = to_dict(Outer(env="walker2d", inner=Inner(lr=3e-4)))
    assert differing_fields(Outer, stored, Outer()) == ["env", "inner"]


def test_a_malformed_stored_config_is_an_error_naming_where_it_is():
    with pytest.raises(BarraxError, match=r"run/config.json.steps must be an integer"):
        differing_fields(Outer, {"steps": "ten"}, Outer(), "run/config.json")
    with pytest.raises(BarraxError, match="unknown field"):
        from_dict(Outer, {"nope": 1})
