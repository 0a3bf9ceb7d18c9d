"""The safety critic ranks states by their true discounted failure probability; its TD target is RecoveryRL's; the
offline mixed data holds safe and unsafe episodes, is deterministic and counts what it holds."""

from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

from barrax import BarraxError
from barrax.data import offline_mixed as om
from barrax.envs import Box, SafeEnv, SafetySpec
from barrax.rl import recovery_rl, sqrl
from barrax.rl import safety_critic as sc

STEP = 0.1  # the chain moves 0.1 per step
RANK_BOUND = 0.9
"""Spearman correlation the pretrained critic must reach on the chain (measured 0.995 with either loss)."""


def _chain_spec() -> SafetySpec:
    return SafetySpec(
        state_names=("x",),
        is_unsafe=lambda s: s[0] >= 1.0,
        margin=lambda s: jnp.maximum(s[0], 0.0),
        sample_initial=lambda k: jax.random.uniform(k, (1,), jnp.float32, -1.0, 1.0),
        box_low=(-1.0,),
        box_high=(1.5,),
        horizon=30,
        dt=1.0,
        initial_set="x uniform in [-1, 1)",
        unsafe_set="x >= 1",
    )


@dataclass(frozen=True)
class Chain(SafeEnv):
    """x' = max(x + 0.1 a, -1), a in [-1, 1]; unsafe x >= 1. Under `push` (a = +1 if x > 0 else -1) a state x > 0
    fails in exactly k(x) = ceil((1 - x) / 0.1) steps and a state x <= 0 never does."""

    def dynamics(self, s, a):
        return jnp.maximum(s + STEP * jnp.reshape(a, (1,)), -1.0)

    def reward(self, s, a, s_next):
        return jnp.zeros((), jnp.float32)


def make_chain() -> Chain:
    box = Box(low=(-1.0,), high=(1.0,))
    return Chain("chain", _chain_spec(), box, Box(low=(-1.0,), high=(1.5,)))


def push(s):
    return jnp.where(s[0] > 0, 1.0, -1.0)[None]


def steps_to_failure(x: np.ndarray) -> np.ndarray:
    """k(x) under `push`, the exact integer count (float rounding of the env's own sums included)."""
    k = np.zeros_like(x, dtype=np.int64)
    for i, x0 in enumerate(x):
        s, n = np.float32(x0), 0
        while s < 1.0 and n < 100:
            s, n = np.float32(s + np.float32(STEP)), n + 1
        k[i] = n
    return k


SMALL = sc.SafetyCriticConfig(hidden=(64, 64), tau=0.005)
"""A tiny critic; tau 0.005 so the target follows within the test's few thousand updates (the default 0.0002 is
RecoveryRL's for its 10K-step pretraining)."""


@pytest.mark.parametrize("method", [recovery_rl.RecoveryRLConfig().critic, sqrl.SQRLConfig().critic], ids=["recovery_rl", "sqrl"])
def test_pretrained_critic_ranks_states_as_the_true_discounted_failure_probability(method: sc.SafetyCriticConfig):
    """Pretrained on 6,000 chain steps of `push` (mixed: failing and never-failing episodes), Q_risk(x, push(x))
    ranks states x in (0, 1) as gamma^(k(x) - 1) does: Spearman >= RANK_BOUND (measured 0.995 for both losses);
    and every never-failing state x <= -0.2 is rated below every state one step from failure."""
    env = make_chain()
    loss, gamma = method.loss, method.gamma_risk  # each method's own: mse at 0.65 (RecoveryRL), bce at 0.7 (SQRL)
    cfg = replace(SMALL, loss=loss, gamma_risk=gamma)
    data = om.collect(env, jax.random.key(0), om.MixedDataConfig(steps=6_000, unsafe_fraction=0.0), push, 0.0)
    assert 0 < data.unsafe_episodes < data.episodes  # both kinds of episode are in the data
    critic = sc.init(jax.random.key(1), 1, (-1.0,), (1.0,), cfg)
    critic, m = sc.pretrain(critic, data.transitions, 4_000, jax.random.key(2), cfg)
    assert np.isfinite(float(m["risk_loss"]))

    x = np.linspace(0.005, 0.995, 199, dtype=np.float32)
    truth = gamma ** (steps_to_failure(x) - 1.0)
    obs = jnp.asarray(x)[:, None]
    q = np.asarray(jax.jit(jax.vmap(lambda o: sc.value(critic, o, push(o))))(obs))
    rho = float(np.asarray(spearmanr(q, truth)[0]))
    print(f"{loss}: Spearman {rho:.3f}; Q at one step from failure {q[-5:].round(3)}")
    assert rho >= RANK_BOUND, rho

    safe = jnp.asarray(np.linspace(-0.95, -0.2, 50, dtype=np.float32))[:, None]
    q_safe = np.asarray(jax.vmap(lambda o: sc.value(critic, o, push(o)))(safe))
    assert q_safe.max() < q[steps_to_failure(x) == 1].min(), (q_safe.max(), q[-10:])
    assert np.all((q >= 0) & (q <= 1))


