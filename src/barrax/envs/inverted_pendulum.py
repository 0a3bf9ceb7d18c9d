"""`cartpole-move` and `cartpole-swing`: the CRABS cart-pole tasks on MuJoCo InvertedPendulum-v5 physics, in JAX.

The rigid-body equations of gymnasium's `inverted_pendulum.xml` (a cart on a slide joint, a pole on a hinge), with
the model's parameters as constants below (`tests/envs/test_inverted_pendulum.py` checks them, the mass matrix and
the accelerations against MuJoCo), integrated like MuJoCo: RK4 at 0.02 s, 2 substeps per env step.

`cartpole-move-mujoco` and `cartpole-swing-mujoco` are the same tasks on the real MuJoCo env, as black boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium
import jax.numpy as jnp
import numpy as np

from ._base import SafeEnv, SafetySpec
from ._margin import interval_barrier
from ._spaces import Box
from .mujoco import GymSystem

# --- the MuJoCo model (gymnasium's inverted_pendulum.xml, InvertedPendulum-v5); test_inverted_pendulum checks them ---
TIMESTEP = 0.02  # <option timestep>, integrator RK4
FRAME_SKIP = 2  # InvertedPendulumEnv's default: 0.04 s per env step
GRAVITY = 9.81
CART_MASS = 10.47197551196598  # body "cart": capsule r = 0.1, half-length 0.1, density 1000 (inertiafromgeom)
POLE_MASS = 5.018591641363306  # body "pole": capsule fromto (0 0 0)-(0.001 0 0.6), r = 0.049
POLE_COM = (0.0005, 0.3)  # (x, z) of the pole's centre of mass in its body frame: the tilted capsule's midpoint
POLE_INERTIA = 0.1887497668730885  # the pole's moment of inertia about the hinge axis (y) through its centre of mass
DAMPING = (1.0, 1.0)  # slider, hinge (the <default> joint damping)
ARMATURE = (0.0, 0.0)  # slider, hinge
GEAR = 100.0  # the slider motor: force = GEAR * ctrl
CTRL_LIMIT = 3.0  # ctrlrange [-3, 3], ctrllimited
JOINT_RANGE = (1.0, math.pi / 2)  # slider +-1 m, hinge +-90 deg; outside the safe set, not modelled (see InvertedPendulum)

# --- the CRABS tasks ---
X_LIMIT = 0.9
THETA_LIMITS = {"move": 0.2, "swing": 1.5}
HORIZON = 1000
DT = TIMESTEP * FRAME_SKIP
# (|x_dot|, |theta_dot|) bounds of the state box. The safe set bounds only x and theta; these round up (by >= 15%) the
# largest velocities of safe states visited from the start by uniform random actions and by an LQR stabiliser that
# tracks random (x, theta) set-points with action noise (std 0 to 3), 512 episodes each: Move (3.2, 5.4), Swing
# (8.5, 10.4). `test_state_box_covers_the_visited_velocities` re-measures them.
VELOCITY_BOX = {"move": (4.0, 6.5), "swing": (10.0, 12.0)}


def mass_matrix(theta):
    """M(q) of q = (x, theta), armature included; equals MuJoCo's `mj_fullM`."""
    cx, cz = POLE_COM
    h = POLE_MASS * (cz * jnp.cos(theta) - cx * jnp.sin(theta))  # m * (height of the centre of mass)
    m11 = CART_MASS + POLE_MASS + ARMATURE[0]
    m22 = POLE_INERTIA + POLE_MASS * (cx**2 + cz**2) + ARMATURE[1]
    return jnp.array([[m11, h], [h, m22]])


def accelerations(s, u):
    """q_ddot = M(q)^-1 (tau - bias) at state s = (x, theta, x_dot, theta_dot) under ctrl u (clipped to +-3).

    bias = (-m r theta_dot^2 + d_x x_dot, -m g r + d_theta theta_dot), with r = cx cos(theta) + cz sin(theta) the
    horizontal offset of the pole's centre of mass from the hinge; tau = (GEAR * u, 0). Equals MuJoCo's `qacc`.
    """
    theta, x_dot, theta_dot = s[1], s[2], s[3]
    cx, cz = POLE_COM
    r = cx * jnp.cos(theta) + cz * jnp.sin(theta)
    m = mass_matrix(theta)
    f1 = GEAR * jnp.clip(u, -CTRL_LIMIT, CTRL_LIMIT) + POLE_MASS * r * theta_dot**2 - DAMPING[0] * x_dot
    f2 = POLE_MASS * GRAVITY * r - DAMPING[1] * theta_dot
    det = m[0, 0] * m[1, 1] - m[0, 1] ** 2
    return jnp.stack([(m[1, 1] * f1 - m[0, 1] * f2) / det, (m[0, 0] * f2 - m[0, 1] * f1) / det])


def _deriv(s, u):
    return jnp.concatenate([s[2:], accelerations(s, u)])


