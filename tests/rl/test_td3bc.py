"""TD3+BC: the backup learns the safe value of a 1-D problem with bounded critics, the behaviour-cloning term pulls
the actor to a deterministic behaviour policy, the actor is delayed, vmapped seeds equal separate runs, one compile,
and bad input is rejected."""

import re
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.rl import _offline, td3bc

pytestmark = pytest.mark.xdist_group("test_td3bc")  # one worker: the module fixtures are computed once

GAMMA = 0.9  # values up to 1 / (1 - gamma) = 10
SMALL = td3bc.TD3BCConfig(
    num_updates=2000,
    chunk_updates=100,
    gamma=GAMMA,
    tau=0.05,
    batch_size=64,
    actor_lr=1e-3,
    critic_lr=1e-3,
    actor_hidden=(32, 32),
    critic_hidden=(64, 64),
)
# on one-action-per-state data the critic extrapolates freely off the data's line; alpha 2.5 can let its slope beat
# the BC term at some states (and should where the behaviour is unsafe), so the BC check weights Q less
BC = replace(SMALL, alpha=0.1)
KEYS = jnp.stack([jax.random.key(1), jax.random.key(2)])


def behaviour(s):
    """The deterministic behaviour policy of the BC dataset."""
    return jnp.clip(0.2 - 0.8 * s, -1.0, 1.0)


def line_data(key, n=4096, policy=None):
    """s ~ U[-1, 1], a ~ U[-1, 1] (or policy(s)), s' = clip(s + 0.1 a); reward 0 and done iff |s'| > 0.9, else 1."""
    k1, k2 = jax.random.split(key)
    s = jax.random.uniform(k1, (n, 1), minval=-1.0, maxval=1.0)
    a = jax.random.uniform(k2, (n, 1), minval=-1.0, maxval=1.0) if policy is None else policy(s)
    s2 = jnp.clip(s + 0.1 * a, -1.0, 1.0)
    unsafe = jnp.abs(s2[:, 0]) > 0.9
    return {"obs": s, "action": a, "reward": jnp.where(unsafe, 0.0, 1.0), "next_obs": s2, "done": unsafe}


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


@jax.jit
def q_grid(state, s, a):
    one = lambda st, s_, a_: td3bc.q_value(st, s_[None], a_[None])  # noqa: E731
    return jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(0, None, None))(state, s, a)


@jax.jit
def actions(state, s):
    return jax.vmap(jax.vmap(lambda st, o: td3bc.policy_action(st, o[None])[0], (None, 0)), (0, None))(state, s)


@pytest.fixture(scope="module")
def trained():
    """Two seeds, vmapped, on uniform random actions, and on the behaviour policy with a smaller alpha."""
    out = {}
    for name, policy, cfg in [("uniform", None, SMALL), ("behaviour", behaviour, BC)]:
        data = line_data(jax.random.key(0), policy=policy)
        chunks = []
        state, m = td3bc.train(data, cfg, KEYS, on_chunk=lambda i, s, m, chunks=chunks: chunks.append(s))
        out[name] = (state, m, data, chunks)
    return out


def test_learns_the_discounted_safe_value_in_bounds(trained):
    state, m, _, _ = trained["uniform"]
    s = jnp.asarray([0.0, 0.5, -0.5, 0.0, 0.85, -0.85, 0.85, -0.85])
    a = jnp.asarray([0.0, 0.0, 0.0, 1.0, -1.0, 1.0, 1.0, -1.0])
    q = np.asarray(q_grid(state, s, a))
    print("Q", np.round(q, 2))
    assert np.all(q[:, :6] > 9.0), q  # true value 1/(1 - gamma) = 10: the step is safe and so is what follows
    assert np.all(q[:, 6:] < 1.0), q  # the step lands at |s'| = 0.95: reward 0 and done
    # bounded for any input, including far outside the data
    far = 1e3 * jax.random.normal(jax.random.key(3), (2, 500))
    q_far = np.asarray(q_grid(state, far[0], far[1]))
    assert np.all(q_far >= 0.0) and np.all(q_far <= 1.0 / (1.0 - GAMMA))
    assert m["step"].tolist() == [list(range(100, 2001, 100))] * 2 and np.all(np.isfinite(m["actor_loss"]))


def test_behaviour_cloning_pulls_the_actor_to_the_data_policy(trained):
    state, m, _, _ = trained["behaviour"]
    s = jnp.linspace(-0.8, 0.8, 17)
    pa = np.asarray(actions(state, s))
    err = np.abs(pa - np.asarray(behaviour(s))[None])
    print("max |mu - pi_b|", err.max(axis=1))
    assert np.all(err < 0.1), err
    assert np.all(m["bc_loss"][:, -1] < 0.01), m["bc_loss"]
    # with uniform data the same actor is not pulled there (the check is about the data, not the init)
    other = np.abs(np.asarray(actions(trained["uniform"][0], s)) - np.asarray(behaviour(s))[None])
    assert np.all(other.max(axis=1) > 0.3), other


def test_chunks_compile_once(trained):
    loop = _offline.compiled(td3bc.update, replace(SMALL, num_updates=SMALL.chunk_updates), True, SMALL.chunk_updates)
    assert loop.traces == 1  # 20 chunks, two seeds


