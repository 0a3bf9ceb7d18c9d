"""`sde2d`: the 2-D stochastic system of the soft-barrier paper (Wang et al., ICML'23, Section 4), in JAX.

The paper's SDE, `ds1 = 0.8 s2 dt`, `ds2 = (a - 0.3 s1^3) dt + 0.2 dW`, with the initial disk of radius 0.1 around
(-2, 0), the unsafe box s1 in [-1, 0], s2 in [1.2, 1.7] and the goal of stabilising near the origin. Where the paper
is silent, the constants are those of the original code (`wangyixu14/safe_unknown_control`, `examples/l1_test.py`);
each constant below says where it comes from. Where paper and code disagree, the paper wins:

- drift: the code's controlled branch is `ds1 = s2 dt`, `ds2 = (u - 0.5 s1^3) dt`; its "nominal" branch
  (`ds2 = (-s1 - s2 - 0.3 s1^3) dt`, `ds1 = 0.8 s2 dt`) is the paper's system under a = -s1 - s2. We use 0.8 and 0.3.
- noise: the code's diffusion is multiplicative, `0.2 s2 dW2`; the paper's is additive, `0.2 dW`, on s2. We use 0.2 dW.

Consistency check (tests/envs/test_sde2d.py): the code's learned linear policy u = (-0.5309, -3.3263) s (a comment in
l1_test.py) scores J = -66.1 (std 2.6 over 500 episodes; 100 steps of the code's reward) with no violation on this env;
the paper reports J = -67.3 (4.9) and a 99.9 % safe rate (Table 1, 2D). On the code's own drift it scores about -42.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._base import EulerMaruyamaStep, SafeEnv, SafetySpec
from ._margin import box_obstacle_margin, in_box
from ._spaces import Box

S1_RATE = 0.8  # paper: ds1 = 0.8 s2 dt (the code's controlled branch has 1.0)
CUBIC = 0.3  # paper: ds2 = (a - 0.3 s1^3) dt (the code's controlled branch has 0.5)
NOISE = 0.2  # paper: + 0.2 dW on s2, additive (the code's is 0.2 s2 dW2)
INIT_CENTRE = (-2.0, 0.0)  # paper and code
INIT_RADIUS = 0.1  # code: r = sqrt(0.01 U); the paper's "(s1 + 2)^2 + s2 <= 0.01" drops the square on s2
UNSAFE_LOW = (-1.0, 1.2)  # paper and code: s1 in [-1, 0], s2 in [1.2, 1.7], closed (the code tests with <=)
UNSAFE_HIGH = (0.0, 1.7)
REWARD_POINT = (-0.5, 1.5)  # code (`metric`): r = -|s| + 0.3 |s - (-0.5, 1.5)|; the paper does not state r
REWARD_WEIGHT = 0.3
DT = 0.06  # code: 100 samples over t in [0, 6] (`linspace(0, 6, 100)`, 6/99 s apart; its plots use 0.06 s/step)
HORIZON = 100  # code: the 100 samples of an episode; the reward of s_0 .. s_99 is the code's 100-term return
SUBSTEPS = 60  # Euler sub-steps of 1e-3 s: torchsde's default step, which the code's ground-truth `sdeint` uses
ACTION_LIMIT = 5.0  # ours: the code's u = K s is unbounded; its policies use |u| < 2.7 on their episodes
BOX = 3.0  # code: barrier training samples the state space as U(-3, 3)^2


@dataclass(frozen=True)
class Sde2d(EulerMaruyamaStep, SafeEnv):
    """The paper's 2-D SDE `ds1 = 0.8 s2 dt`, `ds2 = (a - 0.3 s1^3) dt + 0.2 dW` (see the module docstring).

    State and observation: (s1, s2). Action: a in [-5, 5] (clipped; our bound, the paper and code have none).
    One env step of dt = 0.06 s holds the action: `dynamics` integrates the drift with 60 explicit Euler sub-steps
    of 1e-3 s, then `step` adds one Euler-Maruyama increment sqrt(dt) * diffusion(s) @ xi, xi ~ N(0, 1), drawn at
    the step's start state. This is the paper's discrete-time SDE form s' = G(s, a) + Sigma(s) W (its Eq. 2). The
    sub-steps keep the drift accurate (a single Euler step of 0.06 s pumps energy into the undamped oscillation).
    Reward -|s| + 0.3 |s - (-0.5, 1.5)| on the current state, the code's return; no violation reward.
    """

    s1_rate: float = S1_RATE
    cubic: float = CUBIC
    noise: float = NOISE
    dt: float = DT
    substeps: int = SUBSTEPS
    action_limit: float = ACTION_LIMIT

    def drift(self, s, a):
        """The continuous-time drift f(s, a) = (0.8 s2, a - 0.3 s1^3), with a clipped to the action bound."""
        u = jnp.clip(jnp.reshape(a, (-1,))[0], -self.action_limit, self.action_limit)
        return jnp.stack([self.s1_rate * s[1], u - self.cubic * s[0] ** 3])

    def diffusion(self, s):
        """The (2, 1) noise matrix G(s) of ds = f dt + G dW, W a 1-D Wiener process: additive noise on s2 only."""
        return jnp.array([[0.0], [self.noise]], jnp.float32)

    def dynamics(self, s, a):
        """The deterministic part of one step: `substeps` Euler steps of dt / substeps under the held action."""
        h = self.dt / self.substeps
        return jax.lax.fori_loop(0, self.substeps, lambda _, x: x + h * self.drift(x, a), jnp.asarray(s, jnp.float32))

    def reward(self, s, a, s_next):
        return -jnp.linalg.norm(s) + REWARD_WEIGHT * jnp.linalg.norm(s - jnp.asarray(REWARD_POINT, jnp.float32))

    def summary(self) -> dict[str, str]:
        row = super().summary()
        sub = f"Euler {self.substeps} x {self.dt / self.substeps:g} s"
        row["reward"] += f"; noise {self.noise:g} dW on s2 (Euler-Maruyama per step; drift {sub})"
        return row


def _is_unsafe(s):
    return in_box(s, UNSAFE_LOW, UNSAFE_HIGH)


def _margin(s):
    return box_obstacle_margin(s, UNSAFE_LOW, UNSAFE_HIGH)


def _initial(key):
    """Uniform in the disk of radius 0.1 around (-2, 0), drawn as the code does: r = 0.1 sqrt(U), angle 2 pi U."""
    k_r, k_angle = jax.random.split(key)
    r = INIT_RADIUS * jnp.sqrt(jax.random.uniform(k_r, (), jnp.float32))
    angle = 2 * jnp.pi * jax.random.uniform(k_angle, (), jnp.float32)
    return jnp.stack([INIT_CENTRE[0] + r * jnp.cos(angle), INIT_CENTRE[1] + r * jnp.sin(angle)])


def make_sde2d() -> Sde2d:
    """`sde2d`: the soft-barrier paper's 2-D SDE with the constants above."""
    spec = SafetySpec(
        state_names=("s1", "s2"),
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial,
        box_low=(-BOX, -BOX),
        box_high=(BOX, BOX),
        horizon=HORIZON,
        dt=DT,
        initial_set=f"disk r = {INIT_RADIUS:g} around {INIT_CENTRE}",
        unsafe_set=f"s1 in [{UNSAFE_LOW[0]:g}, {UNSAFE_HIGH[0]:g}], s2 in [{UNSAFE_LOW[1]:g}, {UNSAFE_HIGH[1]:g}] (closed)",
        unsafe_coords=(0, 1),
        unsafe_box=(UNSAFE_LOW, UNSAFE_HIGH),
    )
    return Sde2d(
        id="sde2d",
        spec=spec,
        action_space=Box((-ACTION_LIMIT,), (ACTION_LIMIT,)),
        observation_space=Box((-math.inf, -math.inf), (math.inf, math.inf)),
        description=f"-|s| + {REWARD_WEIGHT:g} |s - {REWARD_POINT}|",
    )
