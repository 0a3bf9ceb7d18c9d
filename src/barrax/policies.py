"""Nominal policies for filters and evaluation: `policy(key, obs, t) -> action` (t: the step in the episode).

They are Equinox modules, so `barrax.evaluate.rollout` compiles once per kind of policy, not once per object.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp

from .envs import Box, Discrete


class Uniform(eqx.Module):
    """Uniformly random actions from the action space (the papers' nominal policy for filter evaluation)."""

    action_space: Discrete | Box = eqx.field(static=True)

    def __call__(self, key, obs, t):
        return self.action_space.sample(key)


class BangBang(eqx.Module):
    """The original SVF code's CartPole nominal policy, for any discrete actions: action `low` while
    t mod period < period / 2, else `high` (CartPole's defaults 0 and 1: left, then right)."""

    period: int = eqx.field(static=True, default=400)
    low: int = eqx.field(static=True, default=0)
    high: int = eqx.field(static=True, default=1)

    def __call__(self, key, obs, t):
        return jnp.where(t % self.period < self.period // 2, self.low, self.high).astype(jnp.int32)


class Deterministic(eqx.Module):
    """A deterministic policy `fn(obs) -> action` (e.g. a run's `.policy`) in the rollout signature."""

    fn: Callable

    def __call__(self, key, obs, t):
        return self.fn(obs)
