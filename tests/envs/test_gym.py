"""Gymnasium adapters: env_checker, info keys, black-box systems with safety predicates."""

import gymnasium
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import barrax
from barrax.envs import GymSystem, SafeEnv, SafetyWrapper
from barrax.envs.mujoco import hopper_unsafe, walker2d_unsafe

JAX_IDS = [i for i in barrax.envs.env_ids() if isinstance(barrax.make(i), SafeEnv)]


@pytest.mark.parametrize("env_id", JAX_IDS)
def test_jax_env_passes_gymnasium_env_checker(env_id):
    env = barrax.gym.make(env_id)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert info == {"unsafe": False, "cost": 0.0}
    obs2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)


def test_jax_gym_env_reports_violation_and_cost():
    env = barrax.gym.make("cartpole-balance")
    env.reset(seed=0)
    steps = 0
    while steps < 500:
        _, _, terminated, truncated, info = env.step(1)  # always push right: the pole falls
        steps += 1
        assert set(info) == {"unsafe", "cost"}
        if terminated:
            assert info["unsafe"] and info["cost"] == 1.0
            break
    assert terminated and steps < 100


@pytest.mark.parametrize("system_id", ["hopper", "walker2d"])
def test_mujoco_systems_are_black_box_gym_envs_with_predicate(system_id):
    system = barrax.make(system_id)
    assert isinstance(system, GymSystem)
    env = barrax.gym.make(system_id)
    assert env.observation_space.shape == (system.obs_dim,)
    assert env.action_space.shape == (system.action_dim,)
    obs, info = env.reset(seed=0)
    assert info["unsafe"] is False
    rng = np.random.default_rng(0)
    for _ in range(system.horizon):
        obs, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, system.action_dim).astype(np.float32))
        assert info["unsafe"] == bool(system.is_unsafe(obs))
        if terminated or truncated:
            break
    assert terminated and info["unsafe"] and info["cost"] == 1.0  # random actions make both fall


def test_hopper_and_walker_predicates():
    ok = np.zeros(11, np.float32)
    ok[0] = 1.2
    assert not bool(hopper_unsafe(ok))
    for i, v in [(0, 0.7), (1, 0.2), (1, -0.25), (5, 100.0), (10, -101.0)]:
        bad = ok.copy()
        bad[i] = v
        assert bool(hopper_unsafe(bad)), (i, v)
    w = np.zeros(17, np.float32)
    w[0] = 1.25
    assert not bool(walker2d_unsafe(w))
    for i, v in [(0, 0.8), (0, 2.0), (1, 1.0), (1, -1.2)]:
        bad = w.copy()
        bad[i] = v
        assert bool(walker2d_unsafe(bad)), (i, v)
    batch = np.stack([ok, ok])
    batch[1, 0] = 0.1
    np.testing.assert_array_equal(np.asarray(hopper_unsafe(batch)), [False, True])


def test_safety_wrapper_on_any_gymnasium_env():
    env = SafetyWrapper(gymnasium.make("CartPole-v1"), lambda obs: jnp.abs(obs[0]) > 0.05)
    env.reset(seed=0)
    for _ in range(200):
        _, _, terminated, _, info = env.step(1)
        if terminated:
            break
    assert info["unsafe"] and terminated
