"""The 13-D rigid body of Safe-PDP's `JinEnv` (Jin et al.), shared by `rocket` and `uav`, and their cylinder obstacle.

State s = (r_I (3), v_I (3), q (4), w_B (3)): position and velocity in the inertial frame, the unit quaternion
q = (q0, q1, q2, q3) (scalar first) of the body frame B with respect to the inertial frame I, and the angular
velocity w_B in the body frame (the soft-barrier paper says "with respect to the inertial frame"; the code, whose
Euler equation uses the body inertia, holds it in body coordinates, and so do we). The continuous-time drift is,
exactly as `JinEnv.Quadrotor.initDyn` and `JinEnv.Rocket.initDyn` code it (`wanxinjin/Safe-PDP`, `JinEnv/JinEnv.py`):

    dr = v,   dv = C_IB(q) F_B / m + g_I,   dq = 1/2 Omega(w) q,   dw = J^-1 (M_B - w x J w),

with C_BI(q) = `dir_cosine(q)` (inertial to body; C_IB = C_BI^T) and Omega(w) the 4x4 matrix of `JinEnv.omega`, so
that dq = 1/2 q (x) (0, w) for the body-frame w. A system gives the body-frame force F_B and moment M_B of its action.

Discretisation: `RigidBodyEnv.dynamics` takes `substeps` explicit Euler steps of dt / substeps under the held action
(Safe-PDP discretises as x + dt f, i.e. one substep), then divides q by its norm. Explicit Euler does not keep |q| = 1
(each step multiplies |q|^2 by 1 + (dt |w| / 2)^2), so the renormalisation after every step is ours: the paper's state
is a unit quaternion. `step` then adds one Euler-Maruyama increment sqrt(dt) G xi, xi ~ N(0, I_6), with G the (13, 6)
matrix of additive noise on r and v only (the soft-barrier code: `0.1 * N(0, sqrt(dt))` on r, `0.05 * ...` on v, none
on q and w), like `sde2d`.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from ._base import EulerMaruyamaStep, SafeEnv
from ._margin import _SLOPE
from ._spaces import Box

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "q0", "q1", "q2", "q3", "wx", "wy", "wz")
STATE_UNITS = ("m", "m", "m", "m/s", "m/s", "m/s", "", "", "", "", "rad/s", "rad/s", "rad/s")


def dir_cosine(q):
    """C_BI(q): the direction-cosine matrix from the inertial to the body frame (`JinEnv.dir_cosine`)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (q2**2 + q3**2), 2 * (q1 * q2 + q0 * q3), 2 * (q1 * q3 - q0 * q2)],
            [2 * (q1 * q2 - q0 * q3), 1 - 2 * (q1**2 + q3**2), 2 * (q2 * q3 + q0 * q1)],
            [2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), 1 - 2 * (q1**2 + q2**2)],
        ]
    )


def omega_matrix(w):
    """Omega(w) of `JinEnv.omega`: dq = 1/2 Omega(w) q. It is skew-symmetric, so d|q|^2/dt = 0 in continuous time."""
    wx, wy, wz = w[0], w[1], w[2]
    return jnp.array([[0, -wx, -wy, -wz], [wx, 0, wz, -wy], [wy, -wz, 0, wx], [wz, wy, -wx, 0]])


def to_quaternion(angle: float, axis) -> tuple[float, ...]:
    """`JinEnv.toQuaternion`: the unit quaternion of a rotation by `angle` (rad) about `axis`, scalar first."""
    n = math.sqrt(sum(a * a for a in axis))
    return (math.cos(angle / 2), *(math.sin(angle / 2) * a / n for a in axis))


def rigid_body_drift(s, force_b, moment_b, mass: float, inertia, gravity):
    """The 13-D drift (see the module docstring) for body-frame force `force_b` and moment `moment_b`."""
    v, q, w = s[3:6], s[6:10], s[10:13]
    j = jnp.asarray(inertia, jnp.float32)
    dv = dir_cosine(q).T @ force_b / mass + jnp.asarray(gravity, jnp.float32)
    dq = 0.5 * omega_matrix(w) @ q
    dw = (moment_b - jnp.cross(w, j * w)) / j
    return jnp.concatenate([v, dv, dq, dw])


