"""The shipped pendulum controller is safe from s0, and its fitted CRABS certificate is formally PROVED."""

import jax
import numpy as np
import pytest

import barrax
from barrax.crabs import PretrainConfig, fit, safe_controller
from barrax.evaluate import rollout, summarize
from barrax.policies import Deterministic
from barrax.verify import ClosedLoop, prove, refute


@pytest.mark.parametrize("env_id", ["pendulum-upright", "pendulum-tilt", "cartpole-move", "cartpole-swing"])
def test_shipped_controller_is_safe_from_the_start_state(env_id):
    env = barrax.make(env_id)
    s = summarize(rollout(env, Deterministic(safe_controller(env_id)), jax.random.key(0), 1), env.spec.horizon)
    assert s["violations"] == 0 and s["length_mean"] == env.spec.horizon


@pytest.mark.parametrize("env_id", ["cartpole-move", "cartpole-swing"])
def test_cartpole_controller_is_the_documented_lqr_and_robust_near_the_start(env_id):
    from barrax.verify.kernel import lqr_policy

    env = barrax.make(env_id)
    pi = safe_controller(env_id)
    lqr = lqr_policy(env, q=[1.0, 1.0, 1.0, 1.0], r=1.0)
    states = np.asarray(env.spec.sample_box(jax.random.key(0), 100)) * 0.02  # small: inside the action's linear range
    np.testing.assert_allclose(jax.vmap(pi)(states), jax.vmap(lqr)(states), atol=2e-3)
    # From 200 perturbed starts (x, theta within 0.05, velocities within 0.1), the controller stays safe for the horizon.
    starts = jax.random.uniform(jax.random.key(1), (200, 4), minval=-1, maxval=1) * np.array([0.05, 0.05, 0.1, 0.1])

    def violates(s):
        def body(s, _):
            s = env.dynamics(s, pi(s))
            return s, env.spec.is_unsafe(s)

        return jax.lax.scan(body, s, None, env.spec.horizon)[1].any()

    assert not bool(jax.jit(jax.vmap(violates))(starts).any())


def test_tilt_certificate_is_proved_and_contains_the_start_state():
    env = barrax.make("pendulum-tilt")
    pi = safe_controller("pendulum-tilt")
    h, rows = fit(PretrainConfig(env="pendulum-tilt", steps=3000), env, pi, jax.random.key(0))
    assert float(h(h.s0)) > 0
    loop = ClosedLoop(h, env.dynamics, env.spec.margin, env.spec.box_low, env.spec.box_high, 1.0, policy=pi)
    assert len(refute(loop, jax.random.key(1), 100_000)) == 0
    result = prove(loop, budget=240)
    assert result.status == "PROVED", result.summary()
    # The certified set is not trivial: a sizeable part of the box.
    states = env.spec.sample_box(jax.random.key(2), 20_000)
    assert float(np.mean(np.asarray(jax.vmap(h)(states)) >= 0)) > 0.05


def test_unknown_env_has_no_controller():
    with pytest.raises(barrax.BarraxError, match="cartpole-balance"):
        safe_controller("cartpole-balance")
