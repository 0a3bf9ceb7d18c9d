"""The zero-one safety reward with early termination (SVF Theorem IV.1)."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..envs import SafeEnv


@dataclass(frozen=True)
class ZeroOneReward(SafeEnv):
    """`base` with reward 1 on every transition except the one that enters the unsafe set, which gets 0.

    Episodes still end on a violation, so the optimal value is 1/(1 - gamma) on viable states, (1 - gamma^k)/(1 - gamma)
    on states that must fail in k steps, and 0 on unsafe states.
    """

    base: SafeEnv | None = None

    def dynamics(self, s, a):
        assert self.base is not None  # `zero_one` sets it
        return self.base.dynamics(s, a)

    def reward(self, s, a, s_next):
        return 1.0 - self.spec.is_unsafe(s_next).astype(jnp.float32)

    def reset(self, key):
        assert self.base is not None
        return self.base.reset(key)

    def step(self, key, state, action):
        assert self.base is not None
        nxt, _, done, info = self.base.step(key, state, action)
        return nxt, 1.0 - info["unsafe"].astype(jnp.float32), done, info


def zero_one(env: SafeEnv) -> ZeroOneReward:
    """`env` relabelled with the zero-one safety reward."""
    return ZeroOneReward(
        id=f"{env.id}+zero-one",
        spec=env.spec,
        action_space=env.action_space,
        observation_space=env.observation_space,
        description="zero-one safety reward",
        base=env,
    )
