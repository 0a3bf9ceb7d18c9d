"""The public API's type annotations (jaxtyping shapes included) evaluate: a malformed shape string such as two
variadic axes would raise here, not in a user's type checker or the docs build."""

import typing

import pytest

from barrax import evaluate, filters, runs
from barrax.envs import _base as envs_base
from barrax.svf.certificate import ValueCertificate
from barrax.verify import sampled

PUBLIC = [
    runs.Run.certificate,
    runs.Run.policy,
    runs.Run.filter,
    filters.fail_closed,
    filters.ValueThresholdFilter.__call__,
    filters.NextStateShield.__call__,
    envs_base.SafeEnv.step,
    envs_base.SafeEnv.dynamics,
    envs_base.SafeEnv.reward,
    envs_base.SafetySpec,
    envs_base.SafetySpec.sample_box,
    evaluate.Episodes,
    evaluate.rollout,
    ValueCertificate.__call__,
    sampled.coverage,
    sampled.validity,
]


@pytest.mark.parametrize("obj", PUBLIC, ids=lambda o: getattr(o, "__qualname__", str(o)))
def test_annotations_evaluate_and_name_shapes(obj):
    hints = typing.get_type_hints(obj)
    assert hints, f"{obj} has no annotations"
