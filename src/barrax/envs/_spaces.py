"""Action and observation spaces for the functional JAX envs (sampling inside jit, conversion to gymnasium)."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError


@dataclass(frozen=True)
class Discrete:
    """Actions 0 .. n-1, as int32 scalars."""

    n: int

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.n, dtype=jnp.int32)

    def candidates(self, num: int = 0) -> jax.Array:
        """Every action (`num` is ignored): the set the value-based checks maximise over."""
        return jnp.arange(self.n, dtype=jnp.int32)

    def to_gym(self) -> gymnasium.spaces.Discrete:
        return gymnasium.spaces.Discrete(self.n)

    @property
    def shape(self) -> tuple[int, ...]:
        return ()

    def contains(self, action: jax.Array) -> jax.Array:
        """Whether `action` (a scalar of any dtype) is one of 0 .. n-1: finite, integral and in range; jittable.

        Raises `BarraxError` (at trace time) if `action` is not a scalar."""
        a = _checked(self, action)
        whole = jnp.isfinite(a) & (a == jnp.round(a)) if jnp.issubdtype(a.dtype, jnp.inexact) else True
        return whole & (a >= 0) & (a < self.n)

    def cast(self, action: jax.Array) -> jax.Array:
        """`action` as the int32 index the env executes (clamped into range: use it after `contains`)."""
        a = jnp.asarray(action)
        a = jnp.nan_to_num(a, nan=0.0) if jnp.issubdtype(a.dtype, jnp.inexact) else a
        return jnp.clip(a, 0, self.n - 1).astype(jnp.int32)

    def default(self) -> jax.Array:
        """The action a fail-closed filter returns when its fallback has none: 0 (a safe one only if 0 is)."""
        return jnp.int32(0)

    def describe(self) -> str:
        return f"Discrete({self.n})"


@dataclass(frozen=True)
class Box:
    """A float32 box; `low` and `high` are tuples so that the space is hashable (static under jit)."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.low),)

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.uniform(
            key, self.shape, jnp.float32, jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        )

    def candidates(self, num: int = 21) -> jax.Array:
        """A grid of `num` actions per dimension (1-D boxes) or the box's corners and centre (higher dims)."""
        low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
        if len(self.low) == 1:
            return jnp.asarray(np.linspace(low, high, num, dtype=np.float32))
        corners = np.array(np.meshgrid(*zip(low, high))).reshape(len(low), -1).T
        return jnp.asarray(np.vstack([corners, (low + high) / 2]).astype(np.float32))

    def to_gym(self) -> gymnasium.spaces.Box:
        return gymnasium.spaces.Box(np.asarray(self.low, np.float32), np.asarray(self.high, np.float32), dtype=np.float32)

    def contains(self, action: jax.Array) -> jax.Array:
        """Whether `action` is finite and inside the box (bounds included); jittable.

        Raises `BarraxError` (at trace time) if its shape is not the box's."""
        a = _checked(self, action).astype(jnp.float32)
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return jnp.all(jnp.isfinite(a) & (a >= low) & (a <= high))

    def cast(self, action: jax.Array) -> jax.Array:
        """`action` as float32, clipped into the box (NaN to the box's centre: use it after `contains`)."""
        a = jnp.asarray(action, jnp.float32)
        a = jnp.where(jnp.isnan(a), self.default(), a)
        return jnp.clip(a, jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32))

    def default(self) -> jax.Array:
        """The action a fail-closed filter returns when its fallback has none: the box's centre (e.g. zero torque)."""
        return (jnp.asarray(self.low, jnp.float32) + jnp.asarray(self.high, jnp.float32)) / 2

    def describe(self) -> str:
        return "Box(" + ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(self.low, self.high)) + ")"


def _checked(space: Discrete | Box, action) -> jax.Array:
    """`action` as an array of the space's shape; a `BarraxError` naming both shapes otherwise."""
    a = jnp.asarray(action)
    if a.shape != space.shape:
        raise BarraxError(f"an action of {space.describe()} has shape {space.shape}, got shape {a.shape}")
    return a