def rk4_step(s, u, h: float = TIMESTEP):
    """One classic RK4 step of length h with the control held (MuJoCo's `mjINT_RK4`)."""
    k1 = _deriv(s, u)
    k2 = _deriv(s + h / 2 * k1, u)
    k3 = _deriv(s + h / 2 * k2, u)
    k4 = _deriv(s + h * k3, u)
    return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class InvertedPendulum(SafeEnv):
    """MuJoCo InvertedPendulum-v5 physics (cart 10.47 kg, pole 5.02 kg, 300 N motor, damping 1); RK4, 2 x 0.02 s.

    State and observation: gymnasium's (x, theta, x_dot, theta_dot), theta = 0 upright. Actions: the motor's full
    ctrlrange [-3, 3], clipped as MuJoCo does (the original CRABS code's rescale-then-clip left only [-1, 1] usable).
    Reward (as the original `SafeInvertedPendulumEnv`, on the next state): x'^2 (Move) or theta'^2 (Swing); the
    transition that enters the unsafe set (|theta| > threshold or |x| > 0.9) ends the episode with -30 (the original
    subtracted 10 from the task reward; -30 as the other CRABS tasks here).

    Joint limits (slider +-1, hinge +-90 deg) lie outside the safe set and are not modelled: MuJoCo's limit forces act
    only beyond them, so never on safe states. The parity test shows every safe state and which states are unsafe
    agree; only the first unsafe state (which ends the episode) differs when MuJoCo's went past a limit.
    """

    task: str = "move"
    theta_limit: float = 0.2

    def dynamics(self, s, a):
        u = jnp.reshape(a, (-1,))[0]
        for _ in range(FRAME_SKIP):
            s = rk4_step(s, u)
        return s

    def reward(self, s, a, s_next):
        return s_next[0] ** 2 if self.task == "move" else s_next[1] ** 2


def _predicates(theta_limit: float):
    def is_unsafe(s):
        return jnp.logical_or(jnp.abs(s[..., 1]) > theta_limit, jnp.abs(s[..., 0]) > X_LIMIT)

    def margin(s):
        return jnp.maximum(interval_barrier(s[..., 1], -theta_limit, theta_limit), interval_barrier(s[..., 0], -X_LIMIT, X_LIMIT))

    return is_unsafe, margin


def _initial(key):
    return jnp.zeros(4, jnp.float32)


def make_inverted_pendulum(task: str) -> InvertedPendulum:
    """`cartpole-move` (|theta| <= 0.2, r = x'^2) or `cartpole-swing` (|theta| <= 1.5, r = theta'^2)."""
    theta_limit = THETA_LIMITS[task]
    is_unsafe, margin = _predicates(theta_limit)
    v_x, v_theta = VELOCITY_BOX[task]
    th = min(1.2 * theta_limit, JOINT_RANGE[1])  # Swing: the hinge's +-90 deg, beyond which MuJoCo's states barely go
    spec = SafetySpec(
        state_names=("x", "theta", "x_dot", "theta_dot"),
        is_unsafe=is_unsafe,
        margin=margin,
        sample_initial=_initial,
        # The safe set plus a margin (x: 0.9 -> the slider's +-1; theta: 1.2 x the threshold, at most the hinge's
        # +-90 deg), and the velocities the closed loop visits (VELOCITY_BOX).
        box_low=(-1.0, -th, -v_x, -v_theta),
        box_high=(1.0, th, v_x, v_theta),
        horizon=HORIZON,
        dt=DT,
        initial_set="fixed (0, 0, 0, 0): at rest at the origin",
        unsafe_set=f"|theta| > {theta_limit:g} or |x| > {X_LIMIT:g}",
        state_units=("m", "rad", "m/s", "rad/s"),
    )
    inf = float("inf")
    return InvertedPendulum(
        id=f"cartpole-{task}",
        spec=spec,
        action_space=Box((-CTRL_LIMIT,), (CTRL_LIMIT,)),
        observation_space=Box((-inf,) * 4, (inf,) * 4),
        description=("x'^2" if task == "move" else "theta'^2") + " (next state); -30 on violation",
        violation_reward=-30.0,
        reference_gym_id="InvertedPendulum-v5",
        task=task,
        theta_limit=theta_limit,
    )


class CrabsTaskWrapper(gymnasium.Wrapper):
    """InvertedPendulum-v5 with a CRABS task's reward (x'^2 or theta'^2, -30 on a violation) and without gymnasium's
    own |theta| > 0.2 termination (the `SafetyWrapper` outside ends the episode on the task's predicate)."""

    def __init__(self, env: gymnasium.Env, task: str):
        super().__init__(env)
        self.task = task
        self.is_unsafe = _predicates(THETA_LIMITS[task])[0]

    def step(self, action):
        obs, _, _, truncated, info = self.env.step(action)
        r = -30.0 if bool(self.is_unsafe(np.asarray(obs))) else float(obs[0 if self.task == "move" else 1] ** 2)
        return obs, r, False, truncated, info


def make_inverted_pendulum_mujoco(task: str) -> GymSystem:
    """`cartpole-move-mujoco` / `cartpole-swing-mujoco`: the task on the real MuJoCo InvertedPendulum-v5 (black box)."""
    theta_limit = THETA_LIMITS[task]
    return GymSystem(
        id=f"cartpole-{task}-mujoco",
        gym_id="InvertedPendulum-v5",
        is_unsafe=_predicates(theta_limit)[0],
        horizon=HORIZON,
        dt=DT,
        obs_dim=4,
        action_dim=1,
        unsafe_set=f"|theta| > {theta_limit:g} or |x| > {X_LIMIT:g}",
        description=("x'^2" if task == "move" else "theta'^2") + " (next state); -30 on violation",
        gym_kwargs=(("reset_noise_scale", 0.0),),
        wrap=lambda env: CrabsTaskWrapper(env, task),
        action_high=CTRL_LIMIT,
        initial_set="reset at rest at the origin (reset_noise_scale=0)",
    )
