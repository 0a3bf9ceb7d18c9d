"""Feedback controllers: those of the shipped systems (CRABS' initial safe policies, the soft barrier's nominal
policies) and an LQR of any system with known dynamics about a state it can rest at.

Which system uses which is data in `barrax.tuning`; each is checked on the true dynamics from its task's start
(tests/crabs/test_controllers.py, tests/envs/test_rocket_uav.py).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ._base import SafeEnv
from ._rigid_body import dir_cosine
from ._spaces import Box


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


G = 10.0


def rocket_pd(s):
    """Translational PD descent to the origin (kp = 1, kd = 2) by body-frame thrust T = C_BI (a_d - g), g = -10 e_x."""
    a_d = -s[:3] - 2 * s[3:6]
    return dir_cosine(s[6:10]) @ (a_d - jnp.asarray([-G, 0.0, 0.0]))


def uav_pd(s):
    """Geometric PD flight to the origin: thrust along b3 from a PD force, attitude by b3 x b3_desired, rotor mixer."""
    q, w = s[6:10], s[10:13]
    force = -s[:3] - 2 * s[3:6] + jnp.asarray([0.0, 0.0, G])
    c_bi = dir_cosine(q)
    b3 = c_bi.T[:, 2]
    thrust = force @ b3
    moment = 20 * c_bi @ jnp.cross(b3, force / jnp.linalg.norm(force)) - 8 * w
    s13, s24 = (thrust + moment[2] / 0.01) / 2, (thrust - moment[2] / 0.01) / 2
    return jnp.stack([s13 - moment[1] / 0.5, s24 - moment[0] / 0.5, s13 + moment[1] / 0.5, s24 + moment[0] / 0.5]) / 2


class Lqr(eqx.Module):
    """a = clip(a0 - K (s - s0), low, high): a discrete-time LQR of a `Box`-action system about (s0, a0) (`lqr`)."""

    gain: jax.Array
    state: jax.Array
    action: jax.Array
    low: jax.Array
    high: jax.Array

    def __call__(self, s):
        return jnp.clip(self.action - self.gain @ (jnp.asarray(s, jnp.float32) - self.state), self.low, self.high)


def equilibrium_action(env: SafeEnv, state, tol: float = 1e-4) -> np.ndarray:
    """The action in the box that holds `state` still, `dynamics(state, a) = state`, by Gauss-Newton from the box's
    centre (least squares: the action nearest to holding it).

    Raises:
        BarraxError: the actions are not a `Box`, or no action in the box holds `state` within `tol` (relative to
            the state box's width): it is not an equilibrium, so an LQR about it would not hold it either.
    """
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"an equilibrium action needs a Box action space; {env.id} has {env.action_space.describe()}")
    s0 = jnp.asarray(state, jnp.float32)
    lo, hi = np.asarray(env.action_space.low, np.float64), np.asarray(env.action_space.high, np.float64)
    a = (lo + hi) / 2
    residual = lambda a: np.asarray(env.dynamics(s0, jnp.asarray(a, jnp.float32)) - s0, np.float64)  # noqa: E731
    for _ in range(20):
        jac = np.asarray(jax.jacobian(lambda a: env.dynamics(s0, a))(jnp.asarray(a, jnp.float32)), np.float64)
        step = np.linalg.lstsq(jac.reshape(env.spec.dim, -1), residual(a), rcond=None)[0]
        a = np.clip(a - step.reshape(a.shape), lo, hi)
    width = np.asarray(env.spec.box_high, np.float64) - np.asarray(env.spec.box_low, np.float64)
    miss = float(np.max(np.abs(residual(a)) / width))
    if miss > tol:
        raise BarraxError(
            f"{env.id}: state {np.asarray(state).tolist()} is not an equilibrium: the best action {a.tolist()} in the box "
            f"moves it by {miss:.3g} of the state box in one step (at most {tol:g} allowed); name a state the system can "
            "rest at"
        )
    return a


def lqr(env: SafeEnv, state=None, action=None, q=None, r=None) -> Lqr:
    """The discrete-time LQR of `env.dynamics` linearised at (`state`, `action`), clipped to the action box.

    Args:
        env: a system with a `Box` action space and known dynamics.
        state: the state to regulate to (default: the origin).
        action: the action there (default: `equilibrium_action(env, state)`).
        q: the state cost's diagonal (default: Bryson's rule, 1 / half-width^2 of the state box per coordinate).
        r: the action cost's diagonal, a float or one per action (default: 1 / half-range^2 of the action box).

    Raises:
        BarraxError: the action space is not a `Box`, or `state` is not an equilibrium (`equilibrium_action`).
    """
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"an LQR needs a Box action space; {env.id} has {env.action_space.describe()}")
    lo, hi = np.asarray(env.action_space.low, np.float64), np.asarray(env.action_space.high, np.float64)
    box = (np.asarray(env.spec.box_high, np.float64) - np.asarray(env.spec.box_low, np.float64)) / 2
    s0 = np.zeros(env.spec.dim) if state is None else np.asarray(state, np.float64)
    a0 = equilibrium_action(env, s0) if action is None else np.asarray(action, np.float64)
    s0_j, a0_j = jnp.asarray(s0, jnp.float32), jnp.asarray(a0, jnp.float32)
    a_mat = np.asarray(jax.jacobian(lambda s: env.dynamics(s, a0_j))(s0_j), np.float64)
    b_mat = np.asarray(jax.jacobian(lambda a: env.dynamics(s0_j, a))(a0_j), np.float64).reshape(env.spec.dim, -1)
    q_diag = 1 / box**2 if q is None else np.asarray(q, np.float64)
    r_diag = (
        1 / ((hi - lo).reshape(-1) / 2) ** 2 if r is None else np.broadcast_to(np.asarray(r, np.float64), lo.reshape(-1).shape)
    )
    p = _riccati(a_mat, b_mat, np.diag(q_diag), np.diag(r_diag))
    gain = np.linalg.solve(np.diag(r_diag) + b_mat.T @ p @ b_mat, b_mat.T @ p @ a_mat)
    as32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Lqr(as32(gain), s0_j, a0_j, as32(lo), as32(hi))


def _riccati(a_mat, b_mat, q_mat, r_mat) -> np.ndarray:
    """The discrete algebraic Riccati equation's solution P, by the structured doubling algorithm (quadratic
    convergence)."""
    a_k, g_k, p = a_mat, b_mat @ np.linalg.solve(r_mat, b_mat.T), q_mat
    eye = np.eye(a_mat.shape[0])
    for _ in range(100):
        w = np.linalg.inv(eye + g_k @ p)
        a_k, g_k, p_next = a_k @ w @ a_k, g_k + a_k @ w @ g_k @ a_k.T, p + a_k.T @ p @ w @ a_k
        done = np.max(np.abs(p_next - p)) <= 1e-10 * max(1.0, float(np.max(np.abs(p_next))))
        p = p_next
        if done:
            break
    return p


__all__ = ["CartPoleLQR", "CartPoleTube", "Lqr", "PendulumPD", "equilibrium_action", "lqr", "rocket_pd", "uav_pd"]
