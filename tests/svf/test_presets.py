"""The presets keep the original script's DQN hyperparameters (reference notes 1.4); only the budget differs."""

import pytest

from barrax import BarraxError, svf


def test_paper_preset_is_the_original_budget_and_hyperparameters():
    c = svf.PRESETS["paper"]
    d = c.dqn
    assert d.total_steps == 2_000_000 and d.learning_rate == 2.5e-4 and d.buffer_size == 10_000 and d.gamma == 0.99
    assert d.target_update_every == 500 and d.batch_size == 128 and d.learning_starts == 10_000
    assert (d.eps_start, d.eps_end, d.exploration_fraction) == (1.0, 0.05, 0.125)
    assert d.num_envs == 10  # one update per 10 environment steps, the original train_frequency
    assert d.hidden == (120, 84) and d.activation == "elu" and d.bounded
    assert c.supervised and c.supervised_coef == 1.0 and c.train_env_id == "cartpole-balance-diverse"
    assert abs(c.threshold - 50.0) < 1e-9
    assert d.heads == 2  # our documented deviation


def test_quick_differs_from_paper_only_in_budget():
    from dataclasses import replace

    q, p = svf.PRESETS["quick"], svf.PRESETS["paper"]
    assert replace(q.dqn, total_steps=p.dqn.total_steps, chunk_steps=p.dqn.chunk_steps) == p.dqn
    assert replace(q, dqn=p.dqn) == p


def test_unknown_preset():
    with pytest.raises(BarraxError, match="unknown preset 'huge'; allowed: paper, quick"):
        svf.preset("huge")
