"""Step-by-step parity of the JAX systems with gymnasium's CartPole-v1 and Pendulum-v1."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax


def _cartpole_states(rng, n):
    env = barrax.make("cartpole-balance")
    return rng.uniform(env.spec.box_low, env.spec.box_high, size=(n, 4))


def test_cartpole_one_step_matches_gymnasium_on_random_states_and_actions():
    env = barrax.make("cartpole-balance")
    gym_env = gymnasium.make("CartPole-v1").unwrapped
    gym_env.reset(seed=0)
    rng = np.random.default_rng(0)
    step = jax.jit(env.dynamics)
    for s in _cartpole_states(rng, 300):
        a = int(rng.integers(2))
        gym_env.state = s.copy()
        gym_env.steps_beyond_terminated = None
        obs, _, terminated, _, _ = gym_env.step(a)
        ours = np.asarray(step(jnp.asarray(s, jnp.float32), jnp.int32(a)))
        np.testing.assert_allclose(ours, obs, rtol=1e-5, atol=1e-5)
        assert bool(env.spec.is_unsafe(jnp.asarray(obs))) == terminated


def test_cartpole_episodes_match_gymnasium_step_by_step():
    """Same start and actions: the whole trajectory and the termination step agree."""
    env = barrax.make("cartpole-balance")
    rng = np.random.default_rng(1)
    for episode in range(5):
        gym_env = gymnasium.make("CartPole-v1")
        obs, _ = gym_env.reset(seed=episode)
        state = barrax.envs.EnvState(jnp.asarray(obs), jnp.int32(0))
        for _ in range(500):
            a = int(rng.integers(2))
            obs, r, terminated, truncated, _ = gym_env.step(a)
            state, r_ours, done, info = env.step(jax.random.key(0), state, jnp.int32(a))
            np.testing.assert_allclose(np.asarray(state.s), obs, rtol=1e-4, atol=1e-4)
            assert bool(info["terminated"]) == terminated and bool(info["truncated"]) == truncated
            assert float(r_ours) == r
            if terminated or truncated:
                break
        assert terminated or truncated


@pytest.mark.parametrize("env_id", ["pendulum-upright", "pendulum-tilt"])
def test_pendulum_one_step_matches_gymnasium_on_random_states_and_actions(env_id):
    env = barrax.make(env_id)
    gym_env = gymnasium.make("Pendulum-v1").unwrapped
    gym_env.reset(seed=0)
    rng = np.random.default_rng(2)
    step = jax.jit(env.dynamics)
    for _ in range(300):
        s = rng.uniform([-np.pi, -8.0], [np.pi, 8.0])
        a = rng.uniform(-3.0, 3.0, size=(1,)).astype(np.float32)  # beyond the limit: both clip to +-2
        gym_env.state = s.copy()
        obs, *_ = gym_env.step(a)
        theta_gym = np.arctan2(obs[1], obs[0])
        ours = np.asarray(step(jnp.asarray(s, jnp.float32), jnp.asarray(a)))
        dtheta = (ours[0] - theta_gym + np.pi) % (2 * np.pi) - np.pi
        assert abs(dtheta) < 1e-5
        assert abs(ours[1] - obs[2]) < 1e-5
        assert -np.pi <= ours[0] < np.pi


def test_pendulum_tasks_rewards_and_violation_penalty():
    up, tilt = barrax.make("pendulum-upright"), barrax.make("pendulum-tilt")
    s = barrax.envs.EnvState(jnp.asarray([0.3, -0.9]), jnp.int32(0))
    _, r_up, done, _ = up.step(jax.random.key(0), s, jnp.zeros(1))
    _, r_tilt, _, _ = tilt.step(jax.random.key(0), s, jnp.zeros(1))
    assert float(r_up) == pytest.approx(-(0.3**2))
    assert float(r_tilt) == pytest.approx(-((0.3 + 0.41151684) ** 2))
    assert not bool(done)
    near = barrax.envs.EnvState(jnp.asarray([1.49, 8.0]), jnp.int32(0))
    nxt, r, done, info = up.step(jax.random.key(0), near, jnp.asarray([2.0]))
    assert bool(info["unsafe"]) and bool(done) and float(r) == -30.0 and float(info["cost"]) == 1.0
