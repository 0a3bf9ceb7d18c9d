"""SAC: the update fits the critics, actions fill the whole box, the weight and violation hooks act only where they
should, the temperature tracks the target entropy, training improves the pendulum return, compiles once, counts."""

from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.evaluate import rollout
from barrax.policies import Deterministic
from barrax.rl import sac

SMALL = sac.SACConfig(actor_hidden=(32, 32), critic_hidden=(64, 64), batch_size=64)
LOW, HIGH = (-3.0, 0.0), (1.0, 10.0)  # an asymmetric 2-D box
OBS_DIM = 3
UPDATE = eqx.filter_jit(sac.update)  # one jitted update shared by the tests (the config and the hook are static)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def random_batch(key, b=64, obs_dim=OBS_DIM, low=LOW, high=HIGH):
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    return {
        "obs": jax.random.normal(k1, (b, obs_dim)),
        "action": jax.random.uniform(k2, (b, len(low)), minval=jnp.asarray(low), maxval=jnp.asarray(high)),
        "reward": jax.random.normal(k3, (b,)),
        "next_obs": jax.random.normal(k4, (b, obs_dim)),
        "done": jax.random.bernoulli(k5, 0.1, (b,)),
    }


def test_update_reduces_the_critic_loss_on_a_fixed_batch():
    cfg = replace(SMALL, critic_lr=1e-3, init_alpha=0.01, autotune=False)  # a small entropy term: a near-fixed target
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, cfg)
    batch = random_batch(jax.random.key(1))

    @eqx.filter_jit
    def fit(state):
        return jax.lax.scan(lambda s, k: sac.update(s, batch, k, cfg), state, jax.random.split(jax.random.key(2), 300))

    state, m = fit(state)
    losses = np.asarray(m["critic_loss"])
    assert int(state.step) == 300
    np.testing.assert_allclose(np.asarray(m["alpha"]), 0.01, rtol=1e-6)  # autotune=False keeps alpha fixed
    assert np.mean(losses[-20:]) < 0.1 * np.mean(losses[:5]), (losses[:5], losses[-20:])


def test_the_critic_target_bootstraps_unless_terminated():
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    batch = random_batch(jax.random.key(1))
    moved = {**batch, "next_obs": batch["next_obs"] + 1.0}
    target = eqx.filter_jit(lambda b: sac.critic_loss(state.critics, state, b, jax.random.key(2), SMALL)[1])
    y, y_moved = target(batch), target(moved)
    done = np.asarray(batch["done"])
    assert 0 < done.sum() < len(done)
    np.testing.assert_array_equal(np.asarray(y)[done], np.asarray(batch["reward"])[done])
    assert np.all(np.asarray(y)[~done] != np.asarray(y_moved)[~done])


def test_actions_fill_the_whole_box_and_stay_inside():
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    low, high = np.asarray(LOW), np.asarray(HIGH)
    obs = jax.random.normal(jax.random.key(1), (20_000, OBS_DIM))
    keys = jax.random.split(jax.random.key(2), 20_000)
    a = np.asarray(jax.jit(jax.vmap(lambda k, o: sac.act(state, k, o, deterministic=False)))(keys, obs))
    assert np.all(a >= low) and np.all(a <= high)
    span = high - low
    # the full box, not a third of it (the original CRABS rescale-then-clip bug)
    assert np.all(a.min(axis=0) < low + 0.05 * span) and np.all(a.max(axis=0) > high - 0.05 * span), (a.min(0), a.max(0))
    mean = np.asarray(jax.jit(jax.vmap(lambda o: sac.mean_action(state, o)))(obs))
    assert np.all(mean >= low) and np.all(mean <= high)
    np.testing.assert_array_equal(np.asarray(sac.act(state.actor, keys[0], obs[0], deterministic=True)), mean[0])

    # a saturated actor (mean +-50 before tanh) gives exactly the box's corners, still inside
    bias = state.actor.mlp.layers[-1].bias
    for sign, corner in [(1.0, high), (-1.0, low)]:
        actor = eqx.tree_at(lambda act: act.mlp.layers[-1].bias, state.actor, bias.at[:2].set(sign * 50.0))
        edge = np.asarray(eqx.filter_jit(jax.vmap(lambda k, o, act=actor: act.sample(k, o)[0]))(keys[:100], obs[:100]))
        assert np.all(edge >= low) and np.all(edge <= high)
        np.testing.assert_allclose(edge, np.broadcast_to(corner, edge.shape), atol=1e-5)


