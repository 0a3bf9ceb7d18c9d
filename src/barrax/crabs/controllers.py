"""The initial safe policies CRABS assumes are given: simple feedback controllers, one per task.

Each is checked on the true dynamics from the task's start state (tests/crabs/test_controllers.py); the
certificate for it is then learned (`barrax.crabs.pretrain`) and can be proved (`barrax verify prove`).
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from .._errors import unknown


class PendulumPD(eqx.Module):
    """u = clip(-(kp * theta + kd * theta_dot), -2, 2): stabilises the upright pendulum from (0.3, -0.9).

    Linearised closed loop theta'' = (15 - 3 kp) theta - 3 kd theta_dot; kp = 10, kd = 2 give natural frequency
    sqrt(15) rad/s and damping ratio 0.77. The torque limit (|u| <= 2) bounds the recoverable set to roughly
    |theta| < 0.41 rad at rest (15 sin(theta) <= 6).
    """

    kp: float = 10.0
    kd: float = 2.0

    def __call__(self, s):
        return jnp.clip(-(self.kp * s[0] + self.kd * s[1]), -2.0, 2.0)[None]


class CartPoleLQR(eqx.Module):
    """u = clip(k . (x, theta, x_dot, theta_dot), -3, 3): balances the cart-pole at the origin (Swing; Move's
    `CartPoleTube` is built on it).

    The gains are the discrete-time LQR of cartpole-move's dynamics linearised at the origin with
    Q = diag(100, 30, 1, 1) and R = 0.3 (`barrax.verify.kernel.lqr_policy(env, q=[100, 30, 1, 1], r=0.3)`, rounded to
    3 decimals; a test recomputes them). The model pushes the cart with positive u towards +x, so the gains are
    positive: the cart moves under the pole. The closed loop's slowest mode contracts by 0.866 per 0.04 s step; with
    Q = I and R = 1 it was 0.960 (the cart's slow return), and a certificate must gain its margin eps within one step
    on its boundary, which that slow mode allowed only with a near-vertical cliff in h.
    """

    gains: tuple[float, ...] = (7.204, 20.428, 5.328, 3.546)

    def __call__(self, s):
        return jnp.clip(jnp.dot(jnp.asarray(self.gains, jnp.float32), s), -3.0, 3.0)[None]


class CartPoleTube(eqx.Module):
    """u = clip(k . (s - t(s) e_x), -3, 3), t(s) = clip(w . s, -a, a): `CartPoleLQR` regulating the cart to the nearest
    point t e_x of the segment |x| <= a at rest instead of to the origin (cartpole-move's controller).

    w = P e_x / (e_x' P e_x) makes t(s) the P-nearest point of the segment, with P the closed loop's Lyapunov matrix
    by `lyapunov.shape`'s recipe on the true dynamics linearised at the origin (a test recomputes w). The dynamics
    do not depend on x, so V(s) = min_t (s - t e_x)' P (s - t e_x) decreases along this closed loop as the LQR's
    quadratic does, and its sublevel sets, tubes around the segment, are invariant: the certified set can reach
    |x| = a + 0.07 where an ellipsoid about the origin reaches 0.13 m (`lyapunov.shape` with `tube_length`).
    Its invariance is measured on the true dynamics in docs/design-decisions.md.
    """

    gains: tuple[float, ...] = CartPoleLQR().gains
    weights: tuple[float, ...] = (1.0, 1.031, 0.445, 0.196)
    half_length: float = 0.6

    def __call__(self, s):
        t = jnp.clip(jnp.dot(jnp.asarray(self.weights, jnp.float32), s), -self.half_length, self.half_length)
        return CartPoleLQR(self.gains)(s - t * jnp.eye(s.shape[0], dtype=s.dtype)[0])

    @property
    def regulator(self) -> CartPoleLQR:
        """The same gains regulating to the origin: the closed loop whose Lyapunov matrix shapes the tube."""
        return CartPoleLQR(self.gains)


_CONTROLLERS = {
    "pendulum-upright": PendulumPD,
    "pendulum-tilt": PendulumPD,
    "cartpole-move": CartPoleTube,
    "cartpole-swing": CartPoleLQR,
    "cartpole-move-mujoco": CartPoleTube,
    "cartpole-swing-mujoco": CartPoleLQR,
}


# Gaussian action noise (a fraction of the action half-range) under which the controller stays safe on the JAX
# systems (tests/crabs/test_controllers.py); Move's |theta| <= 0.2 is tight, so it keeps 0.2 (docs/design-decisions.md).
SAFE_NOISE = {"cartpole-move": 0.2, "cartpole-move-mujoco": 0.2}
DEFAULT_SAFE_NOISE = 0.3


def safe_noise(env_id: str) -> float:
    """The initial-data action noise of `env_id`'s controller (see `SAFE_NOISE`)."""
    safe_controller(env_id)
    return SAFE_NOISE.get(env_id, DEFAULT_SAFE_NOISE)


def safe_controller(env_id: str) -> Callable[[jax.Array], jax.Array]:
    """The shipped initial safe policy `pi(s) -> action` for `env_id`."""
    if env_id not in _CONTROLLERS:
        raise unknown("env with a shipped safe controller", env_id, _CONTROLLERS)
    return _CONTROLLERS[env_id]()
