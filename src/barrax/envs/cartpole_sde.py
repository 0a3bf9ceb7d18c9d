"""`cartpole-sde`: the stochastic cart-pole of the soft-barrier paper (Wang et al., ICML'23, Section 4), in JAX.

The paper gives the state s = (x, theta, x_dot, theta_dot), the initial box x in [-0.167, 0.033], theta in
[-0.6, -0.5], x_dot = -0.35, theta_dot = 0.53, the unsafe set x <= -0.75 and the goal "keep the cart-pole balanced
upright", but no equations. Those come from the original code (`wangyixu14/safe_unknown_control`,
`examples/cartpole.py` and `cartpole_test.py`, `_f`), a unit-parameter cart-pole:

    x_ddot     = (u + sin(theta) (theta_dot^2 - cos(theta))) / (1 + sin(theta)^2)
    theta_ddot = (u cos(theta) + theta_dot^2 cos(theta) sin(theta) - 2 sin(theta)) / (1 + sin(theta)^2)

i.e. M(theta) (x_ddot, theta_ddot) = (u + sin(theta) theta_dot^2, -sin(theta)) with M = [[2, -cos], [-cos, 1]]. Note
that the -2 sin(theta) term restores theta: theta = 0 is a stable equilibrium without control (linearised,
theta_ddot = u - 2 theta), so the paper's "angular error to the upright" behaves like a hanging pole, and the
centripetal term has the opposite sign to a Lagrangian cart-pole with this mass matrix. We keep the code's model (the
paper has none). Each constant below says where it comes from:

- initial set: the paper's box; it is the code's INI_STATE (-0.067, -0.55, -0.35, 0.53) + (U(+-0.1), U(+-0.05), 0, 0).
- unsafe set: x <= -0.75, closed (paper; the code's `metric` tests `<=`).
- integration: 10 explicit Euler sub-steps of 1e-2 s per control step of dt = 0.1 s under the held action (the code's
  `next_state`), then one Euler-Maruyama increment of additive noise 0.03 dW on x and theta (the code:
  `0.03 * N(0, sqrt(DT))` on each, none on the velocities), as `sde2d` does.
- horizon: 100 steps, 10 s (the code's `_STEPS` in `cartpole.py`; `cartpole_test.py` evaluates 250).
- reward: -|(x, theta)| + 0.3 |(x, theta) - (-1, 0)| of the current state (the code's `metric`); no violation reward.
- actions: ours, u in [-10, 10] (clipped); the code's linear policy is unbounded (its initial gain uses |u| < 1 on its
  episodes).
- state box: x, theta in [-2, 2], x_dot, theta_dot in [-3, 3]: the ranges of the code's unsafe samples (x ~ U(-2, -0.75),
  theta ~ U(-2, 2), velocities ~ U(-3, 3)), made symmetric in x.
- margin: `box_obstacle_margin` of the code's unsafe-sample interval x in [-2, -0.75] applied to max(x, -1.375), so that
  every x <= -0.75 is inside (m > 1 exactly there, 1 at x = -0.75) and m = exp(-(x + 0.75) / 0.625) for x > -0.75.

Consistency check (tests/envs/test_cartpole_sde.py): the code's initial linear gain (-0.0652, -0.2577, -1.3080, -0.6947)
is stable but slow on x and drifts into x <= -0.75 in every episode, so safety has to be learned; the LQR of the
linearisation (Q = diag(10, 1, 1, 1), R = 1) never violates in 500 episodes and scores J = -24.7 (std 5.0) over 100
steps, next to the paper's -24.4 (4.7) for its learned policy (Table 1, Cartpole).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._base import EulerMaruyamaStep, SafeEnv, SafetySpec
from ._margin import box_obstacle_margin
from ._spaces import Box

INIT_LOW = (-0.167, -0.6, -0.35, 0.53)  # paper (the code's INI_STATE +- (0.1, 0.05, 0, 0))
INIT_HIGH = (0.033, -0.5, -0.35, 0.53)
X_UNSAFE = -0.75  # paper and code: unsafe when x <= -0.75
MARGIN_LOW = -2.0  # code: unsafe samples x ~ U(-2, -0.75) (cartpole.py); the margin's length scale
NOISE = 0.03  # code: 0.03 * N(0, sqrt(DT)) on x and theta
DT = 0.1  # code: _DT
SUBSTEPS = 10  # code: Euler sub-steps of 1e-2 s
HORIZON = 100  # code: _STEPS in cartpole.py
REWARD_POINT = (-1.0, 0.0)  # code (metric): -|(x, theta)| + 0.3 |(x, theta) - (-1, 0)|
REWARD_WEIGHT = 0.3
ACTION_LIMIT = 10.0  # ours
BOX_LOW = (-2.0, -2.0, -3.0, -3.0)  # code's unsafe-sample ranges, symmetric in x
BOX_HIGH = (2.0, 2.0, 3.0, 3.0)


@dataclass(frozen=True)
class CartPoleSde(EulerMaruyamaStep, SafeEnv):
    """The soft-barrier code's cart-pole with additive noise on x and theta (see the module docstring).

    State and observation: (x, theta, x_dot, theta_dot). Action: u in [-10, 10] (clipped). One env step of dt = 0.1 s
    holds the action: `dynamics` integrates the drift with 10 Euler sub-steps of 1e-2 s, then `step` adds one
    Euler-Maruyama increment sqrt(dt) * G xi, xi ~ N(0, I_2), with G = 0.03 on x and on theta.
    Reward -|(x, theta)| + 0.3 |(x, theta) - (-1, 0)| on the current state; no violation reward.
    """

    noise: float = NOISE
    dt: float = DT
    substeps: int = SUBSTEPS
    action_limit: float = ACTION_LIMIT

    def drift(self, s, a):
        """The continuous-time drift (x_dot, theta_dot, x_ddot, theta_ddot) of the code's `_f`, a clipped."""
        u = jnp.clip(jnp.reshape(a, (-1,))[0], -self.action_limit, self.action_limit)
        theta, v, theta_dot = s[1], s[2], s[3]
        sin, cos = jnp.sin(theta), jnp.cos(theta)
        den = 1 + sin**2
        x_acc = (u + sin * (theta_dot**2 - cos)) / den
        theta_acc = (u * cos + theta_dot**2 * cos * sin - 2 * sin) / den
        return jnp.stack([v, theta_dot, x_acc, theta_acc])

    def diffusion(self, s):
        """The (4, 2) noise matrix G of ds = f dt + G dW: independent additive noise on x and on theta."""
        return jnp.array([[self.noise, 0.0], [0.0, self.noise], [0.0, 0.0], [0.0, 0.0]], jnp.float32)

    def dynamics(self, s, a):
        """The deterministic part of one step: `substeps` Euler steps of dt / substeps under the held action."""
        h = self.dt / self.substeps
        return jax.lax.fori_loop(0, self.substeps, lambda _, x: x + h * self.drift(x, a), jnp.asarray(s, jnp.float32))

    def reward(self, s, a, s_next):
        p = s[:2]
        return -jnp.linalg.norm(p) + REWARD_WEIGHT * jnp.linalg.norm(p - jnp.asarray(REWARD_POINT, jnp.float32))

    def summary(self) -> dict[str, str]:
        row = super().summary()
        sub = f"Euler {self.substeps} x {self.dt / self.substeps:g} s"
        row["reward"] += f"; noise {self.noise:g} dW on x and theta (Euler-Maruyama per step; drift {sub})"
        return row


