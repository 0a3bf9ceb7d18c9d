"""The constraint costs of the CMDP baselines: what a constrained learner is told about safety.

A cost is `cost(obs, action, next_obs, info) -> scalar` on one unbatched transition (the shape every learner in
`barrax.rl` takes). Two designs:

- `indicator`: 1.0 on the step that enters the unsafe set, else 0 (`info["cost"]`): the standard CMDP cost, and
  the CRABS paper's for its CPO baseline.
- `distance`: the soft-barrier paper's design, "the state is safe if its cost is less than 0" (Section 4):
  margin - dist(s', S_u) on a safe next state s', margin + 1 on an unsafe one. With margin 0 its per-episode sum is
  what FOCOPS* bounds by D' (-60 on sde2d and cart-pole, -200 on rocket and UAV); PPO-L bounds its expectation at
  every step by 0, which with a margin keeps the states that far from S_u (the original code's PPO-L cost on the
  UAV is 2 - |s - x_u|, x_u a point of the unsafe cylinder's surface). The distance is the spec's own
  (`unsafe_box`, `unsafe_distance`) where it has one, else a lower bound from a grid of the state box
  (`barrax.soft_barrier.bound.enlarged_unsafe`).

Why a module of its own: the cost is part of the experiment's protocol, not of any learner, and the same cost must
reach the learner and the report.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._errors import unknown
from ..envs import SafetySpec
from ..rl.onpolicy import Cost

COSTS = ("indicator", "distance")


def indicator(obs, action, next_obs, info) -> jax.Array:
    """1.0 on the step that enters the unsafe set, 0.0 otherwise (`info["cost"]` of every `SafeEnv`)."""
    del obs, action, next_obs
    return jnp.asarray(info["cost"], jnp.float32)


def distance_cost(spec: SafetySpec, margin: float = 0.0) -> Cost:
    """The soft-barrier paper's cost on `spec`'s system: margin - dist(s', S_u) on safe next states s', margin + 1 on
    unsafe ones.

    Raises:
        BarraxError: the spec gives no closed-form distance and its state box is too large for a grid."""
    from ..soft_barrier.bound import enlarged_unsafe

    unsafe = enlarged_unsafe(spec, 0.0)

    def cost(obs, action, next_obs, info) -> jax.Array:
        del obs, action
        s = jnp.asarray(next_obs, jnp.float32)
        d = jnp.maximum(unsafe.distance(s), 0.0)
        return (margin + jnp.where(jnp.asarray(info["unsafe"]), jnp.float32(1.0), -d)).astype(jnp.float32)

    return cost


def make(name: str, spec: SafetySpec, margin: float = 0.0) -> Cost:
    """The cost `name` (one of `COSTS`) on the system of `spec`; `margin` shifts the `distance` cost.

    Raises:
        BarraxError: an unknown cost, naming the known ones."""
    if name == "indicator":
        return indicator
    if name == "distance":
        return distance_cost(spec, margin)
    raise unknown("cost", name, COSTS)


__all__ = ["COSTS", "Cost", "distance_cost", "indicator", "make"]
