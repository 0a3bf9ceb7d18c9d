"""A user's own system: a 1-D double integrator that must stay within |x| <= X_MAX (`examples/double_integrator.py:make`,
and with a continuous action, `examples/double_integrator.py:make_continuous`).

State s = (x, v), position [m] and velocity [m/s]. Actions 0, 1, 2 are the accelerations u = -A, 0, +A (`make`), or
u in [-A, A] (`make_continuous`), integrated by explicit Euler with step H:

    x' = x + H v,    v' = v + H u.

Unsafe: |x| > X_MAX. Initial set: x, v ~ U(-0.3, 0.3). Reward 1 per step; horizon 200 steps (10 s).

Viable set (the states from which some action sequence keeps |x| <= X_MAX forever), exactly, for these discrete-time
dynamics. For v > 0, brake (u = -A) until the velocity is no longer positive: that takes m = ceil(v / (H A)) steps and
the position peaks at

    p(x, v) = x + H m v - H^2 A m (m - 1) / 2.

Then s is viable iff |x| <= X_MAX and p(x, v) <= X_MAX; for v < 0 mirror it (p(-x, -v) <= X_MAX); v = 0 is viable.

- Necessary: after n steps x_n = x + n H v + H^2 sum_j (n - 1 - j) u_j grows with every past u_j, so braking
  minimises every future position at once; if braking crosses X_MAX, every action sequence does.
- Sufficient: once |v| < H A the velocity can be toggled between two values w_lo <= 0 < w_hi (w_hi - w_lo = H A) by
  one action each, and x moves by H w per step; "go up (w_hi) if that stays <= X_MAX, else down" keeps x within
  [X_MAX - 2 H^2 A, X_MAX] near the wall, so far from -X_MAX (H^2 A = 0.0025 m). Brake to the peak and hold like
  this; if m = 1 and the peak is within H^2 A of -X_MAX, hold from the start instead (v is already a w_hi).

With a continuous action the viable set is the same: braking is still what minimises every future position (so the
same test is necessary), and it is sufficient since once 0 < v <= H A one action u = -v / H stops the point exactly,
after which u = 0 holds it (the position update uses the old velocity, so the peak is p(x, v) again).

On the state box (|v| <= 2) braking peaks within m <= 40 steps, so over a 200-step episode the viable set is the same.
`viable(s)` implements it (numpy, float64, any leading batch shape).
"""

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from barrax.envs import Box, Discrete, SafeEnv, SafetySpec, interval_barrier

X_MAX, A, H = 1.0, 1.0, 0.05  # wall [m], acceleration [m/s^2], step [s]


@dataclass(frozen=True)
class DoubleIntegrator(SafeEnv):
    def dynamics(self, s, a):
        if isinstance(self.action_space, Discrete):
            u = A * (jnp.asarray(a, jnp.float32) - 1.0)  # action 0, 1, 2 -> -A, 0, +A
        else:
            u = jnp.clip(jnp.asarray(a, jnp.float32)[0], -A, A)
        return jnp.stack([s[0] + H * s[1], s[1] + H * u])

    def reward(self, s, a, s_next):
        return jnp.float32(1.0)


def _spec() -> SafetySpec:
    return SafetySpec(
        state_names=("x", "v"),
        state_units=("m", "m/s"),
        is_unsafe=lambda s: jnp.abs(s[0]) > X_MAX,
        margin=lambda s: interval_barrier(s[0], -X_MAX, X_MAX),  # > 1 exactly on unsafe states
        sample_initial=lambda key: jax.random.uniform(key, (2,), jnp.float32, -0.3, 0.3),
        box_low=(-1.5, -2.0),
        box_high=(1.5, 2.0),
        horizon=200,
        dt=H,
        initial_set="x, v ~ U(-0.3, 0.3)",
        unsafe_set=f"|x| > {X_MAX:g}",
        unsafe_coords=(0,),  # two half-planes, not a box: no unsafe_box
        unsafe_distance=lambda s: jnp.maximum(X_MAX - jnp.abs(s[0]), 0.0),
    )


def make() -> DoubleIntegrator:
    """Three accelerations, -A, 0 and +A."""
    unbounded = Box((-math.inf, -math.inf), (math.inf, math.inf))
    return DoubleIntegrator("double-integrator", _spec(), Discrete(3), unbounded, "1 per step")


def make_continuous() -> DoubleIntegrator:
    """Any acceleration in [-A, A]."""
    unbounded = Box((-math.inf, -math.inf), (math.inf, math.inf))
    return DoubleIntegrator("double-integrator-continuous", _spec(), Box((-A,), (A,)), unbounded, "1 per step")


def braking_peak(x, v):
    """p(x, v) of the docstring: the largest position reached by braking from (x, v) with v > 0."""
    m = np.ceil(v / (H * A))
    return x + H * m * v - H**2 * A * m * (m - 1) / 2


def viable(s) -> np.ndarray:
    """Whether each state (..., 2) is in the exact viable set of the docstring."""
    s = np.asarray(s, np.float64)
    x, v = s[..., 0], s[..., 1]
    xs, vs = np.where(v < 0, -x, x), np.abs(v)  # mirror v < 0 onto v > 0
    return (np.abs(x) <= X_MAX) & ((vs == 0) | (braking_peak(xs, vs) <= X_MAX))
