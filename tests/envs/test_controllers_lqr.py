"""`barrax.envs.controllers.lqr` and `equilibrium_action`, and CRABS' controller choices (`auto`, `lqr`, an import
path) on shipped and user systems."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.crabs.controllers import safe_controller
from barrax.envs import controllers
from barrax.verify.kernel import lqr_policy


def closed_loop(env, policy, s, steps):
    def step(s, _):
        s = env.dynamics(s, policy(s))
        return s, s

    return jax.lax.scan(step, jnp.asarray(s, jnp.float32), None, steps)[1]


def test_lqr_about_the_origin_brings_the_pendulum_upright_from_its_start():
    env = barrax.make("pendulum-upright")
    traj = closed_loop(env, controllers.lqr(env), env.reset(jax.random.key(0)).s, 200)
    assert not bool(jax.vmap(env.spec.is_unsafe)(traj).any())
    assert float(jnp.abs(traj[-1]).max()) < 1e-3


def test_lqr_about_a_tilted_rest_state_holds_it_with_the_action_that_balances_gravity():
    env = barrax.make("pendulum-tilt")
    s0 = (0.3, 0.0)
    a0 = controllers.equilibrium_action(env, s0)
    np.testing.assert_allclose(env.dynamics(jnp.asarray(s0, jnp.float32), jnp.asarray(a0, jnp.float32)), s0, atol=1e-5)
    assert abs(float(a0[0])) > 0.5  # not the box centre: gravity is balanced
    traj = closed_loop(env, controllers.lqr(env, s0), (0.25, 0.1), 300)
    np.testing.assert_allclose(traj[-1], s0, atol=1e-3)


def test_equilibrium_action_refuses_a_state_no_action_can_hold():
    env = barrax.make("pendulum-upright")  # |u| <= 2 holds the pole only within about 0.41 rad of upright
    with pytest.raises(BarraxError, match=r"state \[1.0, 0.0\] is not an equilibrium"):
        controllers.equilibrium_action(env, (1.0, 0.0))


def test_the_kernel_cross_checks_lqr_is_the_same_controller():
    env = barrax.make("cartpole-move")
    s = jax.random.uniform(jax.random.key(1), (64, 4), minval=-0.2, maxval=0.2)
    old, new = lqr_policy(env, q=[100, 30, 1, 1], r=0.3), controllers.lqr(env, None, np.zeros(1), [100, 30, 1, 1], 0.3)
    np.testing.assert_array_equal(jax.vmap(old)(s), jax.vmap(new)(s))
    np.testing.assert_allclose(new.gain.ravel(), -np.asarray(barrax.crabs.CartPoleLQR().gains), atol=1e-3)


def test_safe_controller_choices_and_their_errors(tmp_path):
    assert isinstance(safe_controller("pendulum-upright"), barrax.crabs.PendulumPD)
    assert isinstance(safe_controller("cartpole-move-mujoco"), barrax.crabs.CartPoleTube)  # the JAX twin's
    assert isinstance(safe_controller("pendulum-upright", "lqr"), controllers.Lqr)
    with pytest.raises(BarraxError, match="sde2d has no shipped safe controller .* set controller to auto"):
        safe_controller("sde2d")
    with pytest.raises(BarraxError, match="unknown controller 'pd'; allowed: auto"):
        safe_controller("pendulum-upright", "pd")
    file = tmp_path / "mine.py"
    file.write_text("import jax.numpy as jnp\n\ndef brake(s):\n    return jnp.clip(-3.0 * s[:1], -2.0, 2.0)\n")
    mine = safe_controller("pendulum-upright", f"{file}:brake")
    np.testing.assert_allclose(mine(jnp.asarray([0.1, 0.0])), [-0.3], rtol=1e-6)
    with pytest.raises(BarraxError, match=f"controller '{file}:nope': '{file}' has no attribute 'nope'"):
        safe_controller("pendulum-upright", f"{file}:nope")


def test_crabs_configs_take_the_controller_and_name_a_bad_lqr_state():
    env_id = f"{Path(__file__).parents[2] / 'examples' / 'double_integrator.py'}:make_continuous"
    cfg = barrax.crabs.preset("quick", env_id)
    with pytest.raises(BarraxError, match="has no shipped safe controller"):
        cfg.validate()
    import dataclasses

    dataclasses.replace(cfg, controller="lqr").validate()
    with pytest.raises(BarraxError, match=r"bad lqr_state \(0.0,\); allowed: 2 finite numbers, one per state of"):
        dataclasses.replace(cfg, controller="lqr", lqr_state=(0.0,)).validate()


@pytest.mark.parametrize("env_id", ["sde2d", "cartpole-balance"])
def test_crabs_refuses_a_stochastic_or_discrete_system_before_any_work(env_id):
    import dataclasses

    cfg = dataclasses.replace(barrax.crabs.preset("quick", env_id), controller="lqr")
    message = "has a diffusion" if env_id == "sde2d" else "needs a continuous action box"
    with pytest.raises(BarraxError, match=message):
        cfg.validate()
    with pytest.raises(BarraxError, match=message):
        barrax.crabs.PretrainConfig(env=env_id, controller="lqr").validate()
