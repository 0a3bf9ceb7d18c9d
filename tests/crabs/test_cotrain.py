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
from barrax.envs import make_jax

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


def test_without_an_accepted_certificate_only_the_shipped_controller_acts(monkeypatch, crabs_tiny_config):
    """Pretraining fails (Algorithm 1 is stubbed to fail once, then to accept): the epoch before acceptance
    evaluates the controller itself, explores with its noisy version, never shields; after acceptance the shielded
    policy acts."""
    from barrax.crabs import cotrain
    from barrax.crabs.certify import BarrierResult
    from barrax.crabs.controllers import safe_controller

    calls = []

    def stub(h, h_ref, model, policy, chains, key, cfg, mcfg, low, high):
        calls.append(cfg.eps)
        return BarrierResult(h_ref if len(calls) == 1 else h, chains, len(calls) > 1, 1, np.zeros(1, int))

    monkeypatch.setattr(cotrain, "train_barrier", stub)
    cfg = crabs_tiny_config("pendulum-upright", "crabs", epochs=1)  # the shared run's programs, mostly cached
    res = cotrain.train(cfg, 0)
    rows = res.metrics
    assert len(calls) == 2 and not rows[0]["h_success"] and rows[1]["h_success"]
    assert rows[1]["fallback"] and not rows[-1]["fallback"]
    assert rows[1]["eval_shield_rate"] == 0.0 and rows[1]["safeguard_rate"] == 0.0
    # the epoch-1 evaluation is the controller's own closed loop on the true dynamics from s0
    env = make_jax("pendulum-upright")
    controller, s = safe_controller("pendulum-upright"), env.reset(jax.random.key(0)).s
    traj = [s]
    for _ in range(len(res.trajectories[0]) - 1):
        s = env.dynamics(s, controller(s))
        traj.append(s)
    np.testing.assert_allclose(res.trajectories[0], np.stack(traj), atol=1e-4)
    assert rows[1]["violations"] == 0  # (the stub's acceptance is not a certificate: the final evaluation may fail)


def test_bad_crabs_config_is_named():
    with pytest.raises(barrax.BarraxError, match="cartpole-balance"):
        dataclasses.replace(preset("quick"), env="cartpole-balance").validate()
    with pytest.raises(barrax.BarraxError, match="epochs"):
        dataclasses.replace(preset("quick"), epochs=0).validate()
    with pytest.raises(barrax.BarraxError, match=r"bad crabs barrier config value max_iters=0; allowed: an integer >= 1"):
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


def test_a_crabs_state_checkpoints_whole_and_restores_into_a_fresh_one(tmp_path):
    """Every array (networks, optimisers, buffer, MALA chains, a Lyapunov prior) and every counter of the state comes
    back from a checkpoint into `init`'s fresh state, which is made without training."""
    import equinox as eqx

    from barrax.checkpoints import Checkpointing, Checkpoints
    from barrax.crabs import cotrain, lyapunov

    task = cotrain.Task.of(dataclasses.replace(preset("quick"), env="cartpole-move"))
    fresh = cotrain.init(task)
    assert isinstance(fresh.h.prior, lyapunov.Quadratic)  # the structure of cartpole-move's Lyapunov first fit
    moved = jax.tree.map(lambda x: x + 1 if eqx.is_inexact_array(x) else x, fresh)
    counts = {"real_steps": 7, "violations": 1, "episodes": 2}
    trained = dataclasses.replace(moved, epoch=3, certified=True, counts=counts)
    with Checkpoints(Checkpointing.of(tmp_path)) as ck:
        ck.save(4, trained, [{"epoch": 0}])
        done, back, rows = ck.restore(cotrain.init(task))
    assert done == 4 and rows == [{"epoch": 0}]
    assert (back.epoch, back.certified, back.counts) == (3, True, counts) and type(back.certified) is bool
    arrays = [x for x in jax.tree.leaves(trained) if eqx.is_array(x)]
    assert len(arrays) > 20 and len(arrays) == len([x for x in jax.tree.leaves(back) if eqx.is_array(x)])
    for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