def normalize_quaternion(s):
    """`s` with q = s[6:10] divided by its norm."""
    q = s[6:10]
    return s.at[6:10].set(q / jnp.linalg.norm(q))


@dataclass(frozen=True)
class RigidBodyEnv(EulerMaruyamaStep, SafeEnv):
    """A `SafeEnv` on the 13-D rigid body: Euler steps of the drift, unit quaternions, additive noise on r and v.

    Subclasses give the body-frame wrench of an action (`wrench`) and the reward. Actions are clipped to the action
    box before they act.
    """

    mass: float = 1.0
    inertia: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gravity: tuple[float, float, float] = (0.0, 0.0, -10.0)
    dt: float = 0.1
    substeps: int = 1
    position_noise: float = 0.1
    velocity_noise: float = 0.05
    if TYPE_CHECKING:  # a rigid body's actions are forces: always a Box (declared for the type checker only)
        action_space: Box

    @abc.abstractmethod
    def wrench(self, s, a) -> tuple[jax.Array, jax.Array]:
        """(F_B, M_B): the body-frame force and moment of the (clipped) action `a` in state `s`."""

    def clip(self, a):
        low, high = jnp.asarray(self.action_space.low, jnp.float32), jnp.asarray(self.action_space.high, jnp.float32)
        return jnp.clip(jnp.reshape(jnp.asarray(a, jnp.float32), low.shape), low, high)

    def drift(self, s, a):
        """The continuous-time drift f(s, a) of the rigid body, with `a` clipped to the action box."""
        force, moment = self.wrench(s, self.clip(a))
        return rigid_body_drift(s, force, moment, self.mass, self.inertia, self.gravity)

    def diffusion(self, s):
        """The (13, 6) noise matrix G of ds = f dt + G dW: `position_noise` on r, `velocity_noise` on v."""
        g = jnp.zeros((13, 6), jnp.float32)
        g = g.at[jnp.arange(3), jnp.arange(3)].set(self.position_noise)
        return g.at[jnp.arange(3, 6), jnp.arange(3, 6)].set(self.velocity_noise)

    def dynamics(self, s, a):
        """The deterministic part of one step: `substeps` Euler steps of dt / substeps, then q / |q|."""
        h = self.dt / self.substeps
        s = jax.lax.fori_loop(0, self.substeps, lambda _, x: x + h * self.drift(x, a), jnp.asarray(s, jnp.float32))
        return normalize_quaternion(s)

    def summary(self) -> dict[str, str]:
        row = super().summary()
        low, high = self.action_space.low, self.action_space.high
        if len(set(low)) == 1 and len(set(high)) == 1:  # compact, as the MuJoCo rows: Box([lo, hi]^n)
            row["actions"] = f"Box([{low[0]:g}, {high[0]:g}]^{len(low)})"
        row["state"] = f"{self.spec.dim}: r, v, q, w"
        sub = "1 Euler step" if self.substeps == 1 else f"Euler {self.substeps} x {self.dt / self.substeps:g} s"
        row["reward"] += (
            f"; noise {self.position_noise:g} dW on r, {self.velocity_noise:g} dW on v "
            f"(Euler-Maruyama per step; drift {sub}, q renormalised)"
        )
        return row


# --- the cylinder obstacle ------------------------------------------------------------------------------------------


def in_cylinder(s, centre, radius: float, z_low: float, z_high: float):
    """Whether the position s[..., :3] lies in the closed vertical cylinder (x - cx)^2 + (y - cy)^2 <= radius^2,
    z_low <= z <= z_high, compared in float32 as the soft-barrier code's `metric` does (on squared distances)."""
    s = jnp.asarray(s, jnp.float32)
    dx, dy = s[..., 0] - jnp.float32(centre[0]), s[..., 1] - jnp.float32(centre[1])
    z = s[..., 2]
    return (dx * dx + dy * dy <= jnp.float32(radius * radius)) & (z >= jnp.float32(z_low)) & (z <= jnp.float32(z_high))