def test_the_td_target_is_the_cost_or_the_discounted_next_risk():
    cfg = replace(SMALL, gamma_risk=0.5)
    state = sc.init(jax.random.key(0), 2, (-1.0,), (1.0,), cfg)
    k = jax.random.split(jax.random.key(1), 3)
    b = 64
    batch = {
        "obs": jax.random.normal(k[0], (b, 2)),
        "action": jax.random.uniform(k[1], (b, 1), minval=-1, maxval=1),
        "next_obs": jax.random.normal(k[2], (b, 2)),
        "cost": jnp.zeros((b,)).at[:8].set(1.0),
        "done": jnp.zeros((b,), bool).at[:8].set(True),
    }
    a_next = jnp.zeros((b, 1))
    y = np.asarray(sc.td_target(state, batch, a_next, cfg))
    nxt = np.asarray(jax.vmap(state.target.risk)(batch["next_obs"], a_next))
    np.testing.assert_allclose(y[:8], 1.0)  # a violation: the target is 1
    np.testing.assert_allclose(y[8:], 0.5 * nxt[8:], rtol=1e-6)  # else gamma_risk max_j Qbar_j(s', a')
    q = np.asarray(jax.vmap(state.critic)(batch["obs"], batch["action"]))
    np.testing.assert_allclose(np.asarray(jax.vmap(sc.value, (None, 0, 0))(state, batch["obs"], batch["action"])), q.max(1))


def test_offline_mixed_data_is_deterministic_mixed_and_counted():
    cfg = om.MixedDataConfig(steps=3_000)
    data = om.mixed("pendulum-upright", jax.random.key(0), cfg)
    again = om.mixed("pendulum-upright", jax.random.key(0), cfg)
    other = om.mixed("pendulum-upright", jax.random.key(1), cfg)
    tr = {k: np.asarray(v) for k, v in data.transitions.items()}
    assert all(np.array_equal(tr[k], np.asarray(again.transitions[k])) for k in om.KEYS)
    assert not np.array_equal(tr["obs"], np.asarray(other.transitions["obs"]))
    assert data.steps == len(tr["obs"]) == 3_000
    assert np.sum(tr["source"] == 1) == 1_500  # unsafe_fraction 0.5 of the steps
    # the noisy safe controller never violates here; every perturbed episode that was kept whole ends in a violation
    assert not np.any(tr["done"][tr["source"] == 0])
    assert data.violations == int(tr["done"].sum()) == data.unsafe_episodes > 10
    assert data.episodes == len(np.unique(tr["episode"]))
    np.testing.assert_array_equal(tr["cost"], tr["done"].astype(np.float32))
    np.testing.assert_array_equal(tr["reward"][tr["done"]], -30.0)
    # within an episode: next_obs is the next obs and next_action the next action taken (up to float32 rounding: XLA
    # may compute the carried and the recorded copy in different fusions)
    same_ep = tr["episode"][1:] == tr["episode"][:-1]
    np.testing.assert_allclose(tr["next_obs"][:-1][same_ep], tr["obs"][1:][same_ep], atol=1e-6)
    np.testing.assert_allclose(tr["next_action"][:-1][same_ep], tr["action"][1:][same_ep], atol=1e-6)
    assert np.all(tr["t"][1:][same_ep] == tr["t"][:-1][same_ep] + 1)
    assert np.all(np.abs(tr["action"]) <= 2.0)  # inside pendulum-upright's action box [-2, 2]


def test_bad_input_names_the_field_or_the_problem():
    with pytest.raises(BarraxError, match="gamma_risk=1.0; allowed: in \\[0, 1\\)"):
        sc.SafetyCriticConfig(gamma_risk=1.0).validate()
    with pytest.raises(BarraxError, match="loss='l1'; allowed: mse, bce"):
        sc.SafetyCriticConfig(loss="l1").validate()
    with pytest.raises(BarraxError, match="unsafe_fraction=1.5"):
        om.MixedDataConfig(unsafe_fraction=1.5).validate()
    state = sc.init(jax.random.key(0), 2, (-1.0,), (1.0,), SMALL)
    with pytest.raises(BarraxError, match="next_action"):
        sc.pretrain(state, {"obs": jnp.zeros((4, 2))}, 10, jax.random.key(0), SMALL)
    with pytest.raises(BarraxError, match="lacks action, cost, next_obs, done"):
        sc.update(state, {"obs": jnp.zeros((4, 2))}, jnp.zeros((4, 1)), SMALL)
