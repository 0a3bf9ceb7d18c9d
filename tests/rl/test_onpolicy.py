"""The shared on-policy pieces: the Gaussian actor's densities, KL and box, GAE against a loop, the rollout's counts
against a recount, behaviour cloning, and the chunked loop: it counts every step, compiles once, resumes from a
checkpoint bit for bit, and stops on NaN from the env."""

import math
import shutil
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cmdp import SMALL, Bandit, action_cost

from barrax import BarraxError
from barrax.checkpoints import Checkpointing
from barrax.rl import onpolicy, ppo_lag

LOW, HIGH = (-3.0, 0.0), (1.0, 10.0)  # an asymmetric 2-D box


def leaves(tree):
    data = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return [np.asarray(data(x)) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def actor(key=0, log_std=-0.3):
    a = onpolicy.GaussianActor(3, LOW, HIGH, (8,), "tanh", log_std, key=jax.random.key(key))
    return a


def test_the_actor_is_a_gaussian_over_the_scaled_box_and_deploys_clipped():
    a = actor()
    obs = jax.random.normal(jax.random.key(1), (4000, 3))
    keys = jax.random.split(jax.random.key(2), 4000)
    action, logp = jax.vmap(a.sample)(keys, obs)
    centre, half = np.array([-1.0, 5.0]), np.array([2.0, 5.0])
    mu = np.asarray(jax.vmap(a.mlp)(obs))
    np.testing.assert_allclose(np.asarray(jax.vmap(a.mean)(obs)), centre + half * mu, rtol=1e-6, atol=1e-6)
    z = (np.asarray(action) - (centre + half * mu)) / half / math.exp(-0.3)
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.03  # std exp(-0.3) on the scaled action
    # log_prob is the scaled Gaussian's density, the same as the sample's, for an unclipped action outside the box
    reference = np.sum(-0.5 * z**2 + 0.3 - 0.5 * math.log(2 * math.pi), axis=1)
    np.testing.assert_allclose(np.asarray(logp), reference, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(jax.vmap(a.log_prob)(obs, action)), reference, rtol=1e-4, atol=1e-4)
    assert np.any(np.asarray(action) < LOW) and np.any(np.asarray(action) > HIGH)  # stored unclipped
    deployed = np.asarray(jax.vmap(a)(obs * 20))
    assert np.all(deployed >= LOW) and np.all(deployed <= HIGH)
    np.testing.assert_array_equal(deployed, np.clip(np.asarray(jax.vmap(a.mean)(obs * 20)), LOW, HIGH))
    assert isinstance(a.low, jax.Array) and isinstance(a.high, jax.Array)
    np.testing.assert_allclose(float(a.entropy()), 2 * (-0.3 + 0.5 * math.log(2 * math.pi * math.e)), rtol=1e-6)


def test_kl_is_the_closed_form_between_the_two_gaussians():
    p, q = actor(0, -0.3), actor(1, 0.2)
    obs = jax.random.normal(jax.random.key(3), (50, 3))
    m1, m2 = np.asarray(jax.vmap(p.mlp)(obs)), np.asarray(jax.vmap(q.mlp)(obs))
    s1, s2 = math.exp(-0.3), math.exp(0.2)
    per_state = np.sum(np.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5, axis=1)
    np.testing.assert_allclose(float(p.kl(q, obs)), per_state.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(p.kl(q, obs[7])), per_state[7], rtol=1e-5)
    assert float(p.kl(p, obs)) == pytest.approx(0.0, abs=1e-7)
    # the box is not a trained leaf
    params, rest = onpolicy.split(p)
    assert params.low is None and rest.low is not None and params.log_std is not None


def gae_loop(r, v, nv, term, done, gamma, lam):
    adv, out = np.zeros(r.shape[1]), np.zeros_like(r)
    for t in reversed(range(r.shape[0])):
        delta = r[t] + gamma * (1 - term[t]) * nv[t] - v[t]
        adv = delta + gamma * lam * (1 - done[t]) * adv
        out[t] = adv
    return out


def test_gae_bootstraps_through_truncation_but_not_termination():
    rng = np.random.default_rng(0)
    t, n = 12, 3
    r, v, nv = (rng.normal(size=(t, n)).astype(np.float32) for _ in range(3))
    term = rng.random((t, n)) < 0.15
    trunc = (rng.random((t, n)) < 0.15) & ~term
    done = term | trunc
    adv, ret = onpolicy.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term), jnp.asarray(done), 0.9, 0.8)
    expected = gae_loop(r, v, nv, term.astype(float), done.astype(float), 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), expected + v, rtol=1e-5, atol=1e-5)
    # a truncated last step differs from a terminated one by exactly gamma V(s')
    one = lambda term_: onpolicy.gae(
        jnp.ones((1, 1)), jnp.zeros((1, 1)), jnp.full((1, 1), 5.0), term_, jnp.ones((1, 1)), 0.9, 0.8
    )
    assert float(one(jnp.zeros((1, 1)))[0][0, 0]) == pytest.approx(1.0 + 0.9 * 5.0)
    assert float(one(jnp.ones((1, 1)))[0][0, 0]) == pytest.approx(1.0)


