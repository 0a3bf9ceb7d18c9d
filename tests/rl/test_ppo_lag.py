"""PPO-Lagrangian and its multipliers: the gradient and PID updates against OmniSafe's code transcribed, convergence to
the closed-form constrained optimum of the bandit CMDP, an exact reduction to PPO-clip when the constraint does not
bind, and the two constraint measures."""

from collections import deque
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cmdp import SMALL, Bandit, action_cost

from barrax import BarraxError
from barrax.rl import lagrange, ppo_lag


def test_the_gradient_multiplier_is_projected_ascent():
    cfg = lagrange.LagrangeConfig(lr=0.1, upper=0.25)
    state, seen = lagrange.init(cfg), []
    for jc in (3.0, 1.0, 2.5, -5.0, 4.0, 4.0):  # limit 2
        state = lagrange.update(cfg, state, jnp.float32(jc), 2.0)
        seen.append(float(lagrange.value(state)))
    np.testing.assert_allclose(seen, [0.1, 0.0, 0.05, 0.0, 0.2, 0.25], atol=1e-6)


def omnisafe_pid(jcs, kp, ki, kd, delay, a_p, a_d, sum_norm, diff_norm, penalty_max, init, limit):
    """OmniSafe's `PIDLagrangian.pid_update` (omnisafe/common/pid_lagrange.py), transcribed; the multipliers."""
    pid_i, ds, delta_p, cost_d, out = init, deque([0.0], maxlen=delay), 0.0, 0.0, []
    for jc in jcs:
        delta = jc - limit
        pid_i = max(0.0, pid_i + delta * ki)
        if diff_norm:
            pid_i = max(0.0, min(1.0, pid_i))
        delta_p = a_p * delta_p + (1 - a_p) * delta
        cost_d = a_d * cost_d + (1 - a_d) * jc
        pid_d = max(0.0, cost_d - ds[0])
        penalty = max(0.0, kp * delta_p + pid_i + kd * pid_d)
        if diff_norm:
            penalty = min(1.0, penalty)
        if not (diff_norm or sum_norm):
            penalty = min(penalty, penalty_max)
        ds.append(cost_d)
        out.append(penalty)
    return out


@pytest.mark.parametrize("norms", [(True, False), (False, True), (False, False)])
def test_the_pid_multiplier_is_omnisafes(norms):
    cfg = lagrange.LagrangeConfig(
        method="pid", init=0.01, kp=0.5, ki=0.2, kd=2.0, d_delay=3, sum_norm=norms[0], diff_norm=norms[1], penalty_max=1.5
    )
    jcs = np.random.default_rng(0).uniform(0.0, 60.0, 25)
    want = omnisafe_pid(jcs, 0.5, 0.2, 2.0, 3, 0.95, 0.95, norms[0], norms[1], 1.5, 0.01, 25.0)
    step = jax.jit(lambda s, jc: lagrange.update(cfg, s, jc, 25.0))
    state, got = lagrange.init(cfg), []
    for jc in jcs:
        state = step(state, jnp.float32(jc))
        got.append(float(lagrange.value(state)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert max(want) > 0.1  # the multiplier moved


BANDIT = replace(
    ppo_lag.PPOLagConfig(**SMALL),
    num_envs=256,
    num_steps=1,
    chunk_rollouts=50,
    total_steps=256 * 300,
    cost_limit=0.5,
    linear_lr_decay=False,
    lagrange=lagrange.LagrangeConfig(lr=0.3),
)


def test_converges_to_the_constrained_optimum_of_the_bandit():
    """One-step bandit, reward -(a - 2)^2, cost a, E[a] <= 0.5: the optimum is a* = 0.5, return -2.25 (minus the
    policy's variance). Measured (seed 0, 300 rollouts of 256): the last chunk's mean episode cost 0.478 (limit 0.5),
    mean return -2.454 (optimum -2.25 - sigma^2 = -2.31 at the final sigma 0.24), deterministic action 0.45 and
    lambda 3.3. Tolerances: cost within 0.1 of the limit, return within 0.35 of -2.25, action within 0.15 of 0.5."""
    res = ppo_lag.train(Bandit.of(), BANDIT, jax.random.key(0), cost=action_cost)
    last = res.rows[-1]
    print({k: float(last[k]) for k in ("episode_cost", "episode_return", "lagrange_multiplier")})
    assert abs(float(last["episode_cost"]) - 0.5) < 0.1
    assert abs(float(last["episode_return"]) + 2.25) < 0.35
    assert abs(float(res.actor(jnp.zeros(1))[0]) - 0.5) < 0.15
    assert float(last["lagrange_multiplier"]) > 1.0  # the constraint binds
    first = res.rows[0]
    assert float(first["episode_cost"]) > 0.5  # it started above the limit (the unconstrained optimum is a = 2)


def same(a, b) -> bool:
    leaves = lambda t: jax.tree.leaves(eqx.filter(t, eqx.is_array))
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves(a), leaves(b), strict=True))


