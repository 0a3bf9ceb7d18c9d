"""`cartpole-balance`: gymnasium CartPole-v1 physics with discrete actions, as a functional JAX env."""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._base import SafeEnv, SafetySpec
from ._margin import interval_barrier
from ._spaces import Box, Discrete

X_LIMIT = 2.4
THETA_LIMIT = 12 * 2 * math.pi / 360  # 12 degrees, gymnasium's theta_threshold_radians


@dataclass(frozen=True)
class CartPole(SafeEnv):
    """Cart-pole with gymnasium CartPole-v1 constants and explicit Euler integration.

    State and observation: (x, x_dot, theta, theta_dot). Actions: 0 pushes left, 1 pushes right (10 N).
    Reward 1 per step, as gymnasium. Unsafe when |x| > 2.4 or |theta| > 12 deg (gymnasium's termination).
    """

    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5
    force_mag: float = 10.0
    tau: float = 0.02

    def dynamics(self, s, a):
        x, x_dot, theta, theta_dot = s[0], s[1], s[2], s[3]
        total_mass = self.masspole + self.masscart
        polemass_length = self.masspole * self.length
        force = jnp.where(a == 1, self.force_mag, -self.force_mag)
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        thetaacc = (self.gravity * sin - cos * temp) / (self.length * (4.0 / 3.0 - self.masspole * cos**2 / total_mass))
        xacc = temp - polemass_length * thetaacc * cos / total_mass
        return jnp.stack(
            [x + self.tau * x_dot, x_dot + self.tau * xacc, theta + self.tau * theta_dot, theta_dot + self.tau * thetaacc]
        )

    def reward(self, s, a, s_next):
        return jnp.ones((), jnp.float32)


def _is_unsafe(s):
    return jnp.logical_or(jnp.abs(s[0]) > X_LIMIT, jnp.abs(s[2]) > THETA_LIMIT)


def _margin(s):
    return jnp.maximum(interval_barrier(s[0], -X_LIMIT, X_LIMIT), interval_barrier(s[2], -THETA_LIMIT, THETA_LIMIT))


def _initial(diverse: bool):
    def sample(key):
        k1, k2 = jax.random.split(key)
        s = jax.random.uniform(k1, (4,), jnp.float32, -0.05, 0.05)
        if diverse:
            s = s.at[0].set(jax.random.uniform(k2, (), jnp.float32, -2.0, 2.0))
        return s

    return sample


def make_cartpole_balance(diverse: bool = False) -> CartPole:
    """`cartpole-balance` (gymnasium's initial states) or `cartpole-balance-diverse` (x0 ~ U(-2, 2))."""
    initial = "U(-0.05, 0.05)^4" + (", then x ~ U(-2, 2)" if diverse else "")
    spec = SafetySpec(
        state_names=("x", "x_dot", "theta", "theta_dot"),
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial(diverse),
        # The box of the original code's supervised-loss sampler.
        box_low=(-4.8, -4.0, -0.4, -3.0),
        box_high=(4.8, 4.0, 0.4, 3.0),
        horizon=500,
        dt=0.02,
        initial_set=initial,
        state_units=("m", "m/s", "rad", "rad/s"),
        unsafe_set="|x| > 2.4 or |theta| > 12 deg",
    )
    inf = float("inf")
    return CartPole(
        id="cartpole-balance-diverse" if diverse else "cartpole-balance",
        spec=spec,
        action_space=Discrete(2),
        observation_space=Box((-2 * X_LIMIT, -inf, -2 * THETA_LIMIT, -inf), (2 * X_LIMIT, inf, 2 * THETA_LIMIT, inf)),
        description="1 per step (CartPole-v1)",
        reference_gym_id="CartPole-v1",
    )