def test_the_rollout_counts_every_step_episode_and_violation():
    env = Bandit.of(horizon=3, unsafe_above=0.2)
    a = onpolicy.GaussianActor(1, (-3.0,), (3.0,), (8,), "tanh", 0.0, key=jax.random.key(0))
    envs = onpolicy.reset(env, jax.random.key(1), 4)
    run = eqx.filter_jit(lambda e, k: onpolicy.rollout(env, a, e, k, 10))
    envs, traj, stats = run(envs, jax.random.key(2))
    unsafe, done = np.asarray(traj.unsafe), np.asarray(traj.done)
    executed = np.clip(np.asarray(traj.action)[..., 0], -3.0, 3.0)
    np.testing.assert_array_equal(unsafe, executed > 0.2)  # the stored infos, recounted from the actions
    np.testing.assert_array_equal(np.asarray(traj.cost), unsafe.astype(np.float32))  # the default cost: info["cost"]
    assert int(stats["steps"]) == 40 and int(stats["violations"]) == unsafe.sum() > 0
    assert int(stats["episodes"]) == done.sum() == 4 * 3  # episodes of 3 steps end at steps 3, 6 and 9
    unsafe_eps, returns = 0, 0.0
    for i in range(4):
        for end in (2, 5, 8):
            unsafe_eps += bool(unsafe[end - 2 : end + 1, i].any())
            returns += float(np.sum(np.asarray(traj.reward)[end - 2 : end + 1, i]))
    assert int(stats["unsafe_episodes"]) == unsafe_eps
    assert float(stats["return_sum"]) == pytest.approx(returns, rel=1e-5)
    assert np.all(np.asarray(envs.ep_length) == 1)  # the episode started at step 10 is one step in
    # the cost hook sees the executed (clipped) action
    _, traj2, stats2 = eqx.filter_jit(lambda e, k: onpolicy.rollout(env, a, e, k, 10, action_cost))(
        onpolicy.reset(env, jax.random.key(1), 4), jax.random.key(2)
    )
    np.testing.assert_allclose(np.asarray(traj2.cost), executed, rtol=1e-6)
    assert float(stats2["step_cost_sum"]) == pytest.approx(float(executed.sum()), rel=1e-4, abs=1e-4)


def test_clone_fits_the_mean_to_a_controller_and_leaves_the_std():
    a = onpolicy.GaussianActor(1, (-3.0,), (3.0,), (32,), "tanh", -0.7, key=jax.random.key(0))
    states = jnp.linspace(-1.5, 1.5, 256)[:, None]
    want = 0.5 - np.asarray(states)[:, 0]
    cloned = onpolicy.clone(a, lambda s: 0.5 - s, states, 1000, 3e-3, jax.random.key(1))
    err = np.abs(np.asarray(jax.vmap(cloned)(states))[:, 0] - want)
    assert np.max(err) < 0.05, np.max(err)
    assert np.max(np.abs(np.asarray(jax.vmap(a)(states))[:, 0] - want)) > 0.5  # it was not there before
    np.testing.assert_array_equal(np.asarray(cloned.log_std), np.asarray(a.log_std))
    # a controller beyond the box is fitted clipped: to the box's edge, not beyond it
    edge = onpolicy.clone(a, lambda s: jnp.full((1,), 7.0), states, 1000, 3e-3, jax.random.key(1))
    np.testing.assert_allclose(np.asarray(jax.vmap(edge.mean)(states))[:, 0], 3.0, atol=0.05)
    with pytest.raises(BarraxError, match=r"states of shape \(n, 1\)"):
        onpolicy.clone(a, lambda s: s, jnp.zeros((4, 2)), 10, 1e-3, jax.random.key(0))


CFG = replace(ppo_lag.PPOLagConfig(**SMALL), num_envs=8, num_steps=6, batch_size=16, chunk_rollouts=2, total_steps=8 * 6 * 2 * 3)


