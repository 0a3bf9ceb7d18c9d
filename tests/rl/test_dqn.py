"""DQN learns known values on a probe system, bootstraps through time limits, is deterministic, compiles once."""

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax.envs import Discrete, SafeEnv, SafetySpec
from barrax.envs._spaces import Box
from barrax.rl import DQN, DQNConfig
from barrax.svf import zero_one


@dataclass(frozen=True)
class Probe(SafeEnv):
    """Action 0 keeps the state, action 1 jumps into the unsafe set. With the zero-one reward and gamma = 0.9,
    Q*(s, 0) = 1/(1 - gamma) = 10 (the horizon truncates, it does not terminate) and Q*(s, 1) = 0."""

    def dynamics(self, s, a):
        return jnp.where(a == 1, jnp.full_like(s, 2.0), s)

    def reward(self, s, a, s_next):
        return jnp.ones((), jnp.float32)


def probe() -> Probe:
    spec = SafetySpec(
        state_names=("s",),
        is_unsafe=lambda s: jnp.abs(s[0]) > 1.0,
        margin=lambda s: jnp.abs(s[0]),
        sample_initial=lambda k: jax.random.uniform(k, (1,), jnp.float32, -0.5, 0.5),
        box_low=(-1.5,),
        box_high=(1.5,),
        horizon=20,
        dt=1.0,
        initial_set="U(-0.5, 0.5)",
        unsafe_set="|s| > 1",
    )
    return Probe(id="probe", spec=spec, action_space=Discrete(2), observation_space=Box((-3.0,), (3.0,)))


CONFIG = DQNConfig(
    total_steps=40_000,
    num_envs=10,
    learning_rate=1e-3,
    buffer_size=5_000,
    gamma=0.9,
    target_update_every=100,
    batch_size=64,
    exploration_fraction=0.5,
    learning_starts=1_000,
    hidden=(32, 32),
    chunk_steps=20_000,
)


def train(config, seed=0):
    dqn = DQN(zero_one(probe()), config)
    state = dqn.init(jax.random.key(seed))
    run = eqx.filter_jit(lambda st: dqn.run_chunk(st, config.chunk_iterations))
    for _ in range(config.iterations // config.chunk_iterations):
        state, metrics = run(state)
    return dqn, state, metrics


@pytest.mark.parametrize("bounded,heads", [(False, 1), (True, 1), (True, 2)])
def test_learns_probe_values_and_bootstraps_through_the_time_limit(bounded, heads):
    from dataclasses import replace

    dqn, state, _ = train(replace(CONFIG, bounded=bounded, heads=heads))
    obs = jnp.linspace(-0.5, 0.5, 11)[:, None]
    q = np.asarray(jax.vmap(state.params)(obs))
    assert np.all(q[:, 0] > 9.5), q[:, 0]  # truncation treated as termination would give about 8
    assert np.all(q[:, 1] < 0.5), q[:, 1]
    assert dqn.traces == 1  # the chunk function compiled once over both chunks


def test_counts_training_violations_and_episodes():
    dqn, state, m = train(CONFIG)
    # the last chunk runs at epsilon ~ 0.05: violations are the exploratory jumps, every episode ends in one or at 20
    assert int(m["episodes"]) > 0 and 0 < int(m["violations"]) <= int(m["episodes"])
    assert int(state.step) == CONFIG.total_steps


def test_same_seed_same_result_other_seed_differs():
    from dataclasses import replace

    cfg = replace(CONFIG, total_steps=4_000, chunk_steps=4_000)
    a = jax.tree.leaves(eqx.filter(train(cfg, 0)[1].params, eqx.is_array))
    b = jax.tree.leaves(eqx.filter(train(cfg, 0)[1].params, eqx.is_array))
    c = jax.tree.leaves(eqx.filter(train(cfg, 1)[1].params, eqx.is_array))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_bad_configs_are_rejected():
    from dataclasses import replace

    from barrax import BarraxError

    with pytest.raises(BarraxError, match="buffer_size=5005"):
        DQN(zero_one(probe()), replace(CONFIG, buffer_size=5005))
    with pytest.raises(BarraxError, match="heads=0"):
        DQN(zero_one(probe()), replace(CONFIG, heads=0))
    with pytest.raises(BarraxError, match="discrete actions"):
        import barrax

        DQN(barrax.make("pendulum-upright"), CONFIG)


def test_q_is_the_minimum_of_the_heads():
    from dataclasses import replace

    from barrax.rl import QNetwork

    q = QNetwork(1, 2, replace(CONFIG, heads=3), key=jax.random.key(0))
    obs = jnp.linspace(-1, 1, 7)[:, None]
    heads = jax.vmap(q.head_values)(obs)
    assert heads.shape == (7, 3, 2)
    np.testing.assert_allclose(np.asarray(jax.vmap(q)(obs)), np.asarray(heads.min(axis=1)))
