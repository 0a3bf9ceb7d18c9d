"""Bound propagation computes its matrix products in full float32 on every device: a GPU's default float32 matmul
(TF32 on recent NVIDIA GPUs) rounds far beyond the rounding slack the bounds allow for."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

from barrax.verify.bounds import bounds

_MLP = eqx.nn.MLP(2, 1, 16, 2, activation=jnp.tanh, key=jax.random.key(0))


@pytest.mark.parametrize("default", [None, "tensorfloat32", "bfloat16"])
def test_every_matmul_of_the_bounds_is_full_float32_whatever_the_default_precision(default):
    lo, hi = jnp.array([-0.5, -0.2]), jnp.array([0.3, 0.4])

    def upper(lo, hi):
        return bounds(lambda s: _MLP(s)[0], lo, hi).hi

    with jax.default_matmul_precision(default):
        text = jax.jit(upper).lower(lo, hi).as_text()
    dots = [line for line in text.splitlines() if "dot_general" in line]
    assert dots  # the MLP's layers propagate through dot_general
    precisions = {m for line in dots for m in re.findall(r"precision = \[(\w+), (\w+)\]", line)}
    assert precisions == {("HIGHEST", "HIGHEST")}, dots[:3]
