"""A `Box`-action system seen through a grid of its actions, for value-based methods (online SVF's DQN)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ._base import EnvState, SafeEnv
from ._spaces import Box, Discrete


@dataclass(frozen=True)
class Discretised(SafeEnv):
    """`base` with actions 0 .. n - 1 standing for the points of a grid of `per_dim` evenly spaced values per action
    dimension, bounds included (`grid()`; the first dimension varies slowest). Steps are `base`'s own (so a
    stochastic system stays stochastic); state, spec, observations and id are `base`'s."""

    base: SafeEnv | None = None
    per_dim: int = 5

    def grid(self) -> jax.Array:
        """The box action of every discrete action, shape (n, *base action shape)."""
        assert self.base is not None and isinstance(self.base.action_space, Box)
        low, high = np.asarray(self.base.action_space.low, np.float32), np.asarray(self.base.action_space.high, np.float32)
        axes = [np.linspace(lo, hi, self.per_dim, dtype=np.float32) for lo, hi in zip(low.ravel(), high.ravel())]
        points = np.asarray(list(itertools.product(*axes)), np.float32)
        return jnp.asarray(points.reshape((-1, *low.shape)))

    def box_action(self, a: jax.Array) -> jax.Array:
        """The box action of discrete action `a`."""
        return self.grid()[jnp.asarray(a, jnp.int32)]

    def dynamics(self, s, a):
        assert self.base is not None
        return self.base.dynamics(s, self.box_action(a))

    def reward(self, s, a, s_next):
        assert self.base is not None
        return self.base.reward(s, self.box_action(a), s_next)

    def step(self, key, state: EnvState, action):
        assert self.base is not None
        return self.base.step(key, state, self.box_action(action))

    def observe(self, state: EnvState):
        assert self.base is not None
        return self.base.observe(state)


def discretised(env: SafeEnv, per_dim: int) -> Discretised:
    """`env` with the discrete actions of a grid of `per_dim` values per dimension of its action box (`Discretised`).

    Raises:
        BarraxError: `env`'s actions are not a `Box`, or `per_dim` is not an integer >= 2 (the bounds), or the grid
            would exceed 4096 actions."""
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"only a Box action space is discretised; {env.id} has {env.action_space.describe()}")
    if isinstance(per_dim, bool) or not isinstance(per_dim, int) or per_dim < 2:
        raise BarraxError(f"bad box_actions {per_dim!r}; allowed: an integer >= 2 (values per action dimension)")
    n = per_dim ** int(np.prod(env.action_space.shape))
    if n > 4096:
        raise BarraxError(f"box_actions={per_dim} gives {n} actions on {env.id}'s {env.action_space.describe()}; at most 4096")
    return Discretised(
        id=env.id,
        spec=env.spec,
        action_space=Discrete(n),
        observation_space=env.observation_space,
        description=f"{env.description} ({per_dim} actions per dimension of {env.action_space.describe()})",
        violation_reward=env.violation_reward,
        base=env,
        per_dim=per_dim,
    )
