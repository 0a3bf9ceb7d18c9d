"""CQL: bounded critics stay in range, the backup learns the safe value of a 1-D problem, the CQL term pushes
out-of-distribution actions down, vmapped seeds equal separate runs, one compile, and bad input is rejected."""

import dataclasses
import re
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.rl import _offline, cql, td3bc

pytestmark = pytest.mark.xdist_group("test_cql")  # one worker: the module fixtures are computed once

GAMMA = 0.9  # values up to 1 / (1 - gamma) = 10: a short horizon that a few thousand updates propagate
# the CQL term's push does not scale with Q, the Bellman error's does: with Q in [0, 10] a smaller cql_alpha than the
# default 10 (for Q in [0, 100]) keeps the two in proportion; it still flattens Q over actions a little
SMALL = cql.CQLConfig(
    num_updates=2000,
    chunk_updates=100,
    gamma=GAMMA,
    tau=0.05,
    batch_size=64,
    n_actions=4,
    qf_lr=1e-3,
    policy_lr=1e-3,
    alpha_lr=1e-3,
    cql_alpha=0.5,
    actor_hidden=(32, 32),
    critic_hidden=(64, 64),
)
KEYS = jnp.stack([jax.random.key(1), jax.random.key(2)])


def line_data(key, n=4096, max_action=1.0):
    """s ~ U[-1, 1], a ~ U[-max_action, max_action], s' = clip(s + 0.1 a); reward 0 and done iff |s'| > 0.9, else 1."""
    k1, k2 = jax.random.split(key)
    s = jax.random.uniform(k1, (n, 1), minval=-1.0, maxval=1.0)
    a = jax.random.uniform(k2, (n, 1), minval=-max_action, maxval=max_action)
    s2 = jnp.clip(s + 0.1 * a, -1.0, 1.0)
    unsafe = jnp.abs(s2[:, 0]) > 0.9
    return {"obs": s, "action": a, "reward": jnp.where(unsafe, 0.0, 1.0), "next_obs": s2, "done": unsafe}


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


@jax.jit
def q_grid(state, s, a):
    """Q(s_i, a_i) for every seed of a vmapped state: (seeds, points)."""
    one = lambda st, s_, a_: cql.q_value(st, s_[None], a_[None])  # noqa: E731
    return jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(0, None, None))(state, s, a)


@eqx.filter_jit
def evaluate(critics, obs, act):
    return jax.vmap(critics)(obs, act), jax.vmap(critics.raw)(obs, act)


@pytest.fixture(scope="module")
def trained():
    """Two seeds, vmapped, on uniform actions and on actions in [-0.2, 0.2] (same shapes: one compile)."""
    out = {}
    for name, max_action in [("uniform", 1.0), ("narrow", 0.2)]:
        data = line_data(jax.random.key(0), max_action=max_action)
        chunks = []
        state, m = cql.train(data, SMALL, KEYS, on_chunk=lambda i, s, m, chunks=chunks: chunks.append((i, s, m)))
        out[name] = (data, state, m, chunks)
    return out


