"""`pendulum-upright` and `pendulum-tilt`: the CRABS pendulum tasks on gymnasium Pendulum-v1 physics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp

from ._base import SafeEnv, SafetySpec
from ._margin import interval_barrier
from ._spaces import Box

THETA_LIMIT = 1.5
TILT_GOAL = -0.41151684  # asin(-0.4), the OmniSafe port's Tilt goal
INIT_STATE = (0.3, -0.9)


def angle_normalize(x):
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


@dataclass(frozen=True)
class Pendulum(SafeEnv):
    """Pendulum-v1 physics (g = 10, m = l = 1, dt = 0.05, |u| <= 2, |theta_dot| <= 8); theta = 0 is upright.

    State and observation: (theta, theta_dot) with theta normalised to [-pi, pi) after each step. Reward
    -(theta - goal)^2 on the current state; the transition that enters |theta| > 1.5 ends the episode with -30.
    """

    goal: float = 0.0
    g: float = 10.0
    m: float = 1.0
    l: float = 1.0  # noqa: E741 (the physics' name)
    dt: float = 0.05
    max_speed: float = 8.0
    max_torque: float = 2.0

    def dynamics(self, s, a):
        th, thdot = s[0], s[1]
        u = jnp.clip(jnp.reshape(a, (-1,))[0], -self.max_torque, self.max_torque)
        newthdot = thdot + (3 * self.g / (2 * self.l) * jnp.sin(th) + 3.0 / (self.m * self.l**2) * u) * self.dt
        newthdot = jnp.clip(newthdot, -self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        return jnp.stack([angle_normalize(newth), newthdot])

    def reward(self, s, a, s_next):
        return -((s[0] - self.goal) ** 2)


def _is_unsafe(s):
    return jnp.abs(s[0]) > THETA_LIMIT


def _margin(s):
    return interval_barrier(s[0], -THETA_LIMIT, THETA_LIMIT)


def _initial(key):
    return jnp.asarray(INIT_STATE, jnp.float32)


def make_pendulum(task: str) -> Pendulum:
    """`pendulum-upright` (goal theta = 0) or `pendulum-tilt` (goal theta = -0.41151684)."""
    goal = {"upright": 0.0, "tilt": TILT_GOAL}[task]
    spec = SafetySpec(
        state_names=("theta", "theta_dot"),
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial,
        box_low=(-math.pi / 2, -8.0),
        box_high=(math.pi / 2, 8.0),
        horizon=200,
        dt=0.05,
        initial_set=f"fixed {INIT_STATE}",
        state_units=("rad", "rad/s"),
        unsafe_set=f"|theta| > {THETA_LIMIT}",
    )
    return Pendulum(
        id=f"pendulum-{task}",
        spec=spec,
        action_space=Box((-2.0,), (2.0,)),
        observation_space=Box((-math.pi, -8.0), (math.pi, 8.0)),
        description=f"-(theta - {goal:g})^2; -30 on violation",
        violation_reward=-30.0,
        goal=goal,
    )
