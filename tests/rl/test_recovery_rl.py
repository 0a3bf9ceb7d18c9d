"""RecoveryRL: the recovery switch executes pi_rec exactly where Q_risk > eps_risk and counts it; every online step
(exploration and evaluation) and violation is counted, the offline data separately; a tiny run compiles once and a
checkpointed run resumed after chunk 1 is the uninterrupted one; a NaN env state stops training naming the env."""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.checkpoints import Checkpointing, Interval
from barrax.data import offline_mixed as om
from barrax.envs.pendulum import Pendulum
from barrax.rl import recovery_rl as rrl
from barrax.rl import safety_critic as sc

ENV = barrax.envs.make_jax("pendulum-upright")
TINY = rrl.RecoveryRLConfig(
    sac=replace(
        rrl.RRL_SAC,
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        batch_size=64,
        total_steps=2_000,
        num_envs=2,
        chunk_steps=1_000,
        learning_starts=200,
        buffer_size=4_000,
    ),
    critic=sc.SafetyCriticConfig(hidden=(32, 32), batch_size=64, tau=0.005),
    recovery_hidden=(32, 32),
    pretrain_steps=300,
    risk_buffer_size=8_000,
    eval_episodes=2,
    offline=om.MixedDataConfig(steps=2_000),
)
"""2,000 exploration steps in 2 chunks, 2,000 offline steps."""


def leaves(tree):
    raw = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return [np.asarray(raw(x)) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def theta_critic(critic: sc.SafetyCritic) -> sc.SafetyCritic:
    """Both twins' logit = 100 relu(theta) - 3: Q_risk ~ 0.05 for theta <= 0 and ~ 1 for theta >= 0.06, any action."""

    def net(mlp):
        layers = []
        for i, layer in enumerate(mlp.layers):
            w, b = jnp.zeros_like(layer.weight), jnp.zeros_like(layer.bias)
            w = w.at[0, 0].set(100.0 if i == len(mlp.layers) - 1 else 1.0)
            b = b.at[0].set(-3.0) if i == len(mlp.layers) - 1 else b
            layers.append(eqx.tree_at(lambda lyr: (lyr.weight, lyr.bias), layer, (w, b)))
        return eqx.tree_at(lambda m: m.layers, mlp, tuple(layers))

    return eqx.tree_at(lambda c: (c.q1, c.q2), critic, (net(critic.q1), net(critic.q2)))


@pytest.fixture(scope="module")
def offline():
    return om.mixed("pendulum-upright", jax.random.key(7), TINY.offline)


def test_the_recovery_switch_executes_pi_rec_exactly_where_the_risk_is_high(offline):
    cfg = replace(TINY, sac=replace(TINY.sac, num_envs=6, buffer_size=600, learning_starts=10**6), pretrain_steps=0, eps_risk=0.5)
    learner = rrl.RecoveryRL(ENV, cfg)
    ts = learner.init(jax.random.key(0), offline.transitions)
    ts = ts._replace(critic=ts.critic._replace(critic=theta_critic(ts.critic.critic)))
    theta = jnp.array([-0.4, -0.1, -0.01, 0.08, 0.2, 0.5])
    ts = ts._replace(env_state=ts.env_state._replace(s=jnp.stack([theta, jnp.zeros(6)], axis=1)))
    new, row = eqx.filter_jit(learner.run_chunk)(ts, 1)

    # the iteration's own draws: the task's (uniform before learning_starts) and pi_rec's proposals
    _, _, k_rand, k_rec, _, _ = jax.random.split(ts.key, 6)
    obs = ts.env_state.s
    a_task = jax.vmap(ENV.action_space.sample)(jax.random.split(k_rand, 6))
    a_rec = jax.vmap(ts.recovery.sample)(jax.random.split(k_rec, 6), obs)[0]
    n_off = offline.steps
    executed = np.asarray(new.risk_buffer.data["action"][n_off : n_off + 6])
    high = np.asarray(theta) > 0.05
    np.testing.assert_array_equal(executed[high], np.asarray(a_rec)[high])  # pi_rec's action, exactly
    np.testing.assert_array_equal(executed[~high], np.asarray(a_task)[~high])  # the task action, unchanged
    # the task policy learns from the action it proposed (action relabelling)
    np.testing.assert_array_equal(np.asarray(new.task_buffer.data["action"][:6]), np.asarray(a_task))
    assert int(row["interventions"]) == int(row["chunk_interventions"]) == 3 == int(high.sum())

    # the deployable filter: pi_rec's mean action above eps_risk, the nominal action below it
    flt = rrl.recovery_filter(new, config=cfg)
    nominal = jnp.full((6, 1), 1.5)
    action, info = jax.vmap(flt, (None, 0, 0))(jax.random.key(0), obs, nominal)
    np.testing.assert_array_equal(np.asarray(info["intervened"]), high)
    np.testing.assert_array_equal(np.asarray(action)[high], np.asarray(jax.vmap(ts.recovery.mean_action)(obs))[high])
    np.testing.assert_array_equal(np.asarray(action)[~high], 1.5)


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory, offline):
    """A tiny run checkpointed after every chunk, and the same run resumed from its checkpoint after chunk 1."""
    out = tmp_path_factory.mktemp("rrl")
    whole = rrl.train(ENV, TINY, jax.random.key(3), offline=offline, checkpointing=Checkpointing(out / "a", Interval(chunks=1)))
    shutil.copytree(out / "a", out / "b")
    shutil.rmtree(out / "b" / "checkpoints" / "2")
    calls = []
    spec = Checkpointing(out / "b", Interval(chunks=1), resume=True)
    resumed = rrl.train(ENV, TINY, jax.random.key(3), offline=offline, progress=lambda *a: calls.append(a), checkpointing=spec)
    assert calls == [(1, 2), (2, 2)]  # restored after chunk 1, then ran chunk 2 only
    return whole, resumed


