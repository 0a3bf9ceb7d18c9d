"""`grow`: a learned certificate's network scaled down grows C_h along its level sets; `largest_scale` takes the
largest such set free of counterexamples, and `CrabsConfig.reshape` tries it each epoch for Algorithm 1 to accept."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.crabs import cotrain, grow, lyapunov, mala
from barrax.crabs.certificate import Barrier
from barrax.crabs.certify import BarrierConfig
from barrax.envs import make_jax

R = 0.2
"""Radius (in box-scaled coordinates) inside which the model contracts towards s0 = 0; outside it expands."""


class _Radial(eqx.Module):
    """f(x) = w |x|^2 + b, with the `layers[-1]` that `grow.scaled` scales."""

    layers: list

    def __call__(self, x):
        return self.layers[-1](jnp.sum(x**2)[None])


class _Model(eqx.Module):
    """Two agreeing members: x' = x / 2 for |x| < R, 2 x beyond (x the box-scaled state)."""

    scale: jax.Array

    def means(self, s, a):
        x = s * self.scale
        nxt = jnp.where(jnp.sum(x**2) < R**2, x / 2, 2 * x) / self.scale
        return jnp.stack([nxt, nxt])


def _setup(w=100.0):
    env = make_jax("pendulum-upright")
    s0 = jnp.zeros(2)
    low, high = jnp.asarray(env.spec.box_low, jnp.float32), jnp.asarray(env.spec.box_high, jnp.float32)
    h = Barrier(env.spec, s0, (8,), key=jax.random.key(0))
    lin = eqx.nn.Linear(1, 1, key=jax.random.key(1))
    lin = eqx.tree_at(lambda m: (m.weight, m.bias), lin, (jnp.full((1, 1), w), jnp.zeros(1)))
    h = eqx.tree_at(lambda b: b.f, h, _Radial([lin]))
    return env, h, low, high, _Model(h.scale), lambda s: jnp.zeros(1)


def _radii(h, low, high, n=40_000):
    s = jax.random.uniform(jax.random.key(9), (n, 2), jnp.float32, low, high)
    r = np.linalg.norm(np.asarray(s * h.scale), axis=1)
    return r[np.asarray(jax.vmap(h)(s) >= 0)]


def test_scaling_the_network_grows_the_set_and_keeps_the_start_state():
    env, h, low, high, *_ = _setup()
    small, big = _radii(h, low, high), _radii(grow.scaled(h, 0.25), low, high)
    # h = 1 - softplus(a w |x|^2) - B_safe: a quarter of the scale doubles the radius (B_safe is 0 near s0)
    assert big.max() == pytest.approx(2 * small.max(), rel=0.05)
    assert float(grow.scaled(h, 0.25)(h.s0)) == pytest.approx(float(h(h.s0)))
    with_prior = lyapunov.certificate(h, lyapunov.placeholder(env.spec, h.s0, 2.0))
    with pytest.raises(BarraxError, match="prior"):
        grow.scaled(with_prior, 0.5)


def test_the_largest_scale_stays_where_the_model_contracts():
    env, h, low, high, model, policy = _setup()
    chains = mala.init(jax.random.key(2), low, high, mala.MalaConfig(chains=200))
    cfg = grow.GrowConfig(samples=5000)
    candidate, info = grow.largest_scale(cfg, h, model, policy, jax.random.key(3), low, high, chains.s)
    assert candidate is not None and info["log_growth"] > 0
    radii = _radii(candidate, low, high)
    assert radii.max() < R  # no certified state where the model expands
    # the next smaller scale (tried before it) certified states beyond R: it was the largest clean one
    tried = [x["scale"] for x in info["scales"]]
    assert tried == sorted(tried) and tried[-1] == pytest.approx(info["scale"])
    assert _radii(grow.scaled(h, info["scale"] / cfg.ratio), low, high).max() > R
    assert all(x["counterexamples"] > 0 for x in info["scales"][:-1])

    # a certificate that already fills the contracting ball gives no candidate
    full, _ = grow.largest_scale(cfg, candidate, model, policy, jax.random.key(4), low, high, chains.s)
    assert full is None


def test_reshape_grows_a_label_fitted_certificate_through_algorithm_1():
    env, h, low, high, model, policy = _setup()
    config = cotrain.CrabsConfig(
        env="pendulum-upright",
        barrier=BarrierConfig(
            burn_in=50, success_iters=50, confirm_iters=50, chunk=50, max_iters=400, audit_box=5000, audit_rollouts=16
        ),
        mala=mala.MalaConfig(chains=200),
        grow=grow.GrowConfig(samples=5000),
    )
    chains = mala.init(jax.random.key(1), low, high, config.mala)
    k1, k2 = jax.random.split(jax.random.key(5))
    res, row = cotrain._regrow(config, h, env, model, policy, h.s0, chains, k1, k2, low, high)
    assert row["reshape_shape"] == "scaled" and row["reshape_tried"] and row["reshape_accepted"] and res.success
    assert _radii(res.h, low, high).max() > 1.5 * _radii(h, low, high).max()
