"""The initial-data noise of each shipped controller keeps it safe on the true dynamics (more noise does not on Move),
and Move's tube controller keeps its tube invariant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax.crabs import explore, lyapunov
from barrax.crabs.controllers import safe_controller, safe_noise
from barrax.crabs.cotrain import _noisy_controller
from barrax.envs import make_jax


def _violations(env_id: str, noise: float, n: int = 100) -> int:
    env = make_jax(env_id)
    low, high = jnp.asarray(env.action_space.low), jnp.asarray(env.action_space.high)
    act = _noisy_controller(safe_controller(env_id), low, high, noise)
    return int(explore.episodes(env, act, None, jax.random.key(0), n).violations)


@pytest.mark.parametrize("env_id", ["pendulum-upright", "pendulum-tilt", "cartpole-move", "cartpole-swing"])
def test_initial_data_noise_is_safe(env_id):
    assert _violations(env_id, safe_noise(env_id)) == 0


def test_move_keeps_the_smaller_noise():
    assert safe_noise("cartpole-move") == safe_noise("cartpole-move-mujoco") == 0.2
    assert _violations("cartpole-move", 0.4) >= 1  # 57 of 100 episodes with this key (0.3: none)


def _tube_lyapunov(env):
    """P of `lyapunov.shape`'s recipe for the LQR's closed loop on the true dynamics, linearised at the origin."""
    regulator = safe_controller("cartpole-move").regulator
    a = np.asarray(jax.jacfwd(lambda s: env.dynamics(s, regulator(s)))(jnp.zeros(4)), np.float64)
    rho = np.max(np.abs(np.linalg.eigvals(a)))
    q = np.diag((2 / (np.asarray(env.spec.box_high) - np.asarray(env.spec.box_low))) ** 2)
    return lyapunov.lyapunov_matrix(a, rho + 0.5 * (1 - rho), q)


def test_move_tube_controller_regulates_to_the_p_nearest_point_of_its_segment():
    env = make_jax("cartpole-move")
    pi = safe_controller("cartpole-move")
    p = _tube_lyapunov(env)
    np.testing.assert_allclose(pi.weights, p[:, 0] / p[0, 0], atol=1e-3)
    # at rest anywhere on the segment the closed loop acts as at the origin (the dynamics do not depend on x); the
    # LQR pushes the cart back instead
    origin = env.dynamics(jnp.zeros(4), pi(jnp.zeros(4)))
    for x in (-0.6, -0.3, 0.3, 0.6):
        s = jnp.asarray([x, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(env.dynamics(s, pi(s)) - s, origin, atol=1e-5)
    assert float(pi.regulator(jnp.asarray([0.3, 0.0, 0.0, 0.0]))[0]) > 1.0


def test_move_tube_is_invariant_on_the_true_dynamics():
    """The tube {min_t (s - t e_x)' P (s - t e_x) <= c} around |x| <= 0.6 at c = 0.5 reaches |x| = 0.67 and every state
    of it stays inside under the controller; the regulator (the LQR) takes some of them out."""
    env = make_jax("cartpole-move")
    pi = safe_controller("cartpole-move")
    s0 = jnp.zeros(4)
    tube = lyapunov.Quadratic(
        jnp.asarray(_tube_lyapunov(env), jnp.float32), s0, s0, jnp.asarray(0.5), 8.0, env.spec.margin,
        half_length=jnp.asarray(0.6),
    )  # fmt: skip
    s = tube.sample(jax.random.key(0), 50_000)
    v = jax.vmap(tube.value)(s)
    assert float(jnp.max(jnp.abs(s[:, 0]))) > 0.66 and bool(jnp.all(v <= 0.5 * (1 + 1e-5)))

    def ratio(policy):
        nxt = jax.vmap(lambda s: env.dynamics(s, policy(s)))(s)
        return jax.vmap(tube.value)(nxt) / 0.5

    assert float(jnp.max(ratio(pi))) < 0.98
    assert float(jnp.max(ratio(pi.regulator))) > 1.0
    assert not bool(jnp.any(jax.vmap(env.spec.is_unsafe)(s)))