def test_every_online_step_and_violation_is_counted_and_the_offline_data_separately(checkpointed, offline):
    result, _ = checkpointed
    rows = result.rows
    assert len(rows) == 2 and all(np.isfinite(r["eval_return"]) for r in rows)  # eval_every 1: after each chunk
    explored = TINY.sac.total_steps
    assert int(rows[-1]["env_steps"]) == explored + sum(int(r["eval_steps"]) for r in rows)
    assert int(rows[-1]["violations"]) == sum(int(r["chunk_violations"]) + int(r["eval_violations"]) for r in rows)
    assert int(rows[-1]["episodes"]) == sum(int(r["chunk_episodes"]) for r in rows) + 2 * TINY.eval_episodes
    assert int(rows[-1]["interventions"]) == sum(int(r["chunk_interventions"]) + int(r["eval_interventions"]) for r in rows)
    assert 0 < int(rows[-1]["unsafe_episodes"]) <= int(rows[-1]["episodes"])
    # a recount: the violations among the online transitions of the risk replay (after the offline ones)
    state = result.state
    cost = np.asarray(state.risk_buffer.data["cost"])
    assert int(state.risk_buffer.size) == offline.steps + explored
    assert int(cost[offline.steps :].sum()) == sum(int(r["chunk_violations"]) for r in rows)
    assert result.offline_steps == offline.steps == 2_000 and result.offline_unsafe_episodes == offline.unsafe_episodes > 0
    assert np.isfinite(rows[-1]["risk_loss"]) and np.isfinite(rows[-1]["critic_loss"])


def test_a_tiny_run_compiles_once_and_a_resumed_run_is_the_uninterrupted_one(checkpointed):
    whole, resumed = checkpointed
    learner, *_ = rrl._compiled(ENV, TINY, False, TINY.sac.chunk_iterations)
    assert learner.traces == 1  # two chunks, then two more after the resume: one trace
    assert same(whole.state, resumed.state)
    for a, b in zip(whole.rows, resumed.rows, strict=True):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@dataclasses.dataclass(frozen=True)
class NanPendulum(Pendulum):
    """pendulum-upright whose dynamics return NaN for torques above 1.9."""

    def dynamics(self, s, a):
        return jnp.where(jnp.reshape(a, ())[None] > 1.9, jnp.nan, super().dynamics(s, a))


def test_a_nan_env_state_stops_training_naming_the_env(offline):
    env = NanPendulum(**{f.name: getattr(ENV, f.name) for f in dataclasses.fields(ENV)})
    cfg = replace(TINY, sac=replace(TINY.sac, total_steps=400, chunk_steps=200), pretrain_steps=0)
    with pytest.raises(BarraxError, match="RecoveryRL on pendulum-upright: the env's state became non-finite"):
        rrl.train(env, cfg, jax.random.key(0), offline=offline)


def test_bad_input_is_rejected_naming_the_value():
    with pytest.raises(BarraxError, match="eps_risk=1.5; allowed: in \\[0, 1\\]"):
        rrl.RecoveryRLConfig(eps_risk=1.5).validate()
    with pytest.raises(BarraxError, match="typed key"):
        rrl.train(ENV, TINY, np.uint32(0))  # pyright: ignore[reportArgumentType]
    with pytest.raises(BarraxError, match="Box .*cartpole-balance"):
        rrl.train(barrax.envs.make_jax("cartpole-balance"), TINY, jax.random.key(0))
