"""Safety filters (shields) for any policy: `filter(key, obs, nominal_action) -> (action, info)`.

`info["intervened"]` is True when the nominal action was replaced. Filters are Equinox modules, so they can be
jitted, vmapped over seeds and passed to `barrax.evaluate.rollout`; `ShieldWrapper` puts one on a gymnasium env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from ._errors import BarraxError


class Critic(Protocol):
    """What the value-threshold filter needs: a value of an action and a safe action."""

    def q_value(self, obs: jax.Array, action: jax.Array) -> jax.Array: ...

    def safe_action(self, obs: jax.Array) -> jax.Array: ...


class ValueThresholdFilter(eqx.Module):
    """The safe-value-function filter: keep the nominal action if Q(s, a_nominal) >= R, else take the safe action."""

    critic: Critic
    threshold: float | jax.Array

    def __call__(self, key, obs, nominal_action):
        value = self.critic.q_value(obs, nominal_action)
        intervene = value < self.threshold
        safe = self.critic.safe_action(obs)
        action = jnp.where(intervene, safe, nominal_action)
        return action, {"intervened": intervene, "value": value}


class MinCritic(eqx.Module):
    """Several critics as one pessimistic `Critic`: Q(s, a) = min over the members, the first member's safe action.

    A value-threshold filter on it admits an action only where every member does (critics trained apart tend to
    disagree on actions their data never held); the fallback stays a single policy (averaging actions of different policies
    need not give a safe one).
    """

    members: tuple

    def __init__(self, members):
        self.members = tuple(members)
        if not self.members:
            raise BarraxError("MinCritic needs at least one critic, got none")

    def q_value(self, obs, action):
        return jnp.min(jnp.stack([m.q_value(obs, action) for m in self.members]))

    def safe_action(self, obs):
        return self.members[0].safe_action(obs)


class ShieldWrapper(gymnasium.ActionWrapper):
    """A gymnasium wrapper that passes every action through a safety filter.

    `info["intervened"]` says whether the step's action was replaced; `interventions` and `steps` count them.
    """

    def __init__(self, env: gymnasium.Env, safety_filter, seed: int = 0):
        super().__init__(env)
        self.safety_filter = safety_filter
        self._filter = eqx.filter_jit(safety_filter.__call__)
        self._key = jax.random.key(seed)
        self._obs = None
        self._intervened = False
        self.interventions = 0
        self.steps = 0

    def reset(self, **kwargs):
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def action(self, action):
        self._key, k = jax.random.split(self._key)
        filtered, info = self._filter(k, jnp.asarray(self._obs, jnp.float32), jnp.asarray(action))
        self._intervened = bool(info["intervened"])
        return np.asarray(filtered).astype(np.asarray(action).dtype)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        self.steps += 1
        self.interventions += int(self._intervened)
        return obs, reward, terminated, truncated, dict(info, intervened=self._intervened)


class NextStateShield(eqx.Module):
    """CRABS' safeguard (Algorithm 3) for one nominal action: keep it if every predicted next state is certified.

    `predict(obs, action) -> (K, d)` next-state candidates (the true dynamics: K = 1; a model ensemble: its
    means). The nominal action is kept when min_k h(pred_k) >= 0, else the certified `fallback(obs)` is taken.
    """

    h: Callable
    predict: Callable
    fallback: Callable

    def __call__(self, key, obs, nominal_action):
        value = jnp.min(jax.vmap(self.h)(self.predict(obs, nominal_action)))
        intervene = value < 0
        action = jnp.where(intervene, self.fallback(obs), nominal_action)
        return action, {"intervened": intervene, "value": value}


class ShieldedRun:
    """What a run with a continuous-action filter serves (CRABS, soft barriers, offline SVF): jitted, batched
    `certificate` and `policy`, and its `filter`. Subclasses call `_serve` once their networks are loaded."""

    def _serve(self, h, policy, safety_filter) -> None:
        from ._batch import over_leading_axes

        self._h = jax.jit(over_leading_axes(h))
        self._pi = jax.jit(over_leading_axes(policy))
        self._filter = eqx.filter_jit(safety_filter.__call__)

    def certificate(self, obs) -> jax.Array:
        """h(obs) >= 0 means certified safe; batched over leading axes."""
        return self._h(jnp.asarray(obs, jnp.float32))

    def policy(self, obs) -> jax.Array:
        """The run's policy (its action); batched over leading axes."""
        return self._pi(jnp.asarray(obs, jnp.float32))

    def filter(self, key, obs, nominal_action):
        """`(action, info)`: the nominal action unless the run's filter rejects it (see its `safety_filter`)."""
        return self._filter(key, jnp.asarray(obs, jnp.float32), jnp.asarray(nominal_action, jnp.float32))
