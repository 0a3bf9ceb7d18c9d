"""A system from plain functions: `from_function(dynamics, spec, ...)` wraps a pure JAX step function (and, for a
stochastic system, a diffusion matrix) with a `SafetySpec` into a `SafeEnv`, so a user need not write a subclass.

The result is a frozen dataclass like the shipped systems: hashable (a static argument to `jax.jit`), jittable and
vmappable, and it passes `check_env` when the functions do. Two `from_function` calls with the same functions and
spec give equal envs, so jitted code compiles once for both.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Shaped

from .._errors import BarraxError
from ._base import EulerMaruyamaStep, SafeEnv, SafetySpec
from ._spaces import Box, Discrete

Dynamics = Callable[[Array, Array], Array]  # (s (d,), a) -> s_next (d,)
Reward = Callable[[Array, Array, Array], Array]  # (s, a, s_next) -> scalar
Diffusion = Callable[[Array], Array]  # s (d,) -> G (d, m)
DEFAULT_REWARD_DESCRIPTION = "0 per step (no task reward)"


def zero_reward(s: Float[Array, " d"], a: Shaped[Array, "*action"], s_next: Float[Array, " d"]) -> Float[Array, ""]:
    """The default reward of `from_function`: 0 for every transition. A system given without a task is about safety
    only; a reward of its own (e.g. 1 per step) would hide a task inside what methods read as the safety signal."""
    return jnp.zeros((), jnp.float32)


@dataclass(frozen=True, kw_only=True)
class FunctionEnv(SafeEnv):
    """A deterministic `SafeEnv` whose `dynamics` and `reward` are the plain functions `dynamics_fn` and `reward_fn`
    (made by `from_function`)."""

    dynamics_fn: Dynamics
    reward_fn: Reward = zero_reward

    def dynamics(self, s, a):
        return self.dynamics_fn(s, a)

    def reward(self, s, a, s_next):
        return self.reward_fn(s, a, s_next)


@dataclass(frozen=True, kw_only=True)
class StochasticFunctionEnv(EulerMaruyamaStep, FunctionEnv):
    """A `FunctionEnv` with noise: `dynamics_fn` is the drift step and `diffusion_fn(s)` the matrix G (d, m); a step is
    s' = dynamics_fn(s, a) + sqrt(dt) G(s) xi, xi ~ N(0, I_m) (`EulerMaruyamaStep`, with dt = `spec.dt`)."""

    diffusion_fn: Diffusion

    @property
    def dt(self) -> float:
        """Seconds per step, the spec's: the Euler-Maruyama increment's time step."""
        return self.spec.dt

    def diffusion(self, s):
        return self.diffusion_fn(s)


def from_function(
    dynamics: Dynamics,
    spec: SafetySpec,
    *,
    id: str,
    action_space: Box | Discrete,
    reward: Reward | None = None,
    diffusion: Diffusion | None = None,
    observation_space: Box | None = None,
    description: str = "",
    violation_reward: float | None = None,
) -> FunctionEnv:
    """A `SafeEnv` from a step function and a `SafetySpec`, without writing a subclass.

    Arguments:
        dynamics: `dynamics(s, a) -> s_next`, a pure JAX function of the float32 state (d,) and an action of
            `action_space`; for a stochastic system, the deterministic (drift) part of one step.
        spec: the system's `SafetySpec` (its `dt` is also the Euler-Maruyama time step).
        id: the system's name (`env.id`, shown by `barrax envs`).
        action_space: a `barrax.envs.Box` or `barrax.envs.Discrete`.
        reward: `reward(s, a, s_next) -> scalar`; default `zero_reward`, 0 per step.
        diffusion: `diffusion(s) -> G`, shape (d, m): the system is then stochastic, each step adding
            sqrt(dt) G(s) xi with xi ~ N(0, I_m) drawn from the step's key (`step_with_noise` takes xi instead).
        observation_space: a `Box` of shape (d,) (observations are the state); default the unbounded box.
        description: the reward, in words; default "0 per step (no task reward)" when `reward` is None.
        violation_reward: if set, the reward of the transition that enters the unsafe set.

    Returns:
        A `FunctionEnv` (a `StochasticFunctionEnv` when `diffusion` is given): frozen, hashable and jittable.

    Raises:
        BarraxError: an argument has the wrong type, or `dynamics`, `diffusion` or `reward` does not trace to the
            shape it must have, (d,), (d, m) or (), on a float32 state and an action of `action_space` (`jax.eval_shape`).
    """
    _check_types(dynamics, spec, id, action_space, reward, diffusion, observation_space, description, violation_reward)
    if observation_space is None:
        observation_space = Box((-math.inf,) * spec.dim, (math.inf,) * spec.dim)
    if reward is None:
        reward, description = zero_reward, description or DEFAULT_REWARD_DESCRIPTION
    _check_shapes(dynamics, spec, action_space, reward, diffusion)
    common = {"id": id, "spec": spec, "action_space": action_space, "observation_space": observation_space}
    common |= {"description": description, "violation_reward": violation_reward, "dynamics_fn": dynamics}
    if diffusion is None:
        return FunctionEnv(**common, reward_fn=reward)
    return StochasticFunctionEnv(**common, reward_fn=reward, diffusion_fn=diffusion)


