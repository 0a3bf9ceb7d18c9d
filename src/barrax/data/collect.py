"""Transition collection from any gymnasium env with `info["unsafe"]` (black-box systems), as D4RL-style arrays."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..envs import run_episodes


def collect_gym(env, policy: Callable, num_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`num_steps` transitions of `policy(key, obs, t)` on `env`, resetting at episode ends.

    Returns the D4RL keys `observations`, `actions`, `rewards`, `next_observations`, `terminals` (a violation or the
    env's own termination), `timeouts` (truncation) and DSRL's `costs` (1.0 on the transition that enters the unsafe
    set). Counts: `steps` = num_steps real steps; violations = `costs.sum()`.
    """
    if num_steps < 1:
        raise BarraxError(f"num_steps must be >= 1, got {num_steps}")
    key = jax.random.key(seed)

    def act(obs, t):
        nonlocal key
        key, k = jax.random.split(key)
        return policy(k, jnp.asarray(obs), t)

    steps = run_episodes(env, act, seed=seed, total_steps=num_steps, require_unsafe=True)
    return {
        "observations": steps.obs.astype(np.float32),
        "actions": steps.action,
        "rewards": steps.reward.astype(np.float32),
        "next_observations": steps.next_obs.astype(np.float32),
        "terminals": steps.terminated,
        "timeouts": steps.truncated,
        "costs": steps.unsafe.astype(np.float32),
    }