def test_a_constraint_that_does_not_bind_is_plain_ppo_clip_bit_for_bit():
    cfg = replace(BANDIT, total_steps=256 * 20, chunk_rollouts=10)
    loose = ppo_lag.train(Bandit.of(), replace(cfg, cost_limit=1e6), jax.random.key(3), cost=action_cost)
    # the same run with lambda held at 0 and a limit that would bind
    fixed = ppo_lag.train(
        Bandit.of(), replace(cfg, lagrange=lagrange.LagrangeConfig(lr=0.0)), jax.random.key(3), cost=action_cost
    )
    assert [float(r["lagrange_multiplier"]) for r in loose.rows] == [0.0, 0.0]
    assert float(fixed.rows[-1]["jc"]) > cfg.cost_limit  # it would bind: PPO moves towards a = 2
    assert same(loose.actor, fixed.actor) and same(loose.state.learner.critics, fixed.state.learner.critics)
    assert float(loose.rows[-1]["episode_return"]) > float(loose.rows[0]["episode_return"])  # PPO-clip learns


def test_the_constraint_measures_episode_cost_or_cost_per_step():
    env = Bandit.of(horizon=4)
    cfg = replace(BANDIT, num_envs=16, num_steps=8, chunk_rollouts=1, total_steps=16 * 8 * 2)
    for constraint, column in (("episode", "episode_cost"), ("step", "step_cost")):
        res = ppo_lag.train(env, replace(cfg, constraint=constraint), jax.random.key(0), cost=action_cost)
        for r in res.rows:
            assert float(r["jc"]) == pytest.approx(float(r[column]), rel=1e-5)
        r = res.rows[0]
        assert float(r["episode_cost"]) == pytest.approx(4 * float(r["step_cost"]), rel=1e-4)  # whole episodes only


def test_the_pid_multiplier_trains_the_cost_down_to_the_limit():
    cfg = replace(BANDIT, total_steps=256 * 20, chunk_rollouts=10, lagrange=lagrange.LagrangeConfig(method="pid", kp=1.0, ki=0.5))
    res = ppo_lag.train(Bandit.of(), cfg, jax.random.key(0), cost=action_cost)
    (first, second) = [(float(r["episode_cost"]), float(r["lagrange_multiplier"])) for r in res.rows]
    # measured (seed 0): cost 0.99 with lambda 2.6 after the first 10 rollouts, then -0.11 (below the limit) and 0.0
    assert first[0] > 0.5 and first[1] > 0.5 and second[0] < 0.5 and second[1] < first[1]


def test_bad_config_values_are_named():
    with pytest.raises(BarraxError, match="clip=0.0"):
        replace(BANDIT, clip=0.0).validate()
    with pytest.raises(BarraxError, match="PPO-Lag lagrange config value method='adam'; allowed: gradient, pid"):
        replace(BANDIT, lagrange=lagrange.LagrangeConfig(method="adam")).validate()
    with pytest.raises(BarraxError, match="upper=-1.0"):
        lagrange.LagrangeConfig(upper=-1.0).validate()
