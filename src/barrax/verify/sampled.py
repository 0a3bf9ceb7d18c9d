"""Sampled certificate checks: coverage and validity(alpha) (SVF paper, Section V-A.3).

These are Monte-Carlo estimates of one-step conditions on sampled states, not proofs.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..envs import SafeEnv, SafetySpec


def coverage(certificate: Callable, spec: SafetySpec, key: jax.Array, num: int = 10_000) -> jax.Array:
    """Fraction of states uniform in the state box with h >= 0."""
    s = spec.sample_box(key, num)
    return jnp.mean(jax.vmap(certificate)(s) >= 0)


def valid_states(certificate: Callable, env: SafeEnv, states: jax.Array, alpha: float) -> jax.Array:
    """Per state, whether the CBF conditions hold there under the true dynamics (`rho(h, x)` of the paper).

    rho = (x safe or h(x) < 0) and (h(x) < 0 or max_a h(f(x, a)) >= (1 - alpha) h(x)); the max is over all discrete
    actions, or over a grid of actions for a box.
    """
    actions = env.action_space.candidates()
    h = jax.vmap(certificate)(states)
    unsafe = jax.vmap(env.spec.is_unsafe)(states)
    nxt = jax.vmap(lambda s: jax.vmap(lambda a: env.dynamics(s, a))(actions))(states)
    h_next = jnp.max(jax.vmap(jax.vmap(certificate))(nxt), axis=1)
    outside = h < 0
    return (~unsafe | outside) & (outside | (h_next >= (1 - alpha) * h))


def validity(certificate: Callable, env: SafeEnv, states: jax.Array, alpha: float, mask: jax.Array | None = None) -> jax.Array:
    """Fraction of `states` (those where `mask` holds) that satisfy the CBF conditions, see `valid_states`."""
    ok = valid_states(certificate, env, states, alpha)
    if mask is None:
        return jnp.mean(ok)
    return jnp.sum(ok & mask) / jnp.maximum(jnp.sum(mask), 1)
