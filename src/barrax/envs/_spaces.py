"""Action and observation spaces for the functional JAX envs (sampling inside jit, conversion to gymnasium)."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np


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

    def describe(self) -> str:
        return "Box(" + ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(self.low, self.high)) + ")"
