"""The functional safe-environment API: `SafetySpec`, `EnvState` and the `SafeEnv` base class."""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, Shaped

from ._spaces import Box, Discrete


class EnvState(NamedTuple):
    """The state of a functional env: the physical state `s` and the step count `t` of the episode."""

    s: Float[Array, " d"]
    t: Int[Array, ""]


@dataclass(frozen=True)
class SafetySpec:
    """What is safe for a system, in terms of its physical state `s` (a float32 vector).

    - `is_unsafe(s)`: the unsafe set, a bool.
    - `margin(s)`: a smooth margin, CRABS' B_safe: 0 deep inside the safe set, 1 on its boundary, > 1 exactly on
      unsafe states.
    - `state_units`: the unit of each state coordinate, for figures.
    - `sample_initial(key)`: a draw from the initial set.
    - `box_low`, `box_high`: the state box used for sampling (the SVF supervised loss), grids and verification.
    - `horizon` (steps) and `dt` (seconds per step); `initial_set`, `unsafe_set`: human-readable descriptions.
    - The unsafe set's geometry, where known (methods that need it read it here, never from a system's code):
      `unsafe_coords`, the coordinates it constrains; `unsafe_box`, its (low, high) if it is a box; `unsafe_distance`,
      the exact Euclidean distance to it. Each defaults to None, the conservative reading: every coordinate counts,
      and a distance is computed on a grid of the state box.
    """

    state_names: tuple[str, ...]
    is_unsafe: Callable[[Float[Array, " d"]], Bool[Array, ""]]
    margin: Callable[[Float[Array, " d"]], Float[Array, ""]]
    sample_initial: Callable[[PRNGKeyArray], Float[Array, " d"]]
    box_low: tuple[float, ...]
    box_high: tuple[float, ...]
    horizon: int
    dt: float
    initial_set: str
    unsafe_set: str
    state_units: tuple[str, ...] = ()
    unsafe_coords: tuple[int, ...] | None = None
    unsafe_box: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    unsafe_distance: Callable[[Float[Array, " d"]], Float[Array, ""]] | None = None

    @property
    def dim(self) -> int:
        return len(self.state_names)

    def label(self, i: int) -> str:
        """Axis label of coordinate `i`, with its unit."""
        unit = self.state_units[i] if i < len(self.state_units) else ""
        return f"{self.state_names[i]} [{unit}]" if unit else self.state_names[i]

    def sample_box(self, key: PRNGKeyArray, n: int) -> Float[Array, "n d"]:
        """`n` states uniform in the state box, shape (n, dim)."""
        low, high = jnp.asarray(self.box_low, jnp.float32), jnp.asarray(self.box_high, jnp.float32)
        return jax.random.uniform(key, (n, self.dim), jnp.float32, low, high)


