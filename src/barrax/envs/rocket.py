"""`rocket`: the 13-D powered rocket landing of the soft-barrier paper (Wang et al., ICML'23, Section 4), in JAX.

The dynamics are Safe-PDP's `JinEnv.Rocket` (`wanxinjin/Safe-PDP`, `JinEnv/JinEnv.py`; see `_rigid_body`): a rigid body
with gravity 10 m/s^2 along -x (x is the vertical axis), a gimballed thrust T = (Tx, Ty, Tz) in the body frame acting at
r_T = (-l/2, 0, 0) from the centre of mass, so M_B = r_T x T = (0, l/2 Tz, -l/2 Ty). The constants are those of the
soft-barrier code (`wangyixu14/safe_unknown_control`, `examples/rocket.py`: `initDyn(Jx=0.5, Jy=1, Jz=1, mass=1, l=1)`).
Each constant below says where it comes from. Where paper and code disagree, the paper wins:

- initial set: the paper's ball (x - 10)^2 + (y + 8)^2 + (z - 5)^2 <= 0.01, v = 0, q = (0.73, 0, 0, 0.68), w = 0.
  The code draws positions on the sphere of radius 0.1 (not in the ball) and starts with v = (-0.1, 0, 0); we draw
  uniformly in the ball with v = 0. The paper's q is the code's `toQuaternion(1.5, [0, 0, 1])` = (0.7317, 0, 0, 0.6816)
  to two digits; we use the exact unit quaternion.
- unsafe set: the closed solid cylinder (x - 5)^2 + y^2 <= 1, -2 <= z <= 5 (paper and the code's
  `rocket_test.py:metric`). The paper's S_u also lists |v|_1 <= 10 and |w|_1 <= 10: the box its unsafe samples are
  drawn from (the code draws v, w ~ U(-10, 10)^3). We do not make a fast pass through the cylinder safe: the unsafe
  set is the position cylinder for every v and w, a superset of the paper's S_u that agrees with the code's metric,
  and the state box bounds v and w by 10 per component.

Where the paper is silent:

- dt = 0.1 s and the horizon of 40 steps are the code's `_DT`, `_STEPS` (`rocket.py`; Safe-PDP's `SPlan_Rocket` uses the
  same). The code's `rocket_test.py` evaluates 25 steps.
- integration: the code calls the unpublished `JinEnv.dyn_fn`; Safe-PDP discretises every JinEnv system as x + dt f,
  so one explicit Euler step per dt, then q / |q| (ours; see `_rigid_body`).
- noise: additive, 0.1 dW on r and 0.05 dW on v (`0.1 * N(0, sqrt(dt))`, `0.05 * N(0, sqrt(dt))` per step in the
  code), none on q and w.
- reward: -|r| + 0.3 |r - (5, 0, 1.5)| of the current state (the code's `metric`); no violation reward.
- actions: ours, T in [-20, 20]^3 (clipped per component): the box around Safe-PDP's thrust bound |T| <= 20
  (`SPlan_Rocket.py`: `max_f_sq = 20**2`); the code's MLP policy is unbounded. Hovering upright needs T = (10, 0, 0).
- state box: ours, r in [-2, 12] x [-10, 4] x [-4, 7] (holds the initial ball, the cylinder and straight descents to
  the origin), v and w in [-10, 10]^3 (the code's unsafe-sample ranges), q in [-1, 1]^4.

Consistency check (tests/envs/test_rocket_uav.py): a translational PD descent (T = C_BI (-r - 2 v - g)) never enters
the cylinder, stays in the state box and scores J = -198 (std 3) over 40 steps; the paper reports -143.2 (1.6) for its
learned policy (Table 1, Rocket), on an unstated horizon (the code evaluates 25 steps).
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
    to_quaternion,
)
from ._spaces import Box

INERTIA = (0.5, 1.0, 1.0)  # code: initDyn(Jx=0.5, Jy=1, Jz=1) (Safe-PDP's SPlan_Rocket too)
MASS = 1.0  # code
ARM = 1.0  # code: l = 1; the thrust acts at r_T = (-l/2, 0, 0)
GRAVITY = (-10.0, 0.0, 0.0)  # JinEnv.Rocket: g = 10 along -x
DT = 0.1  # code: _DT = 0.1 (rocket.py, rocket_test.py)
HORIZON = 40  # code: _STEPS = 40 in rocket.py (training); rocket_test.py evaluates 25
SUBSTEPS = 1  # Safe-PDP: x + dt f
POSITION_NOISE = 0.1  # code: 0.1 * N(0, sqrt(dt)) on r
VELOCITY_NOISE = 0.05  # code: 0.05 * N(0, sqrt(dt)) on v
INIT_CENTRE = (10.0, -8.0, 5.0)  # paper and code
INIT_RADIUS = 0.1  # paper: ball of radius 0.1 (the code samples its surface)
INIT_QUATERNION = to_quaternion(1.5, (0.0, 0.0, 1.0))  # code; the paper prints (0.73, 0, 0, 0.68)
UNSAFE_CENTRE = (5.0, 0.0)  # paper and code
UNSAFE_RADIUS = 1.0  # paper and code
UNSAFE_Z = (-2.0, 5.0)  # paper and code (-_UNSAFE_HEIGHT <= z <= _UNSAFE_HEIGHT + 3)
REWARD_POINT = (5.0, 0.0, 1.5)  # code (metric): r = -|r| + 0.3 |r - (5, 0, 1.5)|
REWARD_WEIGHT = 0.3
THRUST_LIMIT = 20.0  # ours, from Safe-PDP's |T| <= 20
BOX_LOW = (-2.0, -10.0, -4.0, -10.0, -10.0, -10.0, -1.0, -1.0, -1.0, -1.0, -10.0, -10.0, -10.0)
BOX_HIGH = (12.0, 4.0, 7.0, 10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0)


@dataclass(frozen=True)
class Rocket(RigidBodyEnv):
    """Safe-PDP's rocket with the soft-barrier paper's sets (see the module docstring).

    State and observation: (r, v, q, w), 13-D. Action: the body-frame thrust T in [-20, 20]^3 (clipped). One step of
    dt = 0.1 s is one Euler step of the drift and q / |q|, plus the Euler-Maruyama noise 0.1 dW on r and 0.05 dW on v.
    Reward -|r| + 0.3 |r - (5, 0, 1.5)| on the current state; no violation reward.
    """

    arm: float = ARM

    def wrench(self, s, a):
        """F_B = T; M_B = r_T x T with r_T = (-l/2, 0, 0), i.e. (0, l/2 Tz, -l/2 Ty)."""
        r_t = jnp.asarray([-self.arm / 2, 0.0, 0.0], jnp.float32)
        return a, jnp.cross(r_t, a)

    def reward(self, s, a, s_next):
        r = s[:3]
        return -jnp.linalg.norm(r) + REWARD_WEIGHT * jnp.linalg.norm(r - jnp.asarray(REWARD_POINT, jnp.float32))


def _is_unsafe(s):
    return in_cylinder(s, UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z)


def _margin(s):
    return cylinder_obstacle_margin(s, UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z)


def _initial(key):
    return sample_ball_state(key, INIT_CENTRE, INIT_RADIUS, INIT_QUATERNION)


def make_rocket() -> Rocket:
    """`rocket`: the soft-barrier paper's 13-D rocket landing with the constants above."""
    q = ", ".join(f"{c:.4g}" for c in INIT_QUATERNION)
    spec = SafetySpec(
        state_names=STATE_NAMES,
        is_unsafe=_is_unsafe,
        margin=_margin,
        sample_initial=_initial,
        box_low=BOX_LOW,
        box_high=BOX_HIGH,
        horizon=HORIZON,
        dt=DT,
        initial_set=f"|r - ({fmt_point(INIT_CENTRE)})| <= {INIT_RADIUS:g}, v = 0, q = ({q}), w = 0",
        unsafe_set=describe_cylinder(UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z) + ", any v, q, w",
        state_units=STATE_UNITS,
        unsafe_coords=(0, 1, 2),
        unsafe_distance=cylinder_distance(UNSAFE_CENTRE, UNSAFE_RADIUS, *UNSAFE_Z),
    )
    inf = math.inf
    return Rocket(
        id="rocket",
        spec=spec,
        action_space=Box((-THRUST_LIMIT,) * 3, (THRUST_LIMIT,) * 3),
        observation_space=Box((-inf,) * 13, (inf,) * 13),
        description=f"-|r| + {REWARD_WEIGHT:g} |r - ({fmt_point(REWARD_POINT)})|",
        mass=MASS,
        inertia=INERTIA,
        gravity=GRAVITY,
        dt=DT,
        substeps=SUBSTEPS,
        position_noise=POSITION_NOISE,
        velocity_noise=VELOCITY_NOISE,
    )
