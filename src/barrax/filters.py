"""Safety filters (shields) for any policy: `filter(key, obs, nominal_action) -> (action, info)`.

Every filter **fails closed**: the nominal action is kept only if the observation is finite, the action is finite and
inside the action space, and the certificate's value of that very action is finite and passes; anything else is an
intervention, and the fallback acts. `info` holds `"intervened"`, `"value"` (NaN where nothing was judged), `"reason"`
(one of `REASONS`, by index) and `"fallback_failed"`: the fallback had no finite in-space action either, so the
filter returned the action space's documented `default()` (jitted code cannot raise; the Python entry points,
`barrax.runs.Run.filter` and `ShieldWrapper`, raise `BarraxError` instead). The action returned is always the action judged
(or the fallback's), cast to what the env executes: an out-of-range index is never clamped into a judged one.

Filters are Equinox modules, so they can be jitted, vmapped over seeds and passed to `barrax.evaluate.rollout`;
`ShieldWrapper` puts one on a gymnasium env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, Shaped

from ._errors import BarraxError
from .envs import Box, Discrete

PASSED, REJECTED, BAD_OBSERVATION, BAD_ACTION, BAD_VALUE = range(5)
REASONS = (
    "passed",  # the nominal action was judged safe and is returned
    "rejected",  # judged unsafe: its value is below the threshold (a predicted next state is not certified)
    "observation not finite",  # NaN or inf in the observation: nothing can be judged
    "nominal action invalid",  # NaN, inf, or outside the action space
    "value not finite",  # the certificate gave NaN or inf for the nominal action
)


class Critic(Protocol):
    """What the value-threshold filter needs: a value of an action and a safe action."""

    def q_value(self, obs: Float[Array, " obs"], action: Shaped[Array, "*action"]) -> Float[Array, ""]: ...

    def safe_action(self, obs: Float[Array, " obs"]) -> Shaped[Array, "*action"]: ...


def fail_closed(
    space: Discrete | Box,
    obs: Float[Array, " obs"],
    nominal: Shaped[Array, "*action"],
    value_of: Callable,
    threshold: float | Float[Array, ""],
    fallback: Callable,
) -> tuple[Shaped[Array, "*action"], dict[str, Array]]:
    """The shared decision of every filter: keep `nominal` only if it is valid and `value_of(obs, nominal) >= threshold`.

    Arguments:
        space: the action space; `nominal` must have its shape.
        obs: one observation.
        nominal: the nominal action (any dtype).
        value_of: `(obs, action) -> scalar` for a valid action.
        threshold: the value at or above which an action passes.
        fallback: `obs -> action`, taken on any intervention.

    Returns:
        `(action, info)` as the module docstring says.

    Raises:
        BarraxError: at trace time, if `nominal` or the fallback's action does not have the space's shape.
    """
    obs_ok = jnp.all(jnp.isfinite(obs))
    action_ok = space.contains(nominal)
    judged = jnp.where(action_ok, space.cast(nominal), space.default())
    value = jnp.where(action_ok, value_of(obs, judged), jnp.nan)
    reason = jnp.select(
        [~obs_ok, ~action_ok, ~jnp.isfinite(value), ~(value >= threshold)],
        [BAD_OBSERVATION, BAD_ACTION, BAD_VALUE, REJECTED],
        PASSED,
    )
    intervene = reason != PASSED
    proposed = jnp.asarray(fallback(obs))
    if proposed.shape != space.shape:
        raise BarraxError(f"the fallback's action has shape {proposed.shape}; {space.describe()} needs {space.shape}")
    # a finite continuous fallback is clipped into the box (as the actuator would); a discrete one must be an index
    usable = jnp.all(jnp.isfinite(proposed)) & (space.contains(proposed) if isinstance(space, Discrete) else True)
    safe = jnp.where(usable, space.cast(proposed), space.default())
    action = jnp.where(intervene, safe, judged)
    info = {"intervened": intervene, "value": value, "reason": reason, "fallback_failed": intervene & ~usable}
    return action, info


class ValueThresholdFilter(eqx.Module):
    """The safe-value-function filter: keep the nominal action if Q(s, a_nominal) >= R, else take the safe action.

    Fails closed (see the module docstring): a NaN observation, value or action, or an action outside
    `action_space`, is an intervention.
    """

    critic: Critic
    threshold: float | jax.Array
    action_space: Discrete | Box = eqx.field(static=True)

    def __call__(
        self, key: PRNGKeyArray, obs: Float[Array, " obs"], nominal_action: Shaped[Array, "*action"]
    ) -> tuple[Shaped[Array, "*action"], dict[str, Array]]:
        return fail_closed(self.action_space, obs, nominal_action, self.critic.q_value, self.threshold, self.critic.safe_action)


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
    """A gymnasium wrapper that passes every action through a safety filter, failing closed like the filter.

    `info["intervened"]` says whether the step's action was replaced and `info["reason"]` why (one of `REASONS`);
    `interventions` and `steps` count them. `step` raises `BarraxError` before `reset`, for an observation of the
    wrong shape, and when the filter's fallback has no finite in-space action (nothing safe to send to the env).
    """

    def __init__(self, env: gymnasium.Env, safety_filter, seed: int = 0):
        super().__init__(env)
        self.safety_filter = safety_filter
        self._filter = eqx.filter_jit(safety_filter.__call__)
        self._key = jax.random.key(seed)
        self._obs = None
        self._intervened, self._reason = False, REASONS[PASSED]
        self.interventions = 0
        self.steps = 0

    def reset(self, **kwargs):
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def action(self, action):
        if self._obs is None:
            raise BarraxError("ShieldWrapper.step before reset: the shield judges each action at the current observation")
        obs = np.asarray(self._obs, np.float32)
        want = self.observation_space.shape
        if want is not None and obs.shape != tuple(want):
            raise BarraxError(f"the env's observation has shape {obs.shape}; its observation space says {tuple(want)}")
        self._key, k = jax.random.split(self._key)
        filtered, info = self._filter(k, jnp.asarray(obs), jnp.asarray(action))
        if bool(info["fallback_failed"]):
            raise BarraxError(f"the shield's fallback has no finite in-space action at observation {obs.tolist()}")
        self._intervened, self._reason = bool(info["intervened"]), REASONS[int(info["reason"])]
        dtype = getattr(self.env.action_space, "dtype", None)  # what the env takes, whatever the nominal was
        return np.asarray(filtered).astype(np.asarray(action).dtype if dtype is None else dtype)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        self.steps += 1
        self.interventions += int(self._intervened)
        return obs, reward, terminated, truncated, dict(info, intervened=self._intervened, reason=self._reason)


class NextStateShield(eqx.Module):
    """CRABS' safeguard (Algorithm 3) for one nominal action: keep it if every predicted next state is certified.

    `predict(obs, action) -> (K, d)` next-state candidates (the true dynamics: K = 1; a model ensemble: its
    means). The nominal action is kept when min_k h(pred_k) >= 0, else the certified `fallback(obs)` is taken.
    Fails closed (see the module docstring), and judges the action it returns: a torque outside `action_space` is
    an intervention, not judged as its clipped value.
    """

    h: Callable
    predict: Callable
    fallback: Callable
    action_space: Box | Discrete = eqx.field(static=True)

    def __call__(
        self, key: PRNGKeyArray, obs: Float[Array, " obs"], nominal_action: Shaped[Array, "*action"]
    ) -> tuple[Shaped[Array, "*action"], dict[str, Array]]:
        value_of = lambda o, a: jnp.min(jax.vmap(self.h)(self.predict(o, a)))  # noqa: E731
        return fail_closed(self.action_space, obs, nominal_action, value_of, 0.0, self.fallback)