@dataclass(frozen=True)
class SafeEnv(abc.ABC):
    """A pure, jittable safe system with known dynamics (gymnax style).

    Subclasses give `dynamics(s, a)` (deterministic; used by `step`, and by ground-truth checks only: learners
    treat the env as a black box) and `reward(s, a, s_next)`. A step that enters the unsafe set ends the episode
    (`terminated`); reaching the horizon truncates it. `info` holds `unsafe` and `cost` (1.0 on a violation).
    Observations are the physical state, so `observe(state) == state.s` and certificates take observations.
    """

    id: str
    spec: SafetySpec
    action_space: Discrete | Box
    observation_space: Box
    description: str = ""
    violation_reward: float | None = field(default=None)
    """If set, the reward of the transition that enters the unsafe set (CRABS tasks: -30)."""
    reference_gym_id: str | None = None
    """The gymnasium env with the same dynamics and observations, if any (for cross-checks)."""

    @abc.abstractmethod
    def dynamics(self, s: Float[Array, " d"], a: Shaped[Array, "*action"]) -> Float[Array, " d"]:
        """The next physical state from `s` under action `a`."""

    @abc.abstractmethod
    def reward(self, s: Float[Array, " d"], a: Shaped[Array, "*action"], s_next: Float[Array, " d"]) -> Float[Array, ""]:
        """The task reward of the transition (s, a, s_next)."""

    def reset(self, key: PRNGKeyArray) -> EnvState:
        return EnvState(self.spec.sample_initial(key).astype(jnp.float32), jnp.zeros((), jnp.int32))

    def step(
        self, key: PRNGKeyArray, state: EnvState, action: Shaped[Array, "*action"]
    ) -> tuple[EnvState, Float[Array, ""], Bool[Array, ""], dict[str, Any]]:
        """One step: `(next_state, reward, done, info)`; `info` has `unsafe`, `cost`, `terminated`, `truncated`."""
        del key  # deterministic systems; stochastic ones override step and call `_finish_step`
        return self._finish_step(state, action, self.dynamics(state.s, action))

    def _finish_step(self, state: EnvState, action: jax.Array, s_next: jax.Array) -> tuple[EnvState, jax.Array, jax.Array, dict]:
        """The rest of `step` once the next physical state is known: reward, violation (terminates), horizon."""
        s_next = s_next.astype(jnp.float32)
        unsafe = self.spec.is_unsafe(s_next)
        r = self.reward(state.s, action, s_next).astype(jnp.float32)
        if self.violation_reward is not None:
            r = jnp.where(unsafe, jnp.float32(self.violation_reward), r)
        t = state.t + 1
        truncated = jnp.logical_and(t >= self.spec.horizon, jnp.logical_not(unsafe))
        info = {"unsafe": unsafe, "cost": unsafe.astype(jnp.float32), "terminated": unsafe, "truncated": truncated}
        return EnvState(s_next, t), r, jnp.logical_or(unsafe, truncated), info

    def observe(self, state: EnvState) -> Float[Array, " d"]:
        return state.s

    def summary(self) -> dict[str, str]:
        """One row of `barrax envs`."""
        return {
            "id": self.id,
            "kind": "JAX",
            "state": f"{self.spec.dim}: " + ", ".join(self.spec.state_names),
            "actions": self.action_space.describe(),
            "horizon": str(self.spec.horizon),
            "dt": f"{self.spec.dt:g} s",
            "initial set": self.spec.initial_set,
            "unsafe set": self.spec.unsafe_set,
            "reward": self.description,
        }


class EulerMaruyamaStep:
    """Mixin for stochastic systems with a drift integrated by `dynamics`, a `diffusion(s)` matrix G (d, m) and a
    step length `dt`: `step` adds one Euler-Maruyama increment sqrt(dt) * G(s) @ xi, xi ~ N(0, I_m), to the
    deterministic step. Put it before `SafeEnv` in the bases."""

    if TYPE_CHECKING:  # what the mixin uses of the SafeEnv it is mixed into (declared for the type checker only)
        spec: SafetySpec
        dt: float

        def diffusion(self, s: jax.Array) -> jax.Array: ...

        def dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array: ...

        def _finish_step(
            self, state: EnvState, action: jax.Array, s_next: jax.Array
        ) -> tuple[EnvState, jax.Array, jax.Array, dict]: ...

    def step(self, key, state, action):
        xi = jax.random.normal(key, (self.noise_dim,), jnp.float32)
        return self.step_with_noise(state, action, xi)

    @property
    def noise_dim(self) -> int:
        """m, the dimension of the Wiener process (columns of `diffusion(s)`)."""
        return int(jax.eval_shape(self.diffusion, jnp.zeros((self.spec.dim,), jnp.float32)).shape[1])

    def step_with_noise(self, state, action, xi):
        """`step` with its standard-normal increment xi (shape (noise_dim,)) given instead of drawn from a key:
        s' = dynamics(s, a) + sqrt(dt) G(s) xi. `step(key, ...)` is `step_with_noise(..., normal(key, (m,)))`, so the
        same xi replays the same transition (common random numbers, e.g. to pair the system with a model)."""
        g = self.diffusion(state.s)
        s_next = self.dynamics(state.s, action) + jnp.sqrt(jnp.float32(self.dt)) * (g @ jnp.asarray(xi, jnp.float32))
        return self._finish_step(state, action, s_next)
