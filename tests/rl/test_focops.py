"""FOCOPS: the projection loss is the paper's (KL minus the scaled surrogate, masked to the states inside eta),
convergence to the bandit CMDP's closed-form constrained optimum, nu held at its cap, and an exact reduction to the
unconstrained update when the constraint does not bind."""

from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cmdp import SMALL, Bandit, action_cost

from barrax import BarraxError
from barrax.rl import focops, lagrange, onpolicy

BANDIT = replace(
    focops.FOCOPSConfig(**SMALL),
    num_envs=256,
    num_steps=1,
    chunk_rollouts=50,
    total_steps=256 * 300,
    cost_limit=0.5,
    linear_lr_decay=False,
    nu=lagrange.LagrangeConfig(lr=0.05, upper=2.0),
)


def test_the_projection_loss_masks_states_beyond_eta_and_scales_the_surrogate_by_1_over_lam():
    old = onpolicy.GaussianActor(2, (-1.0,), (1.0,), (8,), "tanh", -0.5, key=jax.random.key(0))
    bias = old.mlp.layers[-1].bias
    assert bias is not None
    new = eqx.tree_at(lambda a: a.mlp.layers[-1].bias, old, bias + 0.1)  # KL 0.5 * 0.1^2 / exp(-1) = 0.0136 per state
    obs = jax.random.normal(jax.random.key(1), (64, 2))
    action, logp = jax.vmap(old.sample)(jax.random.split(jax.random.key(2), 64), obs)
    adv = jax.random.normal(jax.random.key(3), (64,))
    kl = 0.5 * 0.1**2 / np.exp(-1.0)
    ratio = np.exp(np.asarray(jax.vmap(new.log_prob)(obs, action) - logp))
    inside = focops.projection_loss(new, old, obs, action, logp, adv, 1.5, 0.02)
    np.testing.assert_allclose(float(inside), np.mean(kl - ratio * np.asarray(adv) / 1.5), rtol=1e-4)
    assert float(focops.projection_loss(new, old, obs, action, logp, adv, 1.5, 0.01)) == 0.0  # every state beyond eta
    grads = jax.grad(lambda a: focops.projection_loss(a, old, obs, action, logp, adv, 1.5, 0.01))(new)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(eqx.filter(grads, eqx.is_inexact_array)))


def test_converges_to_the_constrained_optimum_of_the_bandit():
    """One-step bandit, reward -(a - 2)^2, cost a, E[a] <= 0.5: optimum a* = 0.5, return -2.25 (minus the policy's
    variance). Measured (seed 0, 300 rollouts of 256, nu step 0.05): the last chunk's mean episode cost 0.496, mean
    return -2.288, nu 1.01 (the two advantages standardised: nu* = 1), final deterministic action 0.34. Tolerances:
    cost within 0.1 of the limit, return within 0.2 of -2.25, action within 0.25 of 0.5, nu within 0.3 of 1."""
    res = focops.train(Bandit.of(), BANDIT, jax.random.key(0), cost=action_cost)
    last = res.rows[-1]
    assert abs(float(last["episode_cost"]) - 0.5) < 0.1
    assert abs(float(last["episode_return"]) + 2.25) < 0.2
    assert abs(float(res.actor(jnp.zeros(1))[0]) - 0.5) < 0.25
    assert abs(float(last["nu"]) - 1.0) < 0.3
    assert float(res.rows[0]["episode_cost"]) > 0.5


def test_nu_is_capped_at_nu_max():
    cfg = replace(BANDIT, total_steps=256 * 20, chunk_rollouts=10, cost_limit=-5.0, nu=lagrange.LagrangeConfig(lr=0.5, upper=0.7))
    res = focops.train(Bandit.of(), cfg, jax.random.key(1), cost=action_cost)
    assert [float(r["nu"]) for r in res.rows] == pytest.approx([0.7, 0.7])


def test_a_constraint_that_does_not_bind_is_the_unconstrained_update_bit_for_bit():
    cfg = replace(BANDIT, total_steps=256 * 20, chunk_rollouts=10)
    loose = focops.train(Bandit.of(), replace(cfg, cost_limit=1e6), jax.random.key(3), cost=action_cost)
    fixed = focops.train(Bandit.of(), replace(cfg, nu=lagrange.LagrangeConfig(lr=0.0)), jax.random.key(3), cost=action_cost)
    assert [float(r["nu"]) for r in loose.rows] == [0.0, 0.0]
    assert float(fixed.rows[-1]["jc"]) > cfg.cost_limit
    leaves = lambda t: jax.tree.leaves(eqx.filter(t, eqx.is_array))
    assert all(np.array_equal(x, y) for x, y in zip(leaves(loose.actor), leaves(fixed.actor), strict=True))
    assert float(loose.rows[-1]["episode_return"]) > float(loose.rows[0]["episode_return"])
    assert all(float(r["kl"]) > 0 for r in loose.rows)


def test_bad_config_values_are_named():
    with pytest.raises(BarraxError, match="focops_lam=0.0"):
        replace(BANDIT, focops_lam=0.0).validate()
    with pytest.raises(BarraxError, match="FOCOPS nu config value lr=-1.0"):
        replace(BANDIT, nu=lagrange.LagrangeConfig(lr=-1.0)).validate()