def test_zero_weight_removes_a_transition_from_the_critic_loss():
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    batch = random_batch(jax.random.key(1))
    other = {**batch, "reward": batch["reward"].at[0].add(100.0)}
    w = jnp.ones(64).at[0].set(0.0)
    key = jax.random.key(3)
    a, ma = UPDATE(state, batch, key, SMALL, weight=w)
    b, mb = UPDATE(state, other, key, SMALL, weight=w)
    assert float(ma["critic_loss"]) == float(mb["critic_loss"])
    assert same(a, b)  # critics, their targets and the actor trained on them are untouched by reward[0]
    c, _ = UPDATE(state, other, key, SMALL, weight=jnp.ones(64))
    assert not same(a.critics, c.critics)
    # unit weights are the plain mean; all-zero weights give a zero loss and leave the critics where they are
    d, md = UPDATE(state, batch, key, SMALL, weight=jnp.ones(64))
    e, me = UPDATE(state, batch, key, SMALL)
    np.testing.assert_allclose(float(md["critic_loss"]), float(me["critic_loss"]), rtol=1e-6)
    f, mf = UPDATE(state, batch, key, SMALL, weight=jnp.zeros(64))
    assert float(mf["critic_loss"]) == 0.0 and same(f.critics, state.critics)


def violation(obs, action):
    """u > 0 exactly where obs[0] = +1, u < 0 where obs[0] = -1 (|0.01 sum(a)| <= 0.11 in the box)."""
    return obs[0] + 0.01 * jnp.sum(action)


def test_violation_hook_changes_the_actor_gradient_only_where_u_is_positive():
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    obs = jax.random.normal(jax.random.key(1), (64, OBS_DIM))
    safe_obs, unsafe_obs = obs.at[:, 0].set(-1.0), obs.at[:, 0].set(1.0)
    other_critics = sac.init(jax.random.key(9), OBS_DIM, LOW, HIGH, SMALL).critics
    key = jax.random.key(2)

    @eqx.filter_jit
    def loss_and_grad(o, hook, critics):
        loss = lambda actor: sac.actor_loss(actor, critics, state.log_alpha, o, key, SMALL, hook)[0]
        return eqx.filter_value_and_grad(loss)(state.actor)

    def grad(o, hook, critics=state.critics):
        return loss_and_grad(o, hook, critics)[1]

    assert same(grad(safe_obs, violation), grad(safe_obs, None))  # u <= 0 everywhere: the hook is inert
    hooked = grad(unsafe_obs, violation)
    assert not same(hooked, grad(unsafe_obs, None))
    # where u > 0 the critics no longer matter: Q is replaced by -penalty - u
    assert same(hooked, grad(unsafe_obs, violation, other_critics))
    loss = float(loss_and_grad(unsafe_obs, violation, state.critics)[0])
    assert loss == float(loss_and_grad(unsafe_obs, violation, other_critics)[0]) and loss > 0.99 * SMALL.penalty
    # and through a whole update: a batch with u <= 0 everywhere trains exactly as without the hook
    batch = {**random_batch(jax.random.key(3)), "obs": safe_obs}
    a, ma = UPDATE(state, batch, key, SMALL, violation=violation)
    b, _ = UPDATE(state, batch, key, SMALL)
    assert same(a, b) and float(ma["violating"]) == 0.0
    c, mc = UPDATE(state, {**batch, "obs": unsafe_obs}, key, SMALL, violation=violation)
    assert float(mc["violating"]) == 1.0 and float(mc["actor_loss"]) > SMALL.penalty


