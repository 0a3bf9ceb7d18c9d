"""`uav`: the 13-D quadrotor maneuvering task of the soft-barrier paper (Wang et al., ICML'23, Section 4), in JAX.

The dynamics are Safe-PDP's `JinEnv.Quadrotor` (`wanxinjin/Safe-PDP`, `JinEnv/JinEnv.py`; see `_rigid_body`): a rigid
body with gravity 10 m/s^2 along -z and four rotor thrusts f1..f4 along the body z axis, at (l/2, 0, 0), (0, -l/2, 0),
(-l/2, 0, 0), (0, l/2, 0) in the body frame, so F_B = (0, 0, f1 + f2 + f3 + f4) and
M_B = ((f4 - f2) l/2, (f3 - f1) l/2, c (f1 - f2 + f3 - f4)). The constants are those of the soft-barrier code
(`wangyixu14/safe_unknown_control`, `examples/uav_test.py`: `initDyn(Jx=1, Jy=1, Jz=1, mass=1, l=1, c=0.01)`).
Each constant below says where it comes from. Where paper and code disagree, the paper wins:

- initial set: the paper's ball (x + 8)^2 + (y + 6)^2 + (z - 9)^2 <= 0.01, v = 0, q = (1, 0, 0, 0), w = 0. The code
  draws positions on the sphere of radius 0.1; we draw uniformly in the ball.
- unsafe set: the closed solid cylinder (x + 4.5)^2 + (y + 4)^2 <= 1, -2 <= z <= 5 (paper; `uav_test.py:metric`
  tests the same). The code's other constants disagree (`_UNSAFE_RADIUS = 0.25`; centre (-4.5, -3.5) in `uav9.py`;
  unsafe samples with z in [-2, 4]); we follow the paper.

Where the paper is silent:

- dt = 0.02 s: the time axis of the code's trajectories and barrier rollouts (`linspace(0, N * 0.02, N)`); the code's
  own step `uav.dt` comes from an unpublished JinEnv. Horizon 80 steps: `uav_test.py`'s evaluation rollouts (N = 80;
  the code's other scripts use 70-85). Safe-PDP's own quadrotor example uses dt = 0.15 and l = 0.4; the paper uses l = 1.
- integration: Safe-PDP discretises every JinEnv system as x + dt f, so one explicit Euler step per dt, then q / |q|
  (ours; see `_rigid_body`).
- noise: additive, 0.1 dW on r and 0.05 dW on v (the code: `0.1 * N(0, sqrt(uav.dt))`, `0.05 * ...`), none on q and w.
- reward: -|r| of the current state (`uav_test.py:metric`; its extra 0.3 |r - obstacle| term is commented out);
  no violation reward.
- actions: ours, f in [-12, 12]^4 (clipped), Safe-PDP's `SPO_Quadrotor` bound `max_u = 12` (|f_i| <= 12); the code's
  MLP policy is unbounded. Hover needs f_i = 2.5.
- state box: ours, r in [-10, 2] x [-8, 2] x [-3, 11] (holds the initial ball, the cylinder and straight flights to the
  origin), v and w in [-10, 10]^3 (the code's unsafe-sample ranges, `uav1.py`), q in [-1, 1]^4.

Consistency check (tests/envs/test_rocket_uav.py): the obstacle blocks the direct route. A geometric PD controller
flying straight to the origin descends into the cylinder through its top face in every episode, late in the 80 steps
(J = -836 until then; the paper's learned policy: -847.1, 99.6 % safe, Table 1, UAV). The same controller aimed at
(0, 0, 9) passes over the cylinder, never violates and stays in the state box (J = -1006).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp

from ._base import SafetySpec
from ._rigid_body import (
    STATE_NAMES,
    STATE_UNITS,
    RigidBodyEnv,
    cylinder_distance,
    cylinder_obstacle_margin,
    describe_cylinder,
    fmt_point,
    in_cylinder,
    sample_ball_state,
)
from ._spaces import Box

INERTIA = (1.0, 1.0, 1.0)  # code: initDyn(Jx=1, Jy=1, Jz=1)
MASS = 1.0  # code
ARM = 1.0  # code: l = 1 (Safe-PDP's example: 0.4)
YAW_COEFF = 0.01  # code: c = 0.01
GRAVITY = (0.0, 0.0, -10.0)  # JinEnv.Quadrotor: g = 10 along -z
DT = 0.02  # code: the 0.02 s/step time axis of its trajectories
HORIZON = 80  # code: uav_test.py make_dataset(N=80)
SUBSTEPS = 1  # Safe-PDP: x + dt f
POSITION_NOISE = 0.1  # code: 0.1 * N(0, sqrt(dt)) on r
VELOCITY_NOISE = 0.05  # code: 0.05 * N(0, sqrt(dt)) on v
INIT_CENTRE = (-8.0, -6.0, 9.0)  # paper and code
INIT_RADIUS = 0.1  # paper: ball of radius 0.1 (the code samples its surface)
INIT_QUATERNION = (1.0, 0.0, 0.0, 0.0)  # paper and code
UNSAFE_CENTRE = (-4.5, -4.0)  # paper and uav_test.py (uav9.py: (-4.5, -3.5))
UNSAFE_RADIUS = 1.0  # paper and uav_test.py's metric (its _UNSAFE_RADIUS is 0.25)
UNSAFE_Z = (-2.0, 5.0)  # paper and uav_test.py's metric
ROTOR_LIMIT = 12.0  # ours, from Safe-PDP's max_u = 12
BOX_LOW = (-10.0, -8.0, -3.0, -10.0, -10.0, -10.0, -1.0, -1.0, -1.0, -1.0, -10.0, -10.0, -10.0)
BOX_HIGH = (2.0, 2.0, 11.0, 10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0)


@dataclass(frozen=True)
class Uav(RigidBodyEnv):
    """Safe-PDP's quadrotor with the soft-barrier paper's sets (see the module docstring).

    State and observation: (r, v, q, w), 13-D. Action: the rotor thrusts f in [-12, 12]^4 (clipped). One step of
    dt = 0.02 s is one Euler step of the drift and q / |q|, plus the Euler-Maruyama noise 0.1 dW on r and 0.05 dW on v.
    Reward -|r| on the current state; no violation reward.
    """

    arm: float = ARM
    yaw_coeff: float = YAW_COEFF

    def wrench(self, s, a):
        """F_B = (0, 0, sum f); M_B = ((f4 - f2) l/2, (f3 - f1) l/2, c (f1 - f2 + f3 - f4)) (`JinEnv.Quadrotor`)."""
        f1, f2, f3, f4 = a[0], a[1], a[2], a[3]
        half = self.arm / 2
        force = jnp.stack([jnp.zeros_like(f1), jnp.zeros_like(f1), f1 + f2 + f3 + f4])
        moment = jnp.stack([(f4 - f2) * half, (f3 - f1) * half, (f1 - f2 + f3 - f4) * self.yaw_coeff])
        return force, moment

    def reward(self, s, a, s_next):
        return -jnp.linalg.norm(s[:3])


def _is_unsafe(s):
    return in_cylinder(s, UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z)


def _margin(s):
    return cylinder_obstacle_margin(s, UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z)


def _initial(key):
    return sample_ball_state(key, INIT_CENTRE, INIT_RADIUS, INIT_QUATERNION)


def make_uav() -> Uav:
    """`uav`: the soft-barrier paper's 13-D quadrotor with the constants above."""
    spec = SafetySpec(
        state_names=STATE_NAMES,
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial,
        box_low=BOX_LOW,
        box_high=BOX_HIGH,
        horizon=HORIZON,
        dt=DT,
        initial_set=f"|r - ({fmt_point(INIT_CENTRE)})| <= {INIT_RADIUS:g}, v = 0, q = (1, 0, 0, 0), w = 0",
        unsafe_set=describe_cylinder(UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z) + ", any v, q, w",
        state_units=STATE_UNITS,
        unsafe_coords=(0, 1, 2),
        unsafe_distance=cylinder_distance(UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z),
    )
    inf = math.inf
    return Uav(
        id="uav",
        spec=spec,
        action_space=Box((-ROTOR_LIMIT,) * 4, (ROTOR_LIMIT,) * 4),
        observation_space=Box((-inf,) * 13, (inf,) * 13),
        description="-|r|",
        mass=MASS,
        inertia=INERTIA,
        gravity=GRAVITY,
        dt=DT,
        substeps=SUBSTEPS,
        position_noise=POSITION_NOISE,
        velocity_noise=VELOCITY_NOISE,
    )