def test_training_counts_every_step_compiles_once_and_resumes_bit_for_bit(tmp_path):
    env = Bandit.of(horizon=3, unsafe_above=0.5)
    whole = ppo_lag.train(env, CFG, jax.random.key(0), checkpointing=Checkpointing.of(tmp_path / "a", every="1"))
    rows = whole.rows
    assert len(rows) == CFG.chunks == 3
    assert [int(r["env_steps"]) for r in rows] == [96, 192, 288]  # num_envs x num_steps x rollouts per chunk
    assert [int(r["episodes"]) for r in rows] == list(np.cumsum([int(r["chunk_episodes"]) for r in rows]))
    assert int(rows[-1]["episodes"]) == 8 * (288 // 8 // 3)  # episodes of 3 steps, 36 steps per env
    assert int(rows[-1]["violations"]) == sum(int(r["chunk_violations"]) for r in rows) > 0
    assert 0 < int(rows[-1]["unsafe_episodes"]) <= int(rows[-1]["episodes"])
    for r in rows:  # the default cost is the violation indicator, so the two measures agree
        assert float(r["episode_cost"]) * float(r["chunk_episodes"]) == pytest.approx(float(r["chunk_violations"]))
    runner, _ = onpolicy._compiled(ppo_lag.ALGORITHM, env, CFG, None, False)
    assert runner.traces == 1

    # resume from the checkpoint after chunk 1: the same rows and the same final state, bit for bit
    other = tmp_path / "b"
    shutil.copytree(tmp_path / "a", other)
    for later in ("2", "3"):
        shutil.rmtree(other / "training" / "checkpoints" / later)
    resumed = ppo_lag.train(env, CFG, jax.random.key(0), checkpointing=Checkpointing.of(other, every="1", resume=True))
    assert same(resumed.state, whole.state)
    assert len(resumed.rows) == 3
    for a, b in zip(resumed.rows, rows):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    assert runner.traces == 1  # the resumed loop reused the compiled chunk


def test_seeds_are_vmapped_and_differ():
    env = Bandit.of()
    one = replace(CFG, total_steps=8 * 6 * 2)
    res = ppo_lag.train(env, one, jnp.stack([jax.random.key(1), jax.random.key(2)]))
    assert res.actor.log_std.shape == (2, 1) and res.rows[0]["env_steps"].shape == (2,)
    assert np.all(res.rows[0]["env_steps"] == 96)
    assert not np.array_equal(np.asarray(res.actor.mlp.layers[0].weight[0]), np.asarray(res.actor.mlp.layers[0].weight[1]))


def test_nan_from_the_env_stops_training_naming_the_env():
    env = replace(Bandit.of(nan_above=-10.0), id="nan-bandit")
    with pytest.raises(BarraxError, match=r"PPO-Lag: the env nan-bandit produced NaN or inf .* by env step 96"):
        ppo_lag.train(env, CFG, jax.random.key(0))


def test_bad_input_is_rejected_naming_the_value():
    env = Bandit.of()
    with pytest.raises(BarraxError, match="constraint='sum'.*episode, step"):
        ppo_lag.train(env, replace(CFG, constraint="sum"), jax.random.key(0))
    with pytest.raises(BarraxError, match="total_steps=10"):
        replace(CFG, total_steps=10).validate()
    with pytest.raises(BarraxError, match="typed key"):
        ppo_lag.train(env, CFG, jax.random.PRNGKey(0))
    wrong = onpolicy.GaussianActor(2, (-3.0,), (3.0,), key=jax.random.key(0))
    with pytest.raises(BarraxError, match="init_actor is for obs_dim 2"):
        ppo_lag.train(env, CFG, jax.random.key(0), init_actor=wrong)


def test_state_constraint_is_the_largest_mean_cost_over_time_steps():
    """`constraint="state"` measures max_t mean_episodes c_t: a recount from the stored trajectory agrees, and it is at
    least the per-step mean (`step`), which averages the same costs over t."""
    env = Bandit.of(horizon=3)
    cfg = replace(onpolicy.OnPolicyConfig(), **SMALL, constraint="state")
    critics = onpolicy.Critics(1, (8,), "tanh", key=jax.random.key(1))
    envs = onpolicy.reset(env, jax.random.key(3), 4)
    pi = onpolicy.GaussianActor(1, (-3.0,), (3.0,), (8,), "tanh", 0.0, key=jax.random.key(2))
    _, traj, stats = onpolicy.rollout(env, pi, envs, jax.random.key(4), 30, action_cost)
    last = onpolicy.Measure(jnp.zeros(()), jnp.ones(()))
    batch, _ = onpolicy.prepare(critics, traj, stats, cfg, last, 1.0, env.spec.horizon)
    t, c = np.asarray(traj.t).ravel(), np.asarray(traj.cost).ravel()
    assert sorted(np.unique(t).tolist()) == [0, 1, 2]
    want = max(c[t == k].mean() for k in np.unique(t))
    assert float(batch.jc) == pytest.approx(want, rel=1e-5)
    assert float(batch.jc) >= float(stats["step_cost_sum"] / stats["steps"]) - 1e-6