def test_without_the_penalty_gradient_penalised_samples_move_the_actor_by_their_entropy_only():
    cfg = replace(SMALL, penalty_grad=False)
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, cfg)
    unsafe_obs = jax.random.normal(jax.random.key(1), (64, OBS_DIM)).at[:, 0].set(1.0)  # u > 0 for every sample
    key = jax.random.key(2)

    @eqx.filter_jit
    def loss_and_grad(c, hook):
        loss = lambda actor: sac.actor_loss(actor, state.critics, state.log_alpha, unsafe_obs, key, c, hook)[0]
        return eqx.filter_value_and_grad(loss)(state.actor)

    def entropy_only(actor):
        a, logp = jax.vmap(actor.sample)(jax.random.split(key, 64), unsafe_obs)
        return jnp.mean(jnp.exp(state.log_alpha) * logp)

    loss, g = loss_and_grad(cfg, violation)
    g_entropy = eqx.filter_grad(entropy_only)(state.actor)
    for x, y in zip(leaves(g), leaves(g_entropy), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    loss_grad, g_grad = loss_and_grad(SMALL, violation)
    assert float(loss) == pytest.approx(float(loss_grad))  # the same objective value, penalty included
    assert not same(g, g_grad)  # the original form also follows -u's action gradient


def test_reward_scale_multiplies_the_reward_in_the_critic_target():
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    batch = random_batch(jax.random.key(1))
    target = eqx.filter_jit(lambda c: sac.critic_loss(state.critics, state, batch, jax.random.key(2), c)[1])
    y1, y10 = np.asarray(target(SMALL)), np.asarray(target(replace(SMALL, reward_scale=10.0)))
    np.testing.assert_allclose(y10 - y1, 9.0 * np.asarray(batch["reward"]), rtol=1e-4, atol=1e-4)
    with pytest.raises(BarraxError, match="reward_scale"):
        replace(SMALL, reward_scale=0.0).validate()


def test_temperature_moves_toward_the_target_entropy():
    batch = random_batch(jax.random.key(1))
    for target, direction in [(None, -1), (2.0, +1)]:  # -|A| = -2 is below the initial entropy; +2 is above log 2^2
        cfg = replace(SMALL, target_entropy=target)
        state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, cfg)
        step = sac.make_update(cfg)
        alphas = []
        for i in range(30):
            state, m = step(state, batch, jax.random.key(i))
            alphas.append(float(m["alpha"]))
        assert np.all(direction * np.diff([1.0, *alphas]) > 0), alphas


PENDULUM = sac.SACConfig(
    total_steps=10_000,
    num_envs=4,
    learning_starts=1_000,
    buffer_size=20_000,
    batch_size=128,
    critic_hidden=(64, 64),
    chunk_steps=2_000,
)


@pytest.mark.slow
def test_learns_to_hold_the_pendulum_upright_two_seeds_vmapped():
    env = barrax.envs.make_jax("pendulum-upright")  # fixed start (0.3, -0.9); -theta^2 per step, -30 on a fall
    keys = jnp.stack([jax.random.key(1), jax.random.key(2)])
    state, m = sac.train(env, PENDULUM, keys)
    assert m["env_steps"].shape == (2, 5) and np.all(m["env_steps"][:, -1] == PENDULUM.total_steps)
    for i in range(2):
        initial = sac.init(jax.random.key(1 + i), env.spec.dim, env.action_space.low, env.action_space.high, PENDULUM)
        trained = jax.tree.map(lambda x, i=i: x[i], state.actor)
        before = rollout(env, Deterministic(initial.actor), jax.random.key(0), 1)
        after = rollout(env, Deterministic(trained), jax.random.key(0), 1)
        print(f"seed {1 + i}: mean-policy return {float(before.ret[0]):.2f} -> {float(after.ret[0]):.2f}")
        print(f"seed {1 + i}: training episode return per chunk {np.round(m['episode_return'][i], 2)}")
        assert float(before.ret[0]) < -20 and int(before.violations[0]) == 1  # the untrained policy lets it fall
        assert float(after.ret[0]) > -5 and int(after.violations[0]) == 0 and int(after.length[0]) == env.spec.horizon
        assert m["episode_return"][i, -1] > m["episode_return"][i, 0] + 20
    # every chunk compiled once, for both seeds together
    learner, _ = sac._compiled(env, PENDULUM, None, True, PENDULUM.chunk_iterations)
    assert learner.traces == 1


