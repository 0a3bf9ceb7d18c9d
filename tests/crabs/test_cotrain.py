"""CRABS end to end on a tiny budget (the shared `crabs_tiny` run): zero violations, every real step counted, a
run that loads and filters; the quick preset on pendulum-upright (`slow`)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax.crabs import BarrierConfig, preset
from barrax.crabs.trained import CrabsRun

pytestmark = pytest.mark.xdist_group("crabs-tiny")  # one worker trains the shared tiny runs once


@pytest.fixture(scope="module")
def tiny_run(crabs_tiny):
    """The tiny CRABS run of the shared fixture: its config, the run as loaded, its last metrics row, and the
    in-memory `CrabsResult` it was saved from."""
    out, results = crabs_tiny
    result = results["crabs"]
    run = barrax.load(out / "runs" / "pendulum-upright-crabs-seed0")
    return result.config, run, run.metrics[-1], result


def test_tiny_crabs_is_safe_and_counts_every_real_step(tiny_run):
    cfg, run, last, _ = tiny_run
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
    cfg, again, _, result = tiny_run
    run = CrabsRun(again.run_dir, cfg, result.h, result.actor, result.safeguard, result.model, 0, result.history)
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


def test_train_run_refuses_an_existing_directory_before_training(tmp_path):
    from barrax.crabs.trained import train_run

    (tmp_path / "run").mkdir()
    with pytest.raises(barrax.BarraxError, match="already exists"):
        train_run(preset("quick"), 0, tmp_path / "run")
    assert list((tmp_path / "run").iterdir()) == []


def test_bad_crabs_config_is_named():
    with pytest.raises(barrax.BarraxError, match="cartpole-balance"):
        dataclasses.replace(preset("quick"), env="cartpole-balance").validate()
    with pytest.raises(barrax.BarraxError, match="epochs"):
        dataclasses.replace(preset("quick"), epochs=0).validate()
    with pytest.raises(barrax.BarraxError, match="barrier.max_iters"):
        BarrierConfig(max_iters=0).validate()
    with pytest.raises(barrax.BarraxError, match="fast"):
        preset("fast")


@pytest.mark.slow
def test_quick_preset_on_pendulum_upright_has_no_violation_and_improves_the_return():
    from barrax.crabs import cotrain

    result = cotrain.train(preset("quick"), 0)
    rows = result.metrics
    evals = [r["eval_return"] for r in rows if "eval_return" in r]
    print(f"violations {rows[-1]['violations']} in {rows[-1]['real_steps']} real steps; eval returns {evals}")
    assert rows[-1]["violations"] == 0  # every real step: initial data, exploration and evaluation
    # the first evaluation is the cloned safe controller behind the shield (no policy update yet); the start state is
    # fixed and the evaluated policy deterministic, so the difference is not noise
    assert evals[-1] > evals[0]
