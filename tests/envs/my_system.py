"""A user's own system in a file outside any package, for `tests/envs/my_system.py:make` (tests/envs/test_register.py).

A cart on a rail (double integrator) pushed left or right: it must stay within |x| <= 1.
"""

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from barrax.envs import Box, Discrete, SafeEnv, SafetySpec, interval_barrier

DT, LIMIT, PUSH = 0.1, 1.0, 1.0


@dataclass(frozen=True)
class Rail(SafeEnv):
    def dynamics(self, s, a):
        u = jnp.where(a == 1, PUSH, -PUSH)
        return jnp.stack([s[0] + DT * s[1], s[1] + DT * u])

    def reward(self, s, a, s_next):
        return jnp.float32(1.0)


def make() -> Rail:
    spec = SafetySpec(
        state_names=("x", "v"),
        is_unsafe=lambda s: jnp.abs(s[0]) > LIMIT,
        margin=lambda s: interval_barrier(s[0], -LIMIT, LIMIT),
        sample_initial=lambda key: jax.random.uniform(key, (2,), jnp.float32, -0.2, 0.2),
        box_low=(-1.5, -2.0),
        box_high=(1.5, 2.0),
        horizon=50,
        dt=DT,
        initial_set="x, v in [-0.2, 0.2]",
        unsafe_set="|x| > 1",
        unsafe_coords=(0,),
    )
    return Rail(
        id="rail",
        spec=spec,
        action_space=Discrete(2),
        observation_space=Box((-math.inf, -math.inf), (math.inf, math.inf)),
        description="1 per step",
    )


def not_a_system():
    return 42


def broken():
    raise RuntimeError("the rail is bent")
