"""A user's own black-box system: gymnasium's classic-control `Pendulum-v1` with an unsafe predicate on observations.

barrax sees this system only through gymnasium's `reset` and `step` (no known dynamics), so every black-box part
applies to it: `barrax check-env`, `barrax data collect`, `barrax train svf-offline --source`, `barrax eval`.
Name it by import path, e.g. `barrax check-env examples/gym_pendulum.py:make`.

The system:

- Observation `(cos theta, sin theta, theta_dot)`, theta = 0 upright; action a torque in [-2, 2]; dt = 0.05 s;
  horizon 200 steps (Pendulum-v1's own time limit); reward Pendulum-v1's (-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)).
- Unsafe: the pole more than `UNSAFE_ANGLE` (0.8 rad, about 46 degrees) from upright, i.e. cos theta < cos(0.8):
  computed from the observation's cosine alone, so it is exact for the wrapped angle too.
- Start: Pendulum-v1's own reset draws theta uniformly over every angle (most starts would be unsafe or doomed), so
  this system passes `reset(options={"x_init": START_ANGLE, "y_init": START_SPEED})` to every episode
  (`GymSystem.reset_options`): Pendulum-v1 then draws theta in [-0.2, 0.2] rad and theta_dot in [-0.5, 0.5] rad/s.
  No wrapper is needed: the options are Pendulum-v1's documented way to set its start distribution.

Why it is a fair test of a filter: gravity accelerates the pole by 15 sin(theta) rad/s^2 and the largest torque by
only 6 rad/s^2, so beyond about 0.41 rad (sin theta = 0.4) no action brings the pole back; the viable set is a thin
band around upright. A uniformly random torque lets the pole fall in (nearly) every episode; the PD controller `pd`
below keeps every start upright, and `noisy_pd` falls in some of its episodes, so that its data holds both safe and
falling trajectories (the measured shares are on the "Your own system" docs page).

Policies for `barrax data collect --policy` (each a callable obs -> action, obs one observation of shape (3,)):
`pd` (safe), `noisy_pd` (the dataset's behaviour: PD with random torques mixed in, so that it sometimes falls).
"""

from __future__ import annotations

import math

import numpy as np

from barrax.envs import GymSystem

UNSAFE_ANGLE = 0.8
"""Unsafe beyond this angle from upright (rad)."""
START_ANGLE, START_SPEED = 0.2, 0.5
"""Starts: |theta| <= START_ANGLE rad, |theta_dot| <= START_SPEED rad/s (Pendulum-v1's reset options)."""
MAX_TORQUE = 2.0
KP, KD = 10.0, 2.0
"""`pd`'s gains: torque = -KP theta - KD theta_dot, clipped to [-2, 2]."""
RANDOM_SHARE = 0.3
"""`noisy_pd` takes a uniform random torque this often (per step)."""


def is_unsafe(obs):
    """True where the pole is more than UNSAFE_ANGLE from upright: cos theta < cos(UNSAFE_ANGLE). One observation (3,)
    gives a bool, a batch (N, 3) gives (N,) bools; numpy or JAX arrays."""
    return obs[..., 0] < math.cos(UNSAFE_ANGLE)


def make() -> GymSystem:
    """The system: Pendulum-v1 with starts near upright and the pole beyond UNSAFE_ANGLE unsafe."""
    return GymSystem(
        id="gym-pendulum",
        gym_id="Pendulum-v1",
        is_unsafe=is_unsafe,
        horizon=200,
        dt=0.05,
        obs_dim=3,
        action_dim=1,
        unsafe_set=f"|theta| > {UNSAFE_ANGLE:g} rad (cos theta < {math.cos(UNSAFE_ANGLE):.3f})",
        description="Pendulum-v1's: -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)",
        action_high=MAX_TORQUE,
        initial_set=f"reset with |theta| <= {START_ANGLE:g}, |theta_dot| <= {START_SPEED:g} (reset options)",
        reset_options=(("x_init", START_ANGLE), ("y_init", START_SPEED)),
        state_names=("cos_theta", "sin_theta", "theta_dot"),
    )


def pd(obs) -> np.ndarray:
    """The PD controller toward upright: torque -KP theta - KD theta_dot, clipped to [-2, 2]; shape (1,)."""
    obs = np.asarray(obs, np.float64)
    theta = math.atan2(obs[1], obs[0])
    return np.clip([-KP * theta - KD * obs[2]], -MAX_TORQUE, MAX_TORQUE).astype(np.float32)


_rng = np.random.default_rng(0)


def noisy_pd(obs) -> np.ndarray:
    """`pd`, except that with probability RANDOM_SHARE (each step) a uniform torque in [-2, 2]: the behaviour policy
    of the example's dataset. Its randomness is its own (seeded once, at import)."""
    if _rng.random() < RANDOM_SHARE:
        return _rng.uniform(-MAX_TORQUE, MAX_TORQUE, 1).astype(np.float32)
    return pd(obs)


def jax_twin():
    """Pendulum-v1's dynamics in JAX with this system's unsafe set (barrax's pendulum, whose steps match Pendulum-v1
    to 1e-5), as a state (theta, theta_dot) system: only for checking certificates against its viability kernel."""
    import dataclasses

    import jax.numpy as jnp

    import barrax

    base = barrax.make("pendulum-upright")
    spec = dataclasses.replace(
        base.spec,
        is_unsafe=lambda s: jnp.abs(s[0]) > UNSAFE_ANGLE,
        margin=lambda s: barrax.envs.interval_barrier(s[0], -UNSAFE_ANGLE, UNSAFE_ANGLE),
        box_low=(-1.2, -8.0),
        box_high=(1.2, 8.0),
        unsafe_set=f"|theta| > {UNSAFE_ANGLE}",
    )
    return dataclasses.replace(base, id="gym-pendulum-twin", spec=spec, violation_reward=None)


def observation(s) -> np.ndarray:
    """The observations (..., 3) of states (theta, theta_dot) (..., 2)."""
    s = np.asarray(s, np.float32)
    return np.stack([np.cos(s[..., 0]), np.sin(s[..., 0]), s[..., 1]], axis=-1)


def viable(s) -> np.ndarray:
    """Whether each state (theta, theta_dot) (..., 2) may be in the viability kernel of `jax_twin()` (a 201 x 201
    grid, hj-reachability; cached by barrax): V > -0.05, so that only states clearly outside it count as not viable
    (grid error does not make a certificate look unsound)."""
    from barrax.verify.kernel import viability_kernel

    kernel = viability_kernel(jax_twin(), shape=(201, 201))
    return np.asarray(kernel.value(np.asarray(s, np.float32))) > -0.05
