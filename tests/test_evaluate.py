"""Vmapped rollouts agree with a step loop on the same system, count what they claim, and reject NaN dynamics."""

from dataclasses import dataclass

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax.envs import EnvState, SafetyWrapper
from barrax.envs.cartpole import CartPole
from barrax.evaluate import rollout, rollout_gym, summarize
from barrax.filters import ShieldWrapper, ValueThresholdFilter
from barrax.policies import BangBang, Uniform


def test_rollout_matches_a_python_step_loop():
    env = barrax.make("cartpole-balance")
    init = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 16)).s
    eps = rollout(env, BangBang(period=40), jax.random.key(1), 16, initial_states=init)
    step = jax.jit(env.step)
    for i in range(16):
        state, length, ret = EnvState(init[i], jnp.int32(0)), 0, 0.0
        while True:
            a = jnp.int32(0 if length % 40 < 20 else 1)
            state, r, done, info = step(jax.random.key(0), state, a)
            length += 1
            ret += float(r)
            if bool(done):
                break
        assert int(eps.length[i]) == length
        assert float(eps.ret[i]) == pytest.approx(ret)
        assert int(eps.violations[i]) == int(bool(info["unsafe"]))


def test_rollout_counts_violations_and_full_episodes():
    env = barrax.make("cartpole-balance")
    eps = rollout(env, Uniform(env.action_space), jax.random.key(0), 256)
    s = summarize(eps, env.spec.horizon, env.id)
    # every episode of a random policy on CartPole ends in a violation, well before 500 steps
    assert s["violations"] == 256 and s["unsafe_episode_fraction"] == 1.0
    assert 10 < s["length_mean"] < 60 and s["passthrough"] == 1.0
    np.testing.assert_array_equal(np.asarray(eps.violations), 1)


def test_filter_interventions_are_counted():
    class Critic:  # plain critic: prefers action 1 with value 10, action 0 has value 0
        def q_value(self, obs, a):
            return jnp.where(a == 1, 10.0, 0.0)

        def safe_action(self, obs):
            return jnp.int32(1)

    env = barrax.make("cartpole-balance")
    flt = ValueThresholdFilter(Critic(), 5.0, env.action_space)
    eps = rollout(env, BangBang(period=1000), jax.random.key(0), 8, flt)  # nominal is always 0: always replaced
    np.testing.assert_array_equal(np.asarray(eps.interventions), np.asarray(eps.length))
    assert summarize(eps, 500)["passthrough"] == 0.0


@dataclass(frozen=True)
class _NanCartPole(CartPole):
    def dynamics(self, s, a):
        return jnp.where(s[0] > 0, jnp.nan, super().dynamics(s, a))


def test_nan_dynamics_give_a_clear_error():
    base = barrax.make("cartpole-balance")
    env = _NanCartPole(
        id="nan-cartpole", spec=base.spec, action_space=base.action_space, observation_space=base.observation_space
    )
    eps = rollout(env, Uniform(env.action_space), jax.random.key(0), 32)
    with pytest.raises(barrax.BarraxError, match="nan-cartpole produced NaN"):
        summarize(eps, 500, env.id)


_TRACES = []


class _CountingUniform(eqx.Module):
    space: object = eqx.field(static=True)

    def __call__(self, key, obs, t):
        _TRACES.append(1)
        return self.space.sample(key)


def test_rollout_compiles_once_for_new_policy_and_filter_objects():
    env = barrax.make("cartpole-balance")
    q = barrax.rl.QNetwork(4, 2, barrax.rl.DQNConfig(), key=jax.random.key(0))
    rollout(env, _CountingUniform(env.action_space), jax.random.key(0), 64, ValueThresholdFilter(q, 50.0, env.action_space))
    traced = len(_TRACES)
    assert traced >= 1
    for seed in range(1, 4):  # new policy objects, new network weights, same structure: no retrace
        q = barrax.rl.QNetwork(4, 2, barrax.rl.DQNConfig(), key=jax.random.key(seed))
        rollout(
            env, _CountingUniform(env.action_space), jax.random.key(seed), 64, ValueThresholdFilter(q, 50.0, env.action_space)
        )
    assert len(_TRACES) == traced


def test_rollout_gym_on_gymnasium_cartpole_with_shield():
    class Critic:
        def q_value(self, obs, a):
            return jnp.float32(0.0)  # never passes: the filter always takes the safe action

        def safe_action(self, obs):
            return jnp.where(obs[2] + 0.5 * obs[3] > 0, 1, 0).astype(jnp.int32)  # a stabilising feedback

    env = ShieldWrapper(
        SafetyWrapper(gymnasium.make("CartPole-v1"), barrax.make("cartpole-balance").spec.is_unsafe),
        ValueThresholdFilter(Critic(), 1.0, barrax.make("cartpole-balance").action_space),
    )
    eps = rollout_gym(env, Uniform(barrax.make("cartpole-balance").action_space), 3, seed=0)
    s = summarize(eps, 500)
    assert s["passthrough"] == 0.0 and env.interventions == env.steps == int(s["steps"])
    assert s["length_mean"] > 100


def test_recording_states_does_not_change_the_episodes():
    env = barrax.make("cartpole-balance")
    a = rollout(env, Uniform(env.action_space), jax.random.key(3), 64)
    b = rollout(env, Uniform(env.action_space), jax.random.key(3), 64, record_states=True)
    np.testing.assert_array_equal(np.asarray(a.length), np.asarray(b.length))
    np.testing.assert_array_equal(np.asarray(b.alive.sum(1)), np.asarray(b.length))
    assert b.states.shape == (64, env.spec.horizon, 4)
