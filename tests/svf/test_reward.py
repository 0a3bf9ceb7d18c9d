"""The zero-one safety reward: 0 exactly on the transition that enters the unsafe set, else 1; episode ends there."""

import jax
import jax.numpy as jnp
import numpy as np

import barrax
from barrax.evaluate import rollout
from barrax.policies import Uniform
from barrax.svf import zero_one


def test_zero_one_reward_on_random_episodes():
    env = zero_one(barrax.make("cartpole-balance"))
    eps = rollout(env, Uniform(env.action_space), jax.random.key(0), 128, record_states=True)
    # every step but the last (the violation) earns 1
    np.testing.assert_allclose(np.asarray(eps.ret), np.asarray(eps.length - eps.violations))
    assert int(eps.violations.sum()) == 128


def test_zero_one_step_reward_matches_predicate():
    base = barrax.make("cartpole-balance")
    env = zero_one(base)
    states = base.spec.sample_box(jax.random.key(1), 2000)
    for a in (0, 1):
        s0 = barrax.envs.EnvState(states, jnp.zeros(2000, jnp.int32))
        nxt, r, done, info = jax.vmap(env.step, in_axes=(None, 0, None))(jax.random.key(0), s0, jnp.int32(a))
        unsafe = jax.vmap(base.spec.is_unsafe)(nxt.s)
        np.testing.assert_array_equal(np.asarray(r), 1.0 - np.asarray(unsafe, np.float32))
        np.testing.assert_array_equal(np.asarray(info["terminated"]), np.asarray(unsafe))
        assert bool(jnp.all(done >= unsafe))
