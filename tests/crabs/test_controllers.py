"""The initial-data noise of each shipped controller keeps it safe on the true dynamics; more noise does not on Move."""

import jax
import jax.numpy as jnp
import pytest

from barrax.crabs import explore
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


def test_move_needs_the_smaller_noise():
    assert safe_noise("cartpole-move") == safe_noise("cartpole-move-mujoco") == 0.2
    assert _violations("cartpole-move", 0.3) >= 1  # 1 of 100 episodes with this key
