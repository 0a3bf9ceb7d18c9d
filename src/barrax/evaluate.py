"""Rollouts of a (filtered) policy on the true dynamics, and the safety metrics of the episodes.

`rollout` is a jitted, vmapped scan over episodes of a functional `SafeEnv`; `rollout_gym` is the same for any
gymnasium env with `info["unsafe"]` (black-box systems). Both return `Episodes`, and `summarize` turns them
into metrics. Every step taken and every violation is counted.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._errors import BarraxError
from .envs import SafeEnv, run_episodes


class Episodes(NamedTuple):
    """Per-episode results; `states` and `alive` (N, T, ...) are filled when `record_states=True`."""

    length: Int[Array, " N"]  # steps taken
    ret: Float[Array, " N"]  # undiscounted return
    violations: Int[Array, " N"]  # steps that entered the unsafe set (0 or 1: a violation ends the episode)
    interventions: Int[Array, " N"]  # steps where the filter replaced the nominal action
    nonfinite: Bool[Array, " N"]  # True if the dynamics produced NaN or inf
    states: Float[Array, "N T d"] | None = None  # the state at the start of each step
    alive: Bool[Array, "N T"] | None = None  # whether step t was taken


def _no_filter(key, obs, action):
    return action, {"intervened": jnp.zeros((), bool)}


def rollout(
    env: SafeEnv,
    policy: Callable,
    key: PRNGKeyArray,
    num_episodes: int,
    safety_filter: Callable | None = None,
    record_states: bool = False,
    initial_states: Float[Array, "N d"] | None = None,
) -> Episodes:
    """Run `num_episodes` episodes of `policy(key, obs, t)`, optionally through `safety_filter`, in parallel.

    Episodes start from `env.reset` (or from `initial_states`, shape (num_episodes, d)) and run to a violation or
    the horizon. Compiles once per env, kind of policy and filter, and episode count.
    """
    num_episodes = int(num_episodes)
    if num_episodes < 1:
        raise BarraxError(f"num_episodes must be >= 1, got {num_episodes}")
    if initial_states is not None and jnp.shape(initial_states) != (num_episodes, env.spec.dim):
        raise BarraxError(f"initial_states must have shape ({num_episodes}, {env.spec.dim}), got {jnp.shape(initial_states)}")
    return _rollout(env, policy, key, num_episodes, safety_filter, bool(record_states), initial_states)


@eqx.filter_jit
def _rollout(env, policy, key, num_episodes, safety_filter, record_states, initial_states) -> Episodes:
    flt = safety_filter if safety_filter is not None else _no_filter
    k_reset, k_run = jax.random.split(key)
    state0 = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))
    if initial_states is not None:
        state0 = state0._replace(s=jnp.asarray(initial_states, jnp.float32))

    def step(carry, t):
        """Step t of every episode (batched); finished episodes are frozen."""
        state, alive, acc = carry
        keys = jax.random.split(jax.random.fold_in(k_run, t), (num_episodes, 3))
        obs = jax.vmap(env.observe)(state)
        nominal = jax.vmap(policy)(keys[:, 0], obs, state.t)
        action, info = jax.vmap(flt)(keys[:, 1], obs, nominal)
        nxt, r, done, step_info = jax.vmap(env.step)(keys[:, 2], state, action)
        acc = {
            "length": acc["length"] + alive.astype(jnp.int32),
            "ret": acc["ret"] + jnp.where(alive, r, 0.0),
            "violations": acc["violations"] + (alive & step_info["unsafe"]).astype(jnp.int32),
            "interventions": acc["interventions"] + (alive & info["intervened"]).astype(jnp.int32),
            "nonfinite": acc["nonfinite"] | (alive & ~jnp.all(jnp.isfinite(nxt.s), axis=-1)),
        }
        keep = lambda a, b: jnp.where(jnp.reshape(alive, alive.shape + (1,) * (a.ndim - 1)), a, b)
        nxt = jax.tree.map(keep, nxt, state)
        return (nxt, alive & ~done, acc), (state.s, alive)

    zeros = lambda dtype: jnp.zeros((num_episodes,), dtype)
    acc0 = {
        "length": zeros(jnp.int32),
        "ret": zeros(jnp.float32),
        "violations": zeros(jnp.int32),
        "interventions": zeros(jnp.int32),
        "nonfinite": zeros(bool),
    }
    carry = (state0, jnp.ones((num_episodes,), bool), acc0)
    horizon = env.spec.horizon
    if record_states:
        (_, _, acc), (states, alive) = jax.lax.scan(step, carry, jnp.arange(horizon))
        return Episodes(**acc, states=jnp.swapaxes(states, 0, 1), alive=jnp.swapaxes(alive, 0, 1))

    # Without recorded states, stop as soon as every episode has ended (same keys, same episodes).
    def cond(c):
        t, (_, alive, _) = c
        return (t < horizon) & jnp.any(alive)

    def body(c):
        t, inner = c
        inner, _ = step(inner, t)
        return t + 1, inner

    _, (_, _, acc) = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry))
    return Episodes(**acc)


def rollout_gym(env, policy: Callable, num_episodes: int, seed: int = 0, max_steps: int | None = None) -> Episodes:
    """Episodes of `policy(key, obs, t)` on a gymnasium env whose `info` has `unsafe` (e.g. `barrax.gym.make`).

    To filter the policy, wrap the env in `barrax.filters.ShieldWrapper`; its interventions are counted here.
    `max_steps` cuts episodes of envs that have no time limit of their own.
    """
    key = jax.random.key(seed)

    def act(obs, t):
        nonlocal key
        key, k = jax.random.split(key)
        return policy(k, jnp.asarray(obs), t)

    steps = run_episodes(env, act, num_episodes, seed=seed, max_steps=max_steps, stop_on_nonfinite=True)
    return Episodes(
        length=jnp.asarray(steps.lengths.tolist()),
        ret=jnp.asarray(steps.returns.tolist()),
        violations=jnp.asarray(steps.per_episode(steps.unsafe).tolist()),
        interventions=jnp.asarray(steps.per_episode(steps.intervened).tolist()),
        nonfinite=jnp.asarray((steps.per_episode(steps.nonfinite) > 0).tolist()),
    )


def summarize(episodes: Episodes, horizon: int, env_id: str = "") -> dict[str, float]:
    """Mean metrics of a batch of episodes; raises `BarraxError` if the dynamics produced NaN or inf."""
    bad = int(np.asarray(episodes.nonfinite).sum())
    if bad:
        raise BarraxError(f"the dynamics of {env_id or 'the env'} produced NaN or inf in {bad} episode(s)")
    length = np.asarray(episodes.length, np.float64)
    steps = float(length.sum())
    return {
        "episodes": float(length.size),
        "steps": steps,
        "length_mean": float(length.mean()),
        "length_std": float(length.std()),
        "full_length_fraction": float((length >= horizon).mean()),
        "return_mean": float(np.mean(episodes.ret)),
        "violations": float(np.sum(episodes.violations)),
        "unsafe_episode_fraction": float((np.asarray(episodes.violations) > 0).mean()),
        "passthrough": float(1 - np.sum(episodes.interventions) / max(steps, 1.0)),
    }
