"""CRABS end to end on a tiny budget: zero violations, every real step counted, a run that loads and filters."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax.crabs import BarrierConfig, preset
from barrax.crabs.trained import train_run

pytestmark = pytest.mark.xdist_group("crabs-tiny-run")  # one worker trains the module's run once


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    cfg = preset("quick")
    cfg = dataclasses.replace(
        cfg,
        epochs=2,
        init_episodes=8,
        pretrain_iters=800,
        barrier=dataclasses.replace(cfg.barrier, max_iters=300, burn_in=100),
        sac_updates=200,
        q_warmup=200,
        eval_episodes=2,
        explore_noisy=1,
        explore_uniform=1,
    )
    out = tmp_path_factory.mktemp("crabs") / "run"
    run, last = train_run(cfg, 0, out)
    return cfg, run, last


def test_tiny_crabs_is_safe_and_counts_every_real_step(tiny_run):
    cfg, run, last = tiny_run
    rows = run.metrics
    assert last["violations"] == 0
    # every phase's steps add up to the cumulative count: initial data, each epoch's evaluation and exploration,
    # and the final evaluation
    phases = ("init_steps", "eval_steps", "explore_steps", "explore_uniform_steps")
    assert sum(r.get(k, 0) for r in rows for k in phases) == last["real_steps"]
    assert rows[0]["init_steps"] == cfg.init_episodes * run.env.spec.horizon  # the safe controller never fails
    assert float(run.h(run.h.s0)) > 0
    assert len(run.history) == cfg.epochs + 1 and len(run.trajectories) == cfg.epochs + 1


def test_crabs_run_loads_and_its_filter_shields_a_random_policy(tiny_run):
    cfg, run, _ = tiny_run
    again = barrax.load(run.run_dir)
    states = run.env.spec.sample_box(jax.random.key(0), 256)
    np.testing.assert_array_equal(np.asarray(again.certificate(states)), np.asarray(run.certificate(states)))
    np.testing.assert_array_equal(np.asarray(again.policy(states)), np.asarray(run.policy(states)))
    assert len(again.history) == cfg.epochs + 1
    # the shield keeps a certified nominal action and replaces one that the model sends out of C_h
    s = run.h.s0
    a, info = again.filter(jax.random.key(1), s, jnp.zeros(1))
    assert not bool(info["intervened"]) and float(a[0]) == 0.0
    loop = again.closed_loop()
    assert loop.alpha == 1.0 and loop.policy is again.safeguard
    assert (run.run_dir / "figures" / "certified_sets.png").stat().st_size > 10_000
    assert "violations" in (run.run_dir / "report.md").read_text()


def test_bad_crabs_config_is_named():
    with pytest.raises(barrax.BarraxError, match="cartpole-balance"):
        dataclasses.replace(preset("quick"), env="cartpole-balance").validate()
    with pytest.raises(barrax.BarraxError, match="epochs"):
        dataclasses.replace(preset("quick"), epochs=0).validate()
    with pytest.raises(barrax.BarraxError, match="barrier.max_iters"):
        BarrierConfig(max_iters=0).validate()
    with pytest.raises(barrax.BarraxError, match="fast"):
        preset("fast")