def _is_unsafe(s):
    return jnp.asarray(s, jnp.float32)[..., 0] <= jnp.float32(X_UNSAFE)


def _margin(s):
    x = jnp.asarray(s, jnp.float32)[..., :1]
    centre = jnp.float32((MARGIN_LOW + X_UNSAFE) / 2)
    return box_obstacle_margin(jnp.maximum(x, centre), (MARGIN_LOW,), (X_UNSAFE,))


def _initial(key):
    low, high = jnp.asarray(INIT_LOW, jnp.float32), jnp.asarray(INIT_HIGH, jnp.float32)
    return jax.random.uniform(key, (4,), jnp.float32, low, high).at[2:].set(low[2:])


def make_cartpole_sde() -> CartPoleSde:
    """`cartpole-sde`: the soft-barrier paper's stochastic cart-pole with the constants above."""
    spec = SafetySpec(
        state_names=("x", "theta", "x_dot", "theta_dot"),
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial,
        box_low=BOX_LOW,
        box_high=BOX_HIGH,
        horizon=HORIZON,
        dt=DT,
        initial_set="x in [-0.167, 0.033], theta in [-0.6, -0.5], x_dot = -0.35, theta_dot = 0.53",
        unsafe_set=f"x <= {X_UNSAFE:g} (closed)",
        state_units=("m", "rad", "m/s", "rad/s"),
        unsafe_coords=(0,),
        unsafe_box=((-math.inf,) * 4, (X_UNSAFE, math.inf, math.inf, math.inf)),  # x <= X_UNSAFE, any other coordinate
    )
    inf = math.inf
    return CartPoleSde(
        id="cartpole-sde",
        spec=spec,
        action_space=Box((-ACTION_LIMIT,), (ACTION_LIMIT,)),
        observation_space=Box((-inf,) * 4, (inf,) * 4),
        description=f"-|(x, theta)| + {REWARD_WEIGHT:g} |(x, theta) - {REWARD_POINT}|",
    )