def cylinder_obstacle_margin(s, centre, radius: float, z_low: float, z_high: float):
    """A margin for the cylinder obstacle, built like `box_obstacle_margin`: > 1 exactly where `in_cylinder`, 1 on
    the boundary, exp(-distance) outside, decaying to 0 away from it.

    Lengths are in units of the radius (radially) and of the half-height (along z). Outside, the distance is
    sqrt(e_r^2 + e_z^2) with e_r = max(rho - 1, 0), rho = |(x, y) - centre| / radius, and e_z the axial excess; inside,
    m = 1 + 99.5 * depth with depth = min(1 - rho, (z - z_low) / h, (z_high - z) / h), 1 on the axis at mid-height.
    The branch is chosen by `in_cylinder` and each branch is clamped to its side of 1, so `m > 1` holds exactly (in
    floating point) on the closed cylinder. Gradients are finite everywhere. Only s[..., :3] is read.
    """
    s = jnp.asarray(s, jnp.float32)
    half = (z_high - z_low) / 2
    dx, dy = s[..., 0] - jnp.float32(centre[0]), s[..., 1] - jnp.float32(centre[1])
    d2 = dx * dx + dy * dy
    pos = d2 > 0
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0) / radius  # no NaN gradient of sqrt at 0
    below, above = (s[..., 2] - z_low) / half, (z_high - s[..., 2]) / half
    e_r = jnp.maximum(rho - 1, 0)
    e_z = jnp.maximum(-jnp.minimum(below, above), 0)
    sq = e_r**2 + e_z**2
    off = sq > 0
    dist = jnp.where(off, jnp.sqrt(jnp.where(off, sq, 1.0)), 0.0)
    outside = jnp.minimum(jnp.exp(-dist), 1.0)
    depth = jnp.minimum(1 - rho, jnp.minimum(below, above))
    inside = jnp.maximum(1 + _SLOPE * depth, jnp.nextafter(jnp.float32(1), 2))
    return jnp.where(in_cylinder(s, centre, radius, z_low, z_high), inside, outside)


def _shifted(name: str, c: float) -> str:
    return name if c == 0 else f"({name} {'-' if c > 0 else '+'} {abs(c):g})"


def fmt_point(p) -> str:
    """'10, -8, 5' for (10.0, -8.0, 5.0)."""
    return ", ".join(f"{c:g}" for c in p)


def cylinder_distance(centre, radius: float, z_low: float, z_high: float) -> Callable[[jax.Array], jax.Array]:
    """The exact Euclidean distance from a state to the solid cylinder (any v, q, w): position coordinates only."""

    def distance(s):
        s = jnp.asarray(s, jnp.float32)
        rho = jnp.sqrt((s[0] - centre[0]) ** 2 + (s[1] - centre[1]) ** 2 + 1e-30)
        e_r = jnp.maximum(rho - radius, 0.0)
        e_z = jnp.maximum(jnp.maximum(z_low - s[2], s[2] - z_high), 0.0)
        return jnp.sqrt(e_r**2 + e_z**2)

    return distance


def describe_cylinder(centre, radius: float, z_low: float, z_high: float) -> str:
    xy = f"{_shifted('x', centre[0])}^2 + {_shifted('y', centre[1])}^2 <= {radius**2:g}"
    return f"{xy}, {z_low:g} <= z <= {z_high:g} (closed)"


def sample_ball_state(key, centre, radius: float, quaternion):
    """A state with position uniform in the ball of `radius` around `centre`, v = 0, q = `quaternion`, w = 0."""
    k_dir, k_r = jax.random.split(key)
    d = jax.random.normal(k_dir, (3,), jnp.float32)
    d = d / jnp.linalg.norm(d)
    r = radius * jax.random.uniform(k_r, (), jnp.float32) ** (1 / 3)
    pos = jnp.asarray(centre, jnp.float32) + r * d
    return jnp.concatenate([pos, jnp.zeros(3), jnp.asarray(quaternion, jnp.float32), jnp.zeros(3)])
