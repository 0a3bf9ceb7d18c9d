"""Algorithm 3 (safe exploration with a certified safeguard policy) and episodes on the real system.

`safe_action` draws `n` candidate actions from the exploration policy and returns the first whose predicted
successors are all certified (U(s, a, h) <= 0 under the model's confidence region), else the safeguard's action.
Candidates come from the actor's Gaussian with its std scaled by `noise_scale * logspace(0, -3, n)` (the original
code: from wide to nearly the mean), or uniformly from the action box.

`episodes` runs whole episodes of a JAX system with a given action rule as one jitted scan, vmapped over
episodes, and returns every transition with its alive mask, so the caller can count every real step and
violation and store the transitions. `gym_episodes` does the same on a black-box gymnasium env (a Python loop over
its steps; the action rule is jitted once).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..envs import SafeEnv, run_episodes
from . import adversarial


def candidates(key: jax.Array, actor, s: jax.Array, n: int, noise_scale: float, uniform: bool) -> jax.Array:
    """(n, action_dim) candidate actions in env units: noisy actor (wide to narrow) or uniform in the box."""
    low, high = jnp.asarray(actor.low, jnp.float32), jnp.asarray(actor.high, jnp.float32)
    if uniform:
        return jax.random.uniform(key, (n, low.shape[0]), jnp.float32, low, high)
    mean, log_std = actor.gaussian(s)
    scales = noise_scale * jnp.logspace(0.0, -3.0, n)[:, None]
    u = mean + jnp.exp(log_std) * scales * jax.random.normal(key, (n, mean.shape[0]))
    return actor.rescale(jnp.tanh(u))


def safe_action(key, actor, safeguard: Callable, h, model, s, n: int, noise_scale: float, uniform: bool):
    """Algorithm 3: `(action, used_safeguard)`."""
    cands = candidates(key, actor, s, n, noise_scale, uniform)
    u = jax.vmap(lambda a: adversarial.violation(h, model, s, a))(cands)
    ok = u <= 0
    first = jnp.argmax(ok)
    fallback = ~jnp.any(ok)
    return jnp.where(fallback, safeguard(s), cands[first]), fallback


class Transitions(NamedTuple):
    """Per episode and step (E, T, ...): what the real system did."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    alive: jax.Array
    """Whether the step was taken (episodes end on a violation or at the horizon)."""
    flag: jax.Array
    """The action rule's per-step flag (here: whether the safeguard acted)."""

    @property
    def steps(self) -> jax.Array:
        return jnp.sum(self.alive)

    @property
    def violations(self) -> jax.Array:
        return jnp.sum(self.terminated & self.alive)

    @property
    def returns(self) -> jax.Array:
        return jnp.sum(jnp.where(self.alive, self.reward, 0.0), axis=1)


@eqx.filter_jit
def episodes(env: SafeEnv, act: Callable, params, key: jax.Array, num: int, horizon: int | None = None) -> Transitions:
    """`num` episodes of `env` from its initial states with `act(key, params, s) -> (action, flag)`; jitted once
    per (env, act, shapes): `params` (networks) are traced."""
    horizon = env.spec.horizon if horizon is None else horizon

    def one(k):
        k_reset, k_run = jax.random.split(k)
        state = env.reset(k_reset)

        def body(carry, k):
            state, done = carry
            k_act, k_step = jax.random.split(k)
            s = env.observe(state)
            a, flag = act(k_act, params, s)
            a = jnp.reshape(a, env.action_space.shape)
            nxt, r, d, info = env.step(k_step, state, a)
            alive = ~done
            out = (s, a, r, env.observe(nxt), info["terminated"], alive, flag)
            return (jax.tree.map(lambda x, y: jnp.where(done, x, y), state, nxt), done | d), out

        _, out = jax.lax.scan(body, (state, jnp.zeros((), bool)), jax.random.split(k_run, horizon))
        return out

    return Transitions(*jax.vmap(one)(jax.random.split(key, num)))


_JITTED: dict[Callable, Callable] = {}


def gym_episodes(gym_env, act: Callable, params, key: jax.Array, num: int, horizon: int) -> Transitions:
    """`num` episodes of a gymnasium env (`terminated` = a violation, as `SafetyWrapper` sets it), padded to
    `horizon` steps, as `Transitions`. The real system is only ever seen through `reset` and `step`."""
    if act not in _JITTED:
        _JITTED[act] = eqx.filter_jit(act)
    rule = _JITTED[act]
    k_seed, k_act = jax.random.split(key)
    seeds = np.asarray(jax.random.randint(k_seed, (num,), 0, 2**31 - 1))
    keys = jax.random.split(k_act, num * horizon).reshape(num, horizon)
    obs_dim, act_shape = gym_env.observation_space.shape[0], gym_env.action_space.shape
    act_dim = int(np.prod(act_shape))
    out = {
        "obs": np.zeros((num, horizon, obs_dim), np.float32),
        "action": np.zeros((num, horizon, act_dim), np.float32),
        "reward": np.zeros((num, horizon), np.float32),
        "next_obs": np.zeros((num, horizon, obs_dim), np.float32),
        "terminated": np.zeros((num, horizon), bool),
        "alive": np.zeros((num, horizon), bool),
        "flag": np.zeros((num, horizon), bool),
    }
    episode = -1

    def policy(obs, t):
        nonlocal episode
        episode += t == 0  # the episodes run one after another, each from t = 0
        a, flag = rule(keys[episode, t], params, jnp.asarray(obs, jnp.float32))
        return np.asarray(a, np.float32).reshape(act_shape), flag

    steps = run_episodes(gym_env, policy, seed=[int(s) for s in seeds], max_steps=horizon)
    at = (steps.episode, steps.t)
    out["obs"][at], out["action"][at], out["reward"][at] = steps.obs, steps.action.reshape(-1, act_dim), steps.reward
    out["next_obs"][at], out["terminated"][at], out["flag"][at] = steps.next_obs, steps.terminated, steps.flag
    out["alive"][at] = True
    return Transitions(**{k: jnp.asarray(v) for k, v in out.items()})


__all__ = ["Transitions", "candidates", "episodes", "gym_episodes", "safe_action"]
