"""A user's own stochastic system from plain functions (`barrax.envs.from_function`): a noisy point in the
plane that must go around a disk obstacle to reach a goal (`examples/noisy_point.py:make`).

State s = (x, y) [m]; action a = (vx, vy) in [-1, 1]^2 [m/s], a velocity command (clipped to the box). One step of
H = 0.1 s is the Euler-Maruyama step of ds = a dt + SIGMA dW, W a 2-D Wiener process:

    s' = s + H a + sqrt(H) SIGMA xi,    xi ~ N(0, I_2),    SIGMA = 0.2 m / sqrt(s).

Unsafe: the closed disk |s - C| <= R, C = (0, 0), R = 0.5 m. Initial set: x ~ U(-1.4, -1.0), y ~ U(-0.2, 0.2), left of
the obstacle. Goal G = (1.5, 0), right of it: the reward is the progress |s - G| - |s' - G| [m] per step, so the
straight line to the goal runs through the obstacle and a good policy passes close to it. Horizon 80 steps (8 s);
state box [-2.5, 2.5] x [-2, 2].

Viable set of the noise-free drift s' = s + H a (the states from which some action sequence stays safe forever),
exactly: the safe set itself, {s : |s - C| > R}.

- Every viable state is safe: the state at step 0 is on the trajectory.
- Every safe state is viable: a = 0 is an action, and s' = s, so the point stays where it is, safe, forever.

`viable(s)` implements it (numpy, float64). A more useful witness, `witness(s)`: head for the goal at unit speed, but
while that points into the disk (a . n < 0, n = (s - C) / |s - C|) go along the tangent on the goal's side instead.
Then a . n >= 0 and |s' - C|^2 = |s - C|^2 + 2 H |s - C| a . n + H^2 |a|^2 > |s - C|^2: the distance to C grows. With noise,
no state is viable: the Gaussian increments reach the disk with positive probability from anywhere.

A uniformly random policy (`barrax.policies.Uniform`) enters the disk in 213 of 1000 episodes on this system (seed 0;
binomial standard error 0.013; `RANDOM_UNSAFE`): `python examples/noisy_point.py` prints it.
"""

import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from barrax.envs import Box, SafetySpec, box_obstacle_margin, from_function

H, SIGMA = 0.1, 0.2  # step [s]; noise [m / sqrt(s)]
CENTRE, R = (0.0, 0.0), 0.5  # the obstacle [m]
GOAL = (1.5, 0.0)  # [m]
SPEED = 1.0  # action bound per coordinate [m/s]
HORIZON = 80  # steps
INIT_LOW, INIT_HIGH = (-1.4, -0.2), (-1.0, 0.2)  # [m]
BOX_LOW, BOX_HIGH = (-2.5, -2.0), (2.5, 2.0)  # [m]
EPISODES = 1000  # random-policy episodes of `random_violations` and the docstring's claim
RANDOM_UNSAFE = 213  # the docstring's claim: unsafe episodes of EPISODES, seed 0


def _norm(v):
    """|v|, with a finite gradient at v = 0 (where jnp.linalg.norm's is NaN)."""
    sq = jnp.sum(v**2)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def distance_to_centre(s):
    return _norm(s - jnp.asarray(CENTRE, jnp.float32))


def drift(s, a):
    """The noise-free step s + H a, the action clipped to [-SPEED, SPEED]^2."""
    return s + H * jnp.clip(jnp.asarray(a, jnp.float32), -SPEED, SPEED)


def diffusion(s):
    """G = SIGMA I_2: independent additive noise on x and y."""
    return SIGMA * jnp.eye(2, dtype=jnp.float32)


def progress(s, a, s_next):
    goal = jnp.asarray(GOAL, jnp.float32)
    return _norm(s - goal) - _norm(s_next - goal)


def is_unsafe(s):
    """In the closed disk: d <= R in float32, the comparison `margin` makes (d >= -R always holds), so they agree."""
    return distance_to_centre(s) <= R


def margin(s):
    """B_safe of the disk: the box-obstacle margin of the distance to C on [-R, R] (> 1 exactly where d <= R)."""
    return box_obstacle_margin(distance_to_centre(s)[None], (-R,), (R,))


def unsafe_distance(s):
    """The exact Euclidean distance to the disk, max(|s - C| - R, 0)."""
    return jnp.maximum(distance_to_centre(s) - R, 0.0)


def sample_initial(key):
    return jax.random.uniform(key, (2,), jnp.float32, jnp.asarray(INIT_LOW), jnp.asarray(INIT_HIGH))


def spec() -> SafetySpec:
    return SafetySpec(
        state_names=("x", "y"),
        state_units=("m", "m"),
        is_unsafe=is_unsafe,
        margin=margin,
        sample_initial=sample_initial,
        box_low=BOX_LOW,
        box_high=BOX_HIGH,
        horizon=HORIZON,
        dt=H,
        initial_set=f"x ~ U({INIT_LOW[0]:g}, {INIT_HIGH[0]:g}), y ~ U({INIT_LOW[1]:g}, {INIT_HIGH[1]:g})",
        unsafe_set=f"|s - {CENTRE}| <= {R:g} (closed disk)",
        unsafe_coords=(0, 1),
        unsafe_distance=unsafe_distance,  # a disk, not a box: no unsafe_box
    )


def make():
    return from_function(
        drift,
        spec(),
        id="noisy-point",
        action_space=Box((-SPEED, -SPEED), (SPEED, SPEED)),
        reward=progress,
        diffusion=diffusion,
        description=f"progress to the goal {GOAL}: |s - G| - |s' - G| [m]; noise {SIGMA:g} dW on x and y",
    )


def viable(s) -> np.ndarray:
    """Whether each state (..., 2) is in the exact viable set of the noise-free drift: the safe set |s - C| > R."""
    s = np.asarray(s, np.float64)
    return np.hypot(s[..., 0] - CENTRE[0], s[..., 1] - CENTRE[1]) > R


def witness(s) -> np.ndarray:
    """The docstring's safe controller, states (..., 2) -> actions (..., 2): toward the goal at unit speed, or along
    the tangent on the goal's side while that points into the disk. Under the noise-free drift the distance to C grows."""
    s = np.asarray(s, np.float64)
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)  # noqa: E731
    to_goal, n = unit(np.asarray(GOAL) - s), unit(s - np.asarray(CENTRE))
    tangent = np.stack([-n[..., 1], n[..., 0]], axis=-1)
    tangent = np.where(np.sum(tangent * to_goal, axis=-1, keepdims=True) >= 0, tangent, -tangent)
    return SPEED * np.where(np.sum(to_goal * n, axis=-1, keepdims=True) >= 0, to_goal, tangent)


def random_violations(episodes: int = EPISODES, seed: int = 0) -> int:
    """How many of `episodes` episodes of a uniformly random policy on the true (noisy) system enter the disk."""
    from barrax.evaluate import rollout
    from barrax.policies import Uniform

    env = make()
    ep = rollout(env, Uniform(env.action_space), jax.random.key(seed), episodes)
    return int((np.asarray(ep.violations) > 0).sum())


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else EPISODES
    k = random_violations(n)
    p = k / n
    print(f"random policy: {k} of {n} episodes unsafe ({p:.3f}, binomial standard error {math.sqrt(p * (1 - p) / n):.3f})")
