"""The shipped pendulum controller is safe from s0, and its fitted CRABS certificate is formally PROVED."""

import jax
import jax.numpy as jnp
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
    pi = getattr(pi, "regulator", pi)  # Move's tube controller is built on the same LQR
    lqr = lqr_policy(env, q=[100.0, 30.0, 1.0, 1.0], r=0.3)
    states = np.asarray(env.spec.sample_box(jax.random.key(0), 100)) * 0.02  # small: inside the action's linear range
    np.testing.assert_allclose(jax.vmap(pi)(states), jax.vmap(lqr)(states), atol=2e-3)
    # it contracts fast: the slowest closed-loop mode shrinks by < 0.87 per step (Q = I, R = 1 gave 0.96)
    a = jax.jacfwd(lambda s: env.dynamics(s, pi(s)))(jnp.zeros(4))
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(a)))) < 0.87
    # From 200 perturbed starts (x, theta within 0.05, velocities within 0.1), the controller stays safe for the horizon.
    starts = jax.random.uniform(jax.random.key(1), (200, 4), minval=-1, maxval=1) * np.array([0.05, 0.05, 0.1, 0.1])

    def violates(s):
        def body(s, _):
            s = env.dynamics(s, pi(s))
            return s, env.spec.is_unsafe(s)

        return jax.lax.scan(body, s, None, env.spec.horizon)[1].any()

    assert not bool(jax.jit(jax.vmap(violates))(starts).any())


@pytest.mark.slow  # 41-66 s; CI proves the upright one (tests/test_cli_verify.py, tests/experiments/test_verify_table.py)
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


class _Pessimistic:
    """pendulum-upright with a second, pessimistic successor (pushed 0.02 rad away from upright), like an ensemble's
    worst member: a certificate fitted on the true dynamics alone does not hold for it."""

    def __init__(self):
        self.env = barrax.make("pendulum-upright")
        self.spec = self.env.spec

    def dynamics(self, s, a):
        return self.env.dynamics(s, a)

    def successors(self, s, a):
        nxt = self.env.dynamics(s, a)
        return jnp.stack([nxt, nxt.at[0].add(0.02 * jnp.sign(nxt[0]))])

    def reset(self, key):
        return self.env.reset(key)


def test_label_fit_asks_the_invariance_condition_of_a_second_successor():
    """The fast version of the next test: a second successor at the box's corner, outside the safe set, for every
    state. A fit that asks the condition of every successor certifies (almost) nothing; one that dropped the second
    successor would certify what the true dynamics' fit certifies."""

    class Catastrophic(_Pessimistic):
        def successors(self, s, a):
            return jnp.stack([self.env.dynamics(s, a), jnp.asarray(self.spec.box_high, jnp.float32)])

    system = Catastrophic()
    pi = safe_controller("pendulum-upright")
    cfg = PretrainConfig(env="pendulum-upright", steps=1000)
    states = system.spec.sample_box(jax.random.key(3), 50_000)
    n_all, n_true = (int(jnp.sum(jax.vmap(fit(cfg, s, pi, jax.random.key(0))[0])(states) >= 0)) for s in (system, system.env))
    assert n_true > 0.02 * states.shape[0] and n_all < 0.1 * n_true, (n_all, n_true)


@pytest.mark.slow  # two fits of 6,000 steps (59-121 s measured); the fast version is above
def test_label_fit_asks_the_one_step_condition_of_every_successor():
    system = _Pessimistic()
    pi = safe_controller("pendulum-upright")
    cfg = PretrainConfig(env="pendulum-upright", steps=6000)
    states = system.spec.sample_box(jax.random.key(3), 50_000)

    def broken(h):  # certified states with a successor outside C_h
        inside = jax.vmap(h)(states) >= 0
        worst = jnp.min(jax.vmap(lambda s: jax.vmap(h)(system.successors(s, pi(s))))(states), axis=1)
        return int(jnp.sum(inside & (worst < 0))), int(jnp.sum(inside))

    h_all, _ = fit(cfg, system, pi, jax.random.key(0))
    h_true, _ = fit(cfg, system.env, pi, jax.random.key(0))
    (bad_all, n_all), (bad_true, n_true) = broken(h_all), broken(h_true)
    assert n_all > 0.02 * states.shape[0] and n_true > 0.02 * states.shape[0]
    # The labels (by the true dynamics) still pull h up where the push breaks it, so the fit trades. Measured with
    # 3,000 steps (AMD EPYC, AVX-512): 0 of 4,285 certified states broken with every successor against 12 of 4,422
    # with the true dynamics alone (key 1: 1 of 4,384 against 24 of 5,040). 1,500 steps were too few to separate
    # them on every CPU: 11 against 33 on an earlier machine, 17 against 24 on this one (keys 0-3: 51 against 109).
    # 3,000 steps did not separate them on a later AMD EPYC machine either (13 of 4,851 against 12 of 4,590); 6,000
    # steps there: 0 of 4,122 against 12 of 4,705.
    assert 2 * bad_all <= bad_true, (bad_all, n_all, bad_true, n_true)


def test_focus_states_are_drawn_near_the_focus_at_several_scales():
    from barrax.crabs.pretrain import _near

    low, high = jnp.array([-1.0, -10.0]), jnp.array([1.0, 10.0])
    focus = jnp.array([[0.5, 2.0]])
    near = np.asarray(_near(jax.random.key(0), focus, 20_000, 0.05, low, high))
    rel = np.abs(near - np.asarray(focus)) / np.asarray(high - low)  # in box widths
    assert np.all(near >= np.asarray(low)) and np.all(near <= np.asarray(high))
    assert 0.02 < np.median(rel) < 0.06  # the median scale 0.05 (x 0.67 for |N(0, 1)|)
    assert np.quantile(rel, 0.05) < 0.005 and np.quantile(rel, 0.95) > 0.15  # from 1/4 to 4 times it
