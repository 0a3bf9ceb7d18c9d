"""The quick preset end to end: the learned certificate makes a random policy safe on the true CartPole dynamics."""

import jax
import numpy as np
import pytest

import barrax
from barrax.evaluate import rollout, summarize
from barrax.policies import Uniform


@pytest.mark.slow
def test_quick_preset_filter_keeps_a_random_policy_safe(quick_svf_run):
    out, cfg, result, ev = quick_svf_run
    fr = ev["filtered_random"]
    # Stated result of the quick preset (seed 0, 200 episodes from the diverse starts, R = 50):
    assert fr["full_length_fraction"] >= 0.90, fr
    assert fr["length_mean"] >= 450 and fr["passthrough"] >= 0.5, fr  # safe, and not by always overriding
    assert ev["validity_0.9"] >= 0.98, ev["validity_0.9"]
    assert ev["greedy"]["length_mean"] >= 490
    # without the filter the same random policy falls within a few dozen steps
    env = barrax.make(cfg.eval_env_id)
    unfiltered = summarize(rollout(env, Uniform(env.action_space), jax.random.key(0), 200), 500)
    assert unfiltered["length_mean"] < 40 and unfiltered["full_length_fraction"] == 0.0
    # every step and violation of training is counted
    assert result.steps == cfg.dqn.total_steps
    assert sum(m["violations"] for m in result.metrics) > 0
    assert np.isfinite([m["td_loss"] for m in result.metrics[1:]]).all()


@pytest.mark.xdist_group("tiny_svf_run")
def test_higher_threshold_intervenes_at_least_as_often_on_the_same_states(tiny_svf_run):
    from barrax.svf import ValueCertificate

    _, cfg, result, _ = tiny_svf_run
    q = result.seed_network(0)
    obs = barrax.make(cfg.eval_env_id).spec.sample_box(jax.random.key(4), 4000)
    actions = jax.random.randint(jax.random.key(5), (4000,), 0, 2)
    rates = []
    for fraction in cfg.sweep_fractions:
        shield = ValueCertificate(q, fraction / (1 - cfg.dqn.gamma)).filter()
        _, info = jax.vmap(shield, in_axes=(None, 0, 0))(jax.random.key(0), obs, actions)
        rates.append(float(info["intervened"].mean()))
    assert all(a <= b for a, b in zip(rates, rates[1:])), rates
