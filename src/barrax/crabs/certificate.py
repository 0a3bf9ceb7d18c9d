"""The CRABS certificate h(s) = 1 - Softplus(f(s) - f(s0)) - B_safe(s): h(s0) > 0 and h < 0 on unsafe states by construction."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

from ..envs import SafetySpec
from ..nn import MLP


class Barrier(eqx.Module):
    """h(s) = 1 - softplus(f(s) + g(s) - f(s0) - g(s0)) - B_safe(s), with f an MLP on the state scaled to the state
    box and g an optional fixed `prior` (a callable pytree, not trained; 0 if None).

    B_safe is the SafetySpec margin (> 1 exactly on unsafe states), so h < 0 there (R.2), and h(s0) =
    1 - log 2 - B_safe(s0) > 0 when s0 is well inside the safe set (R.1).
    """

    f: MLP
    s0: jax.Array
    centre: jax.Array
    scale: jax.Array
    margin: Callable = eqx.field(static=True)
    prior: Callable | None = None

    def __init__(
        self,
        spec: SafetySpec,
        s0: jax.Array,
        hidden: Sequence[int] = (64, 64),
        *,
        key: jax.Array,
        prior: Callable | None = None,
    ):
        low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
        self.f = MLP(spec.dim, 1, hidden, "tanh", key=key)
        self.s0 = jnp.asarray(s0, jnp.float32)
        self.centre, self.scale = (low + high) / 2, 2 / (high - low)
        self.margin = spec.margin
        self.prior = prior

    def raw(self, s: jax.Array) -> jax.Array:
        out = self.f((s - self.centre) * self.scale)[0]
        return out if self.prior is None else out + self.prior(s)

    def __call__(self, s: jax.Array) -> jax.Array:
        return 1.0 - jax.nn.softplus(self.raw(s) - self.raw(self.s0)) - self.margin(s)


def handcrafted(spec: SafetySpec, s0: jax.Array, hidden: Sequence[int] = (64, 64), *, key: jax.Array) -> Barrier:
    """The paper's handcrafted-barrier ablation: h(s) = 1 - log 2 - B_safe(s) (a `Barrier` whose f is constant), so
    its superlevel set is {B_safe <= 0.31}, a subset of the safe states (R.1, R.2) that is not certified viable (R.3)."""
    return constant_f(Barrier(spec, s0, hidden, key=key))


def constant_f(h: Barrier) -> Barrier:
    """`h` with its network's last layer zeroed: f is constant, so f(s) - f(s0) = 0 and only the prior and B_safe
    shape h."""
    last = h.f.layers[-1]
    assert last.bias is not None  # `MLP` builds its layers with biases
    zeros = (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias))
    return eqx.tree_at(lambda b: (b.f.layers[-1].weight, b.f.layers[-1].bias), h, zeros)
