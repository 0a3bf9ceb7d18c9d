"""`barrax.envs.discretised`: a Box-action system seen through a grid of actions (online SVF's discretisation)."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.envs import Discrete, discretised

FILE = Path(__file__).parents[2] / "examples" / "double_integrator.py"
spec = importlib.util.spec_from_file_location("double_integrator_for_discretised", FILE)
assert spec is not None and spec.loader is not None
di = importlib.util.module_from_spec(spec)
spec.loader.exec_module(di)


def test_the_grid_includes_the_bounds_and_steps_are_the_base_systems():
    env = discretised(barrax.make("rocket"), 3)  # a 3-D box, a stochastic system
    assert env.action_space == Discrete(27) and env.spec is barrax.make("rocket").spec and env.id == "rocket"
    grid = np.asarray(env.grid())
    np.testing.assert_array_equal(grid[0], [-20, -20, -20])
    np.testing.assert_array_equal(grid[5], [-20, 0, 20])  # the first dimension varies slowest
    state = env.reset(jax.random.key(0))
    for a in (0, 13, 26):
        mine = jax.jit(env.step)(jax.random.key(a), state, jnp.int32(a))
        base = barrax.make("rocket").step(jax.random.key(a), state, jnp.asarray(grid[a]))
        jax.tree.map(np.testing.assert_array_equal, mine, base)


def test_three_accelerations_of_the_continuous_double_integrator_are_the_discrete_one():
    coarse, discrete = discretised(di.make_continuous(), 3), di.make()
    s = jax.random.uniform(jax.random.key(2), (100, 2), minval=-1.0, maxval=1.0)
    for a in range(3):
        act = jnp.full((100,), a, jnp.int32)
        np.testing.assert_array_equal(jax.vmap(coarse.dynamics)(s, act), jax.vmap(discrete.dynamics)(s, act))


@pytest.mark.parametrize(
    "env_id,per_dim,message",
    [
        ("cartpole-balance", 5, "only a Box action space is discretised; cartpole-balance has Discrete"),
        ("pendulum-upright", 1, "bad box_actions 1; allowed: an integer >= 2"),
        ("uav", 9, "box_actions=9 gives 6561 actions on uav's"),
    ],
)
def test_bad_discretisations_are_named(env_id, per_dim, message):
    with pytest.raises(BarraxError, match=message):
        discretised(barrax.make(env_id), per_dim)


def test_svf_config_discretises_a_box_system_and_refuses_a_bad_grid():
    cfg = barrax.svf.preset("quick", env="pendulum-upright", starts="auto")
    assert cfg.train_env_id == "pendulum-upright"  # no diverse variant: the system's own starts
    assert cfg.system(cfg.env).action_space == Discrete(5)
    import dataclasses

    with pytest.raises(BarraxError, match="bad box_actions 1"):
        dataclasses.replace(cfg, box_actions=1).validate()
    assert barrax.svf.preset("quick").train_env_id == "cartpole-balance-diverse"  # auto: the paper's diverse starts