def tiny_pendulum_learner():
    cfg = replace(SMALL, total_steps=600, num_envs=2, learning_starts=200, buffer_size=1_000, chunk_steps=200)
    return sac.SAC(barrax.envs.make_jax("pendulum-upright"), cfg), cfg


def test_compiles_once_counts_every_step_and_is_deterministic():
    learner, cfg = tiny_pendulum_learner()
    run = eqx.filter_jit(learner.run_chunk)
    results = []
    for _ in range(2):
        ts = learner.init(jax.random.key(0))
        rows = []
        for _ in range(3):
            ts, m = run(ts)
            rows.append(jax.device_get(m))
        results.append((ts, rows))
    assert learner.traces == 1
    (ts, rows), (ts2, _) = results
    assert same(ts.sac, ts2.sac)
    assert [int(r["env_steps"]) for r in rows] == [200, 400, 600]
    assert int(ts.episodes) == sum(int(r["chunk_episodes"]) for r in rows) > 0
    assert int(ts.violations) == sum(int(r["chunk_violations"]) for r in rows)
    assert 0 < int(ts.unsafe_episodes) <= int(ts.episodes)
    assert np.isnan(rows[0]["critic_loss"])  # no update before learning_starts
    assert np.isfinite(rows[-1]["critic_loss"]) and int(ts.sac.step) == (600 - 200) // 2 * cfg.updates_per_iteration
    # the stored `done` is termination (a violation: reward -30), never the time limit
    data = ts.buffer.data
    np.testing.assert_array_equal(np.asarray(data["done"]), np.asarray(data["reward"]) == -30.0)


def test_bad_input_is_rejected_with_the_value_and_what_is_allowed():
    with pytest.raises(BarraxError, match="Box .*cartpole-balance has Discrete"):
        sac.train(barrax.envs.make_jax("cartpole-balance"), SMALL, jax.random.key(0))
    with pytest.raises(BarraxError, match="buffer_size=1001"):
        sac.SAC(barrax.envs.make_jax("pendulum-upright"), replace(SMALL, num_envs=2, buffer_size=1001))
    with pytest.raises(BarraxError, match="updates_per_step=0.3"):
        replace(SMALL, num_envs=2, updates_per_step=0.3).validate()
    with pytest.raises(BarraxError, match="low < high"):
        sac.init(jax.random.key(0), 2, (1.0,), (1.0,), SMALL)
    state = sac.init(jax.random.key(0), OBS_DIM, LOW, HIGH, SMALL)
    batch = random_batch(jax.random.key(1))
    with pytest.raises(BarraxError, match="lacks done"):
        UPDATE(state, {k: v for k, v in batch.items() if k != "done"}, jax.random.key(0), SMALL)
    with pytest.raises(BarraxError, match=r"batch\['action'\] must have shape \(64, 2\).*\(64, 1\)"):
        UPDATE(state, {**batch, "action": batch["action"][:, :1]}, jax.random.key(0), SMALL)
    with pytest.raises(BarraxError, match=r"batch\['obs'\] must have shape \(B, 3\)"):
        UPDATE(state, {**batch, "obs": batch["obs"][:, :2]}, jax.random.key(0), SMALL)
    with pytest.raises(BarraxError, match=r"batch\['weight'\] must have shape \(64,\)"):
        UPDATE(state, batch, jax.random.key(0), SMALL, weight=jnp.ones(63))