def test_the_actor_and_targets_move_every_second_update():
    data = line_data(jax.random.key(0), n=256)
    state = td3bc.init(jax.random.key(0), data, -1.0, 1.0, SMALL)
    step = td3bc.make_update(SMALL)
    batch = jax.tree.map(lambda x: x[:64], data)
    one, m1 = step(state, batch, jax.random.key(1))
    two, m2 = step(one, batch, jax.random.key(2))
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))  # noqa: E731
    assert (
        not same(one.critics, state.critics) and same(one.actor, state.actor) and same(one.target_critics, state.target_critics)
    )
    assert np.isnan(float(m1["actor_loss"])) and np.isfinite(float(m2["actor_loss"]))
    assert not same(two.actor, one.actor) and not same(two.target_actor, one.target_actor)
    assert not same(two.target_critics, one.target_critics)
    # the normaliser is the dataset's and is never trained or averaged
    np.testing.assert_array_equal(np.asarray(two.target_actor.norm.mean), np.asarray(state.actor.norm.mean))


def test_avg_actor_averages_the_actor_after_each_actor_update_and_is_the_actor_itself_when_off():
    data = jax.tree.map(lambda x: x[:64], line_data(jax.random.key(0), n=256))
    cfg = replace(SMALL, actor_ema=0.25)
    step = td3bc.make_update(cfg)
    state = td3bc.init(jax.random.key(1), data, -1.0, 1.0, cfg)
    actors = []
    for k in range(12):
        before = leaves(state.avg_actor)
        state = step(state, data, jax.random.key(10 + k))[0]
        if k % 2 == 1:  # an actor update (policy_delay 2)
            actors.append(leaves(state.actor))
        else:  # the critic-only updates leave the average alone
            assert all(np.array_equal(g, b) for g, b in zip(leaves(state.avg_actor), before, strict=True))
    # rates 1, 1/2, 1/3, 1/4 over the first four actor updates (their running mean), then 0.25
    got = leaves(state.avg_actor)
    for j in range(len(got)):
        mean4 = np.mean([a[j] for a in actors[:4]], axis=0)
        want = 0.75 * (0.75 * mean4 + 0.25 * actors[4][j]) + 0.25 * actors[5][j]
        np.testing.assert_allclose(got[j], want, rtol=1e-5, atol=1e-6)
    assert not all(np.allclose(g, a) for g, a in zip(got, actors[5]))
    off = state0 = td3bc.init(jax.random.key(1), data, -1.0, 1.0, SMALL)
    step_off = td3bc.make_update(SMALL)
    for k in range(2):
        off = step_off(off, data, jax.random.key(10 + k))[0]
    assert all(np.array_equal(g, a) for g, a in zip(leaves(off.avg_actor), leaves(off.actor)))
    assert not all(np.array_equal(g, a) for g, a in zip(leaves(off.actor), leaves(state0.actor)))


def test_vmapped_seeds_equal_separate_runs_and_a_key_is_deterministic(trained):
    _, m, data, chunks = trained["uniform"]
    vmapped = chunks[0]  # both seeds after the first chunk of 100 updates (rounding differences grow in long runs)
    one = replace(SMALL, num_updates=SMALL.chunk_updates)
    runs = [td3bc.train(data, one, KEYS[i]) for i in (0, 1, 1)]
    for x, y in zip(leaves(runs[1][0]), leaves(runs[2][0]), strict=True):
        np.testing.assert_array_equal(x, y)
    for i in (0, 1):
        for x, y in zip(leaves(runs[i][0]), leaves(jax.tree.map(lambda v, i=i: v[i], vmapped)), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(runs[i][1]["critic_loss"][0], m["critic_loss"][i, 0], rtol=1e-3)
    assert _offline.compiled(td3bc.update, one, False, SMALL.chunk_updates).traces == 1


def test_bad_config_and_data_are_rejected():
    for field, value, allowed in [
        ("policy_delay", 0, ">= 1"),
        ("tau", 0.0, r"in \(0, 1\]"),
        ("chunk_updates", 3000, "a divisor of num_updates=2000"),
        ("critic_hidden", (), "a non-empty tuple"),
        ("actor_ema", -0.1, r"in \[0, 1\]"),
    ]:
        with pytest.raises(BarraxError, match=rf"TD3\+BC config value {field}={re.escape(repr(value))}; allowed: {allowed}"):
            replace(SMALL, **{field: value}).validate()
    data = line_data(jax.random.key(0), n=64)
    with pytest.raises(BarraxError, match=r"data\['obs'\] has 1 non-finite"):
        td3bc.train({**data, "obs": data["obs"].at[0, 0].set(jnp.inf)}, SMALL, jax.random.key(0))
    with pytest.raises(BarraxError, match="lacks reward"):
        td3bc.train({k: v for k, v in data.items() if k != "reward"}, SMALL, jax.random.key(0))
    with pytest.raises(BarraxError, match="one key or a 1-D stack"):
        td3bc.train(data, SMALL, jax.random.split(jax.random.key(0), (2, 2)))