def _check_types(dynamics, spec, id, action_space, reward, diffusion, observation_space, description, violation_reward):
    """A `BarraxError` naming the first argument of `from_function` of the wrong type."""
    if not isinstance(id, str) or not id.strip():
        raise BarraxError(f"from_function: id must be a non-empty string, got {id!r}")
    where = f"from_function(id={id!r})"
    for name, fn, optional in (("dynamics", dynamics, False), ("reward", reward, True), ("diffusion", diffusion, True)):
        if not callable(fn) and not (optional and fn is None):
            allowed = "None or a function" if optional else "a function"
            raise BarraxError(f"{where}: {name} must be {allowed} of JAX arrays, got {type(fn).__name__} {fn!r:.60}")
    if not isinstance(spec, SafetySpec):
        raise BarraxError(f"{where}: spec must be a barrax.envs.SafetySpec, got {type(spec).__name__}")
    if not isinstance(action_space, Box | Discrete):
        raise BarraxError(
            f"{where}: action_space must be barrax.envs.Box or barrax.envs.Discrete, got {type(action_space).__name__}"
        )
    if observation_space is not None and (not isinstance(observation_space, Box) or observation_space.shape != (spec.dim,)):
        got = observation_space.describe() if isinstance(observation_space, Box) else type(observation_space).__name__
        raise BarraxError(f"{where}: observation_space must be None or a Box of shape ({spec.dim},), the state's, got {got}")
    if not isinstance(description, str):
        raise BarraxError(f"{where}: description must be a string, got {type(description).__name__}")
    real = isinstance(violation_reward, int | float | np.integer | np.floating) and not isinstance(violation_reward, bool)
    if violation_reward is not None and not (real and math.isfinite(violation_reward)):
        raise BarraxError(f"{where}: violation_reward must be None or a finite number, got {violation_reward!r}")


def _check_shapes(dynamics, spec, action_space, reward, diffusion) -> None:
    """A `BarraxError` if a function does not trace, or traces to the wrong shape, on a float32 state (d,) and an
    action of `action_space`'s shape and dtype (by `jax.eval_shape`: nothing is computed)."""
    s = jax.ShapeDtypeStruct((spec.dim,), jnp.float32)
    a = jax.ShapeDtypeStruct(action_space.shape, action_space.default().dtype)
    d = spec.dim
    out = _traced("dynamics(s, a)", dynamics, s, a)
    if tuple(out.shape) != (d,):
        raise BarraxError(f"from_function: dynamics(s, a) has shape {tuple(out.shape)}; expected ({d},), the state's")
    r = _traced("reward(s, a, s_next)", reward, s, a, s)
    if tuple(r.shape) != ():
        raise BarraxError(f"from_function: reward(s, a, s_next) has shape {tuple(r.shape)}; expected (), a scalar")
    if diffusion is not None:
        g = _traced("diffusion(s)", diffusion, s)
        if len(g.shape) != 2 or g.shape[0] != d or g.shape[1] < 1:
            raise BarraxError(
                f"from_function: diffusion(s) has shape {tuple(g.shape)}; expected ({d}, m), G of ds = f dt + G dW with "
                "m >= 1 noise channels (e.g. sigma * jnp.eye(d) for independent noise on each coordinate)"
            )


def _traced(what: str, fn, *args) -> jax.ShapeDtypeStruct:
    """The shape and dtype of `fn(*args)` by `jax.eval_shape`; a `BarraxError` naming `what` if tracing fails."""
    try:
        out = jax.eval_shape(fn, *args)
    except Exception as e:
        text = (str(e).strip().splitlines() or [""])[0][:200]
        raise BarraxError(f"from_function: {what} raised {type(e).__name__} when traced: {text}") from e
    if not hasattr(out, "shape"):
        raise BarraxError(f"from_function: {what} returned {type(out).__name__}; expected a JAX array")
    return out