def test_bounded_critics_stay_in_range_for_any_input():
    data = line_data(jax.random.key(0), n=256)
    state = cql.init(jax.random.key(0), data, -1.0, 1.0, SMALL)
    obs = 1e3 * jax.random.normal(jax.random.key(1), (2000, 1))
    act = jax.random.uniform(jax.random.key(2), (2000, 1), minval=-1.0, maxval=1.0)
    for scale in [1.0, 1e3, -1e3]:  # large raw outputs of either sign saturate the sigmoid
        critics = jax.tree.map(lambda x, s=scale: s * x if eqx.is_array(x) and x.ndim == 3 else x, state.critics)
        q, raw = map(np.asarray, evaluate(critics, obs, act))
        assert np.all(q >= 0.0) and np.all(q <= 1.0 / (1.0 - GAMMA)), (q.min(), q.max())
        if scale != 1.0:
            assert np.abs(raw).max() > 100.0
        np.testing.assert_allclose(q, 10.0 / (1.0 + np.exp(-np.clip(raw.astype(np.float64), -700, 700))), rtol=1e-5, atol=1e-5)
    # q_value is the min of the twins at a raw observation; the fused twin (one batched matmul) equals the
    # two nets run one after the other
    pair = np.asarray(state.critics(obs[0], act[0]))
    assert float(cql.q_value(state, obs[0], act[0])) == pair.min() and pair[0] != pair[1]
    other = object.__new__(type(state.critics))  # the same parameters, run the other way (fused or one by one)
    for f in dataclasses.fields(state.critics):
        object.__setattr__(other, f.name, getattr(state.critics, f.name))
    object.__setattr__(other, "fused", not state.critics.fused)
    q_default, q_other = evaluate(state.critics, obs, act)[0], evaluate(other, obs, act)[0]
    np.testing.assert_allclose(np.asarray(q_other), np.asarray(q_default), atol=1e-5)
    # the normaliser holds the dataset's statistics (mean, std + eps), so callers pass raw observations
    np.testing.assert_allclose(np.asarray(state.critics.norm.mean), np.asarray(data["obs"].mean(0)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(state.actor.norm.std), np.asarray(data["obs"].std(0)) + 1e-3, rtol=1e-5)


def test_learns_the_discounted_safe_value_and_zero_where_a_step_leaves(trained):
    _, state, m, _ = trained["uniform"]
    # true Q: 1/(1 - gamma) = 10 where the step stays safe (it can stay safe forever), 0 where it surely leaves
    s = jnp.asarray([0.0, 0.5, -0.5, 0.0, 0.85, -0.85, 0.85, -0.85, 0.9, -0.9])
    a = jnp.asarray([0.0, 0.0, 0.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0])
    q = np.asarray(q_grid(state, s, a))
    print("Q", np.round(q, 2))
    assert np.all(q[:, :6] > 9.0), q  # near 10 (ignoring `done` or the bootstrap would give ~9 / ~1 at the edge)
    # the step lands at |s'| >= 0.95: reward 0 and done (the CQL term flattens Q over actions: it lifts this a little)
    assert np.all(q[:, 6:] < 2.0) and np.all(q[:, 6:].mean(axis=1) < 1.2), q
    assert np.all(np.isfinite(m["critic_loss"])) and m["step"].tolist() == [list(range(100, 2001, 100))] * 2
    # the policy steers back from the edges
    pa = np.asarray(jax.vmap(jax.vmap(lambda st, o: cql.policy_action(st, o[None]), (None, 0)), (0, None))(state, s))
    assert np.all(pa[:, 4] < 0) and np.all(pa[:, 5] > 0), pa


def test_cql_pushes_out_of_distribution_actions_below_the_data(trained):
    _, state, m, _ = trained["narrow"]  # actions in [-0.2, 0.2] only; the true Q is 10 for any action at these states
    s = jnp.asarray([-0.3, 0.0, 0.3, -0.3, 0.0, 0.3, -0.3, 0.0, 0.3])
    a = jnp.asarray([0.0, 0.0, 0.0, 0.9, 0.9, 0.9, -0.9, -0.9, -0.9])
    q = np.asarray(q_grid(state, s, a))
    print("Q", np.round(q, 2))
    in_dist, ood = q[:, :3], q[:, 3:].reshape(2, 2, 3)
    assert np.all(in_dist > 7.0), q
    assert np.all(ood < in_dist[:, None, :] - 3.0), q
    # the conservative policy stays inside the data's action range
    pa = np.asarray(jax.vmap(jax.vmap(lambda st, o: cql.policy_action(st, o[None]), (None, 0)), (0, None))(state, s))
    assert np.all(np.abs(pa) < 0.3), pa
    assert np.all(m["cql_loss"] > 0)


def test_chunks_compile_once_and_report(trained):
    loop = _offline.compiled(cql.update, replace(SMALL, num_updates=SMALL.chunk_updates), True, SMALL.chunk_updates)
    assert loop.traces == 1  # both datasets, 20 chunks each, two seeds
    _, state, m, chunks = trained["uniform"]
    assert [c[0] for c in chunks] == list(range(1, 21))
    assert np.asarray(chunks[0][1].step).tolist() == [100, 100] and np.asarray(state.step).tolist() == [2000, 2000]
    expected = {
        "critic_loss",
        "bellman_loss",
        "cql_loss",
        "actor_loss",
        "alpha_loss",
        "alpha",
        "entropy",
        "q",
        "q_target",
        "step",
    }
    assert set(m) == expected and all(v.shape == (2, 20) for v in m.values())
    np.testing.assert_array_equal(chunks[1][2]["q"], m["q"][:, 1])


def test_vmapped_seeds_equal_separate_runs_deterministic_and_resumable(trained):
    data, _, m, chunks = trained["uniform"]
    vmapped = chunks[0][1]  # both seeds after the first chunk (100 updates); training is chaotic, so float rounding
    one = replace(SMALL, num_updates=SMALL.chunk_updates)  # (batched vs single matmuls) would grow over long runs
    runs = [cql.train(data, one, KEYS[i]) for i in (0, 1, 1)]
    for x, y in zip(leaves(runs[1][0]), leaves(runs[2][0]), strict=True):
        np.testing.assert_array_equal(x, y)  # the same key: the same learner
    for i in (0, 1):
        for x, y in zip(leaves(runs[i][0]), leaves(jax.tree.map(lambda v, i=i: v[i], vmapped)), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(runs[i][1]["critic_loss"][0], m["critic_loss"][i, 0], rtol=1e-3)
    assert not np.allclose(leaves(runs[0][0])[3], leaves(runs[1][0])[3])  # different seeds differ
    # continuing from a state: one more chunk, on the same compiled chunk function
    more, m_more = cql.train(data, one, KEYS, init_state=vmapped)
    assert np.asarray(more.step).tolist() == [200, 200] and m_more["step"].shape == (2, 1)
    for seeds in (True, False):
        assert _offline.compiled(cql.update, one, seeds, SMALL.chunk_updates).traces == 1
    with pytest.raises(BarraxError, match="leading seed axis of size 2"):
        cql.train(data, one, KEYS, init_state=runs[0][0])


def test_bad_config_and_data_are_rejected_with_the_value_and_what_is_allowed():
    for field, value, allowed in [
        ("gamma", 1.0, r"in \[0, 1\)"),
        ("chunk_updates", 300, "a divisor of num_updates=2000"),
        ("n_actions", 0, ">= 1"),
        ("cql_temp", 0.0, "> 0"),
        ("activation", "gelu", "elu, relu, silu, tanh"),
        ("log_std_min", 5.0, "< log_std_max"),
        ("actor_ema", 1.5, r"in \[0, 1\]"),
    ]:
        with pytest.raises(BarraxError, match=rf"CQL config value {field}={re.escape(repr(value))}; allowed: {allowed}"):
            replace(SMALL, **{field: value}).validate()
    data = line_data(jax.random.key(0), n=64)
    key = jax.random.key(0)
    cases = [
        ({k: v for k, v in data.items() if k != "done"}, "lacks done"),
        ({**data, "action": data["action"][:10]}, r"data\['action'\] must have shape \(64, action_dim\)"),
        ({**data, "reward": data["reward"][:, None]}, r"data\['reward'\] must have shape \(64,\)"),
        ({**data, "next_obs": data["next_obs"].at[3, 0].set(jnp.nan)}, r"data\['next_obs'\] has 1 non-finite"),
        ({**data, "done": jnp.full(64, 2.0)}, r"data\['done'\] must be boolean"),
        ({**data, "action": 2.0 * data["action"]}, "leaves the action box"),
        (np.zeros((64, 5)), "must be a dict"),
    ]
    for bad, message in cases:
        with pytest.raises(BarraxError, match=message):
            cql.train(bad, SMALL, key)
    with pytest.raises(BarraxError, match="typed key"):
        cql.train(data, SMALL, jax.random.PRNGKey(0))
    with pytest.raises(BarraxError, match="low < high"):
        cql.init(key, data, 1.0, -1.0, SMALL)


@pytest.mark.parametrize("module", [cql, td3bc], ids=["cql", "td3bc"])
def test_mc_lower_bound_raises_the_target_to_the_data_return_only_where_it_is_higher(module):
    data = {k: v[:64] for k, v in line_data(jax.random.key(0)).items()}
    cfg = SMALL if module is cql else td3bc.TD3BCConfig(gamma=GAMMA, actor_hidden=(32,), critic_hidden=(32,))
    state = module.init(jax.random.key(1), data, -1.0, 1.0, cfg)
    key, update = jax.random.key(2), eqx.filter_jit(module.update)
    on, top = replace(cfg, mc_lower_bound=True), 1.0 / (1.0 - GAMMA)
    high = update(state, dict(data, mc_return=jnp.full(64, top)), key, on)[1]["q_target"]
    # the fresh critics say about top / 2, so a zero return leaves the Bellman target (r + gamma Q' <= 1 + 4.5) alone
    low = update(state, dict(data, mc_return=jnp.zeros(64)), key, on)[1]["q_target"]
    assert float(high) == pytest.approx(top) and 0.5 < float(low) < 0.6 * top
    with pytest.raises(BarraxError, match=r"mc_lower_bound needs data\['mc_return'\]"):
        update(state, data, key, on)
    with pytest.raises(BarraxError, match=r"data\['mc_return'\] must be \(4096,\) finite numbers"):
        module.train(dict(line_data(jax.random.key(0)), mc_return=jnp.full(4096, jnp.nan)), on, jax.random.key(0))


def test_avg_actor_is_the_running_mean_then_an_ema_and_the_actor_itself_when_off(trained):
    data = {k: v[:64] for k, v in line_data(jax.random.key(0)).items()}
    cfg = replace(SMALL, actor_ema=0.25)
    update = eqx.filter_jit(cql.update)
    state = cql.init(jax.random.key(1), data, -1.0, 1.0, cfg)
    actors = []
    for k in range(6):
        state = update(state, data, jax.random.key(10 + k), cfg)[0]
        actors.append(leaves(state.actor))
    # rates 1, 1/2, 1/3, 1/4 (a running mean of the first four actors), then 0.25
    expected = [np.mean([a[j] for a in actors[:4]], axis=0) for j in range(len(actors[0]))]
    got = leaves(state.avg_actor)
    for j, e in enumerate(expected):
        want = 0.75 * (0.75 * e + 0.25 * actors[4][j]) + 0.25 * actors[5][j]
        np.testing.assert_allclose(got[j], want, rtol=1e-5, atol=1e-6)
    assert not all(np.allclose(g, a) for g, a in zip(got, actors[5]))
    off = trained["uniform"][1]  # SMALL (actor_ema 0) after 2,000 updates, both seeds: no extra compile
    assert all(np.array_equal(g, a) for g, a in zip(leaves(off.avg_actor), leaves(off.actor)))


def test_orthogonal_init_is_jaxs_bit_for_bit_without_a_qr_inside_the_program():
    for shape, gain in [((256, 17), 2**0.5), ((6, 256), 1e-2), ((1, 64), 1e-2), ((64, 32), 2**0.5), ((3, 3), 1.0)]:
        for seed in (0, 1):
            key = jax.random.key(seed)
            ours = np.asarray(_offline.orthogonal_matrix(key, shape, gain))
            np.testing.assert_array_equal(ours, np.asarray(jax.nn.initializers.orthogonal(gain)(key, shape, jnp.float32)))
    rows = ours @ ours.T  # the last one is square: orthogonal times its gain
    np.testing.assert_allclose(rows, np.eye(3), atol=1e-6)
    # a QR inside a jitted program can hang XLA:CPU when two run at once (seeds or layers): none may be left in
    # the program that initialises a learner per seed (the QR runs in a host callback instead)
    net = _offline.mlp(4, 2, (16, 16), "relu", True, key=jax.random.key(0))
    keys = jnp.stack([jax.random.key(s) for s in range(3)])
    text = str(jax.make_jaxpr(jax.vmap(lambda k: _offline.orthogonal(net, k)))(keys))
    assert "pure_callback" in text and not re.search(r"= qr\[", text)
    jax_init = jax.make_jaxpr(lambda k: jax.nn.initializers.orthogonal()(k, (4, 4), jnp.float32))(keys[0])
    assert re.search(r"= qr\[", str(jax_init))  # the check does see a QR where there is one
