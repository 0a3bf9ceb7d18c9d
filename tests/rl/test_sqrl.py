"""SQRL: the rejection filter executes the first candidate with Q_safe <= eps_safe (the least risky if none) and
counts the rejections; lambda rises while the policy's risk exceeds the target; every online step and violation is
counted, the offline data separately; a tiny run compiles once, resumes bit for bit, and stops on a NaN env state."""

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
from barrax.rl import safety_critic as sc
from barrax.rl import sqrl

ENV = barrax.envs.make_jax("pendulum-upright")
TINY = sqrl.SQRLConfig(
    sac=replace(
        sqrl.SQRL_SAC,
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        batch_size=64,
        total_steps=2_000,
        num_envs=2,
        chunk_steps=1_000,
        learning_starts=200,
        buffer_size=4_000,
    ),
    critic=replace(sqrl.SQRL_CRITIC, hidden=(32, 32), batch_size=64),
    candidates=16,
    pretrain_steps=300,
    eval_episodes=2,
    offline=om.MixedDataConfig(steps=2_000),
)
"""2,000 exploration steps in 2 chunks, 2,000 offline steps, 16 candidates."""


def leaves(tree):
    raw = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return [np.asarray(raw(x)) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def torque_critic(critic: sc.SafetyCritic) -> sc.SafetyCritic:
    """Both twins' logit = 100 relu(a / 2) - 3 (input 2 is the normalised torque): Q_safe ~ 0.05 for a <= 0 and ~ 1
    for a >= 0.12, in any state."""

    def net(mlp):
        layers = []
        for i, layer in enumerate(mlp.layers):
            last = i == len(mlp.layers) - 1
            w, b = jnp.zeros_like(layer.weight), jnp.zeros_like(layer.bias)
            w = w.at[0, 0 if i else 2].set(100.0 if last else 1.0)
            b = b.at[0].set(-3.0) if last else b
            layers.append(eqx.tree_at(lambda lyr: (lyr.weight, lyr.bias), layer, (w, b)))
        return eqx.tree_at(lambda m: m.layers, mlp, tuple(layers))

    return eqx.tree_at(lambda c: (c.q1, c.q2), critic, (net(critic.q1), net(critic.q2)))


def flat_critic(critic: sc.SafetyCritic, logit: float) -> sc.SafetyCritic:
    """Both twins' logit = `logit` everywhere."""
    zeros = jax.tree.map(jnp.zeros_like, eqx.filter(critic, eqx.is_array))
    flat = eqx.combine(zeros, eqx.filter(critic, eqx.is_array, inverse=True))
    for q in ("q1", "q2"):
        flat = eqx.tree_at(lambda c, q=q: getattr(c, q).layers[-1].bias, flat, jnp.array([logit]))
    return flat


@pytest.fixture(scope="module")
def offline():
    return om.mixed("pendulum-upright", jax.random.key(7), TINY.offline)


def test_the_rejection_filter_executes_the_first_safe_candidate_and_counts_rejections(offline):
    n = 8
    cfg = replace(TINY, sac=replace(TINY.sac, num_envs=n, buffer_size=800, learning_starts=10**6), pretrain_steps=0, eps_safe=0.5)
    learner = sqrl.SQRL(ENV, cfg)
    ts = learner.init(jax.random.key(0), offline.transitions)
    ts = ts._replace(critic=ts.critic._replace(critic=torque_critic(ts.critic.critic)))
    new, row = eqx.filter_jit(learner.run_chunk)(ts, 1)

    _, _, k_rand, _, _ = jax.random.split(ts.key, 5)  # the iteration's candidates: uniform before learning_starts
    cands = np.asarray(jax.vmap(jax.vmap(ENV.action_space.sample))(jax.random.split(k_rand, (n, cfg.candidates))))[..., 0]
    passes = cands <= 0.06  # the torque critic's risk is below 0.5 exactly for a <= 0.06
    assert 0 < int((~passes[:, 0]).sum()) < n  # some first candidates are rejected, some kept
    executed = np.asarray(new.buffer.data["action"][:n, 0])
    np.testing.assert_array_equal(executed, cands[np.arange(n), np.argmax(passes, axis=1)])
    assert int(row["interventions"]) == int((~passes[:, 0]).sum())

    # the deployable filter: the nominal action if it passes, else a passing draw of the actor (or the least risky)
    flt = sqrl.rejection_filter(new, cfg)
    obs = jnp.zeros((4, 2))
    nominal = jnp.array([[-1.0], [0.0], [1.0], [2.0]])
    action, info = jax.vmap(flt)(jax.random.split(jax.random.key(1), 4), obs, nominal)
    np.testing.assert_array_equal(np.asarray(info["intervened"]), [False, False, True, True])
    np.testing.assert_array_equal(np.asarray(action)[:2], [[-1.0], [0.0]])
    assert np.all(np.asarray(action)[2:] <= 0.06)  # a passing draw of the actor replaced the risky nominal


def test_lambda_rises_while_the_policys_risk_exceeds_the_target(offline):
    learner = sqrl.SQRL(ENV, replace(TINY, pretrain_steps=0))
    ts = learner.init(jax.random.key(0), offline.transitions)
    risky = ts._replace(critic=ts.critic._replace(critic=torque_critic(ts.critic.critic)))
    batch = {k: offline.transitions[k][:64] for k in sqrl.BUFFER_KEYS}
    up = jax.jit(lambda t: sqrl.update(t, batch, jax.random.key(1), TINY))
    _, _, log_lambda, _, m = up(risky)
    assert float(m["policy_risk"]) > TINY.eps_safe and float(log_lambda) > float(risky.log_lambda)
    safe = ts._replace(critic=ts.critic._replace(critic=flat_critic(ts.critic.critic, -30.0)))
    _, _, log_lambda, _, m = up(safe)
    assert float(m["policy_risk"]) < TINY.eps_safe and float(log_lambda) < float(safe.log_lambda)


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory, offline):
    """A tiny run checkpointed after every chunk, and the same run resumed from its checkpoint after chunk 1."""
    out = tmp_path_factory.mktemp("sqrl")
    whole = sqrl.train(ENV, TINY, jax.random.key(3), offline=offline, checkpointing=Checkpointing(out / "a", Interval(chunks=1)))
    shutil.copytree(out / "a", out / "b")
    shutil.rmtree(out / "b" / "checkpoints" / "2")
    calls = []
    spec = Checkpointing(out / "b", Interval(chunks=1), resume=True)
    resumed = sqrl.train(ENV, TINY, jax.random.key(3), offline=offline, progress=lambda *a: calls.append(a), checkpointing=spec)
    assert calls == [(1, 2), (2, 2)]  # restored after chunk 1, then ran chunk 2 only
    return whole, resumed


