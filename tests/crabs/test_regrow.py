"""`CrabsConfig.reshape`: each epoch a larger Lyapunov certificate for the new actor is tried, and Algorithm 1 must
accept it; a smaller one is not tried, and an actor whose loop has no stable fixed point gives no candidate."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax.crabs import cotrain, lyapunov, mala
from barrax.crabs.certificate import Barrier
from barrax.crabs.certify import BarrierConfig
from barrax.envs import make_jax

A = jnp.array([[0.95, 0.04], [-0.1, 0.9]])  # a stable closed loop on pendulum-upright's 2-D box


class _Model(eqx.Module):
    """Two agreeing members s' = A s + b a (the actor is 0 at the fixed point 0, so s* = 0)."""

    a: jax.Array = eqx.field(default_factory=lambda: A)

    def means(self, s, u):
        nxt = self.a @ s + jnp.array([0.0, 0.01]) * u[0]
        return jnp.stack([nxt, nxt])


class _Actor(eqx.Module):
    gain: jax.Array

    def __call__(self, s):
        return -(self.gain @ s)[None]


CONFIG = cotrain.CrabsConfig(
    env="pendulum-upright",
    barrier=BarrierConfig(
        hidden=(16,), burn_in=50, success_iters=50, confirm_iters=50, chunk=50, max_iters=400, audit_box=5000, audit_rollouts=16
    ),
    mala=mala.MalaConfig(chains=200),
    lyapunov=lyapunov.LyapunovConfig(samples=4000),
)


def _setup():
    env = make_jax("pendulum-upright")
    s0 = jnp.zeros(2)
    low, high = jnp.asarray(env.spec.box_low, jnp.float32), jnp.asarray(env.spec.box_high, jnp.float32)
    chains = mala.init(jax.random.key(1), low, high, CONFIG.mala)
    return env, s0, low, high, chains


def _regrow(h, actor, key=0):
    env, s0, low, high, chains = _setup()
    keys = jax.random.split(jax.random.key(key), 2)
    return cotrain._regrow(CONFIG, h, env, _Model(), actor, s0, chains, keys[0], keys[1], low, high)


def test_a_larger_certificate_is_tried_and_accepted_and_a_smaller_one_is_not():
    env, s0, *_ = _setup()
    actor = _Actor(jnp.zeros(2))
    system = cotrain._ModelSystem(env, _Model(), actor, 0.002)
    full, _ = lyapunov.shape(CONFIG.lyapunov, env.spec, system, actor, s0, jax.random.key(2))
    small = eqx.tree_at(lambda t: t.c, full, full.c / 16)
    h = lyapunov.certificate(Barrier(env.spec, s0, (16,), key=jax.random.key(3)), small)

    res, row = _regrow(h, actor)
    assert row["reshape_tried"] and row["reshape_accepted"] and res.success
    assert row["reshape_log_growth"] == pytest.approx(np.log(16), rel=0.2)  # d/2 log(c ratio), d = 2
    # the accepted certificate certifies states the old one did not
    s = full.sample(jax.random.key(4), 2000, 0.9)
    inside = lambda b: np.asarray(jax.vmap(b)(s) >= 0)
    assert inside(res.h).mean() > 0.9 and inside(h).mean() < 0.2

    res, row = _regrow(res.h, actor, key=1)  # the same certificate again: no growth, not tried
    assert res is None and not row["reshape_tried"] and row["reshape_log_growth"] <= np.log(1.2)


def test_an_actor_without_a_stable_fixed_point_gives_no_candidate():
    env, s0, *_ = _setup()
    h = lyapunov.certificate(Barrier(env.spec, s0, (16,), key=jax.random.key(3)), lyapunov.placeholder(env.spec, s0, 8.0))
    unstable = _Actor(jnp.array([0.0, -20.0]))  # theta_dot' = 0.9 theta_dot + 0.2 theta_dot: spectral radius > 1
    res, row = _regrow(h, unstable)
    assert res is None and row == {"reshape_c": None, "reshape_log_growth": None, "reshape_tried": False}


def test_log_volume_matches_the_sampled_fraction_of_the_box():
    spec = make_jax("pendulum-upright").spec
    s0 = jnp.zeros(2)
    a = lyapunov.Quadratic(jnp.diag(jnp.array([4.0, 1.0])), s0, s0, jnp.asarray(0.5), 8.0, spec.margin)
    b = lyapunov.Quadratic(jnp.array([[2.0, 0.5], [0.5, 3.0]]), s0, s0, jnp.asarray(0.8), 8.0, spec.margin)
    s = jax.random.uniform(jax.random.key(0), (200_000, 2), minval=-1.5, maxval=1.5)
    frac = lambda q: float(jnp.mean(jax.vmap(q.value)(s) <= q.c))
    assert a.log_volume() - b.log_volume() == pytest.approx(np.log(frac(a) / frac(b)), abs=0.02)