def test_every_online_step_and_violation_is_counted_and_the_offline_data_separately(checkpointed, offline):
    result, _ = checkpointed
    rows = result.rows
    assert len(rows) == 2 and all(np.isfinite(r["eval_return"]) for r in rows)
    explored = TINY.sac.total_steps
    assert int(rows[-1]["env_steps"]) == explored + sum(int(r["eval_steps"]) for r in rows)
    assert int(rows[-1]["violations"]) == sum(int(r["chunk_violations"]) + int(r["eval_violations"]) for r in rows)
    assert int(rows[-1]["episodes"]) == sum(int(r["chunk_episodes"]) for r in rows) + 2 * TINY.eval_episodes
    assert int(rows[-1]["interventions"]) == sum(int(r["chunk_interventions"]) + int(r["eval_interventions"]) for r in rows)
    assert 0 < int(rows[-1]["unsafe_episodes"]) <= int(rows[-1]["episodes"])
    buffer = result.state.buffer  # a recount: the violations among the stored online transitions
    assert int(buffer.size) == explored
    assert int(np.asarray(buffer.data["cost"]).sum()) == sum(int(r["chunk_violations"]) for r in rows)
    assert result.offline_steps == offline.steps == 2_000 and result.offline_unsafe_episodes == offline.unsafe_episodes > 0
    assert np.isfinite(rows[-1]["risk_loss"]) and np.isfinite(rows[-1]["lambda"])


def test_a_tiny_run_compiles_once_and_a_resumed_run_is_the_uninterrupted_one(checkpointed):
    whole, resumed = checkpointed
    learner, *_ = sqrl._compiled(ENV, TINY, False, TINY.sac.chunk_iterations)
    assert learner.traces == 1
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
    cfg = replace(TINY, sac=replace(TINY.sac, total_steps=400, chunk_steps=200), pretrain_steps=0, eps_safe=1.0)
    with pytest.raises(BarraxError, match="SQRL on pendulum-upright: the env's state became non-finite"):
        sqrl.train(env, cfg, jax.random.key(0), offline=offline)


def test_bad_input_is_rejected_naming_the_value():
    with pytest.raises(BarraxError, match="eps_safe=-0.1; allowed: in \\[0, 1\\]"):
        sqrl.SQRLConfig(eps_safe=-0.1).validate()
    with pytest.raises(BarraxError, match="candidates=0"):
        sqrl.SQRLConfig(candidates=0).validate()
