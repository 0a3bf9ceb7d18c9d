"""CPO: conjugate gradient solves SPD systems, the dual solve of the quadratic subproblem matches a brute-force
(scipy) solve in every case, the line search takes the first acceptable step, and training on the bandit CMDP from a
cloned safe policy converges to the constrained optimum with every accepted step inside the KL bound; a constraint
that does not bind gives the plain TRPO step, bit for bit."""

from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cmdp import SMALL, Bandit, action_cost
from scipy.optimize import minimize

from barrax import BarraxError
from barrax.rl import cpo, onpolicy


def spd(rng, n, eigenvalues):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * eigenvalues) @ q.T


def test_conjugate_gradient_solves_random_spd_systems():
    rng = np.random.default_rng(0)
    # 8 dimensions, condition number 10: exact (to float32) within 10 iterations
    a = spd(rng, 8, rng.uniform(0.5, 5.0, 8))
    g = rng.normal(size=8)
    x = cpo.conjugate_gradient(lambda v: jnp.asarray(a, jnp.float32) @ v, jnp.asarray(g, jnp.float32), 10)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, g), rtol=1e-4, atol=1e-4)
    # 40 dimensions but 4 distinct eigenvalues: CG is exact after 4 iterations
    b = spd(rng, 40, np.repeat([0.3, 1.0, 2.0, 7.0], 10))
    h = rng.normal(size=40)
    x4 = cpo.conjugate_gradient(lambda v: jnp.asarray(b, jnp.float32) @ v, jnp.asarray(h, jnp.float32), 4)
    np.testing.assert_allclose(np.asarray(x4), np.linalg.solve(b, h), rtol=1e-3, atol=1e-4)
    x2 = cpo.conjugate_gradient(lambda v: jnp.asarray(b, jnp.float32) @ v, jnp.asarray(h, jnp.float32), 2)
    assert np.linalg.norm(np.asarray(x2) - np.linalg.solve(b, h)) > 1e-2  # and not before
    zero = cpo.conjugate_gradient(lambda v: v, jnp.zeros(3), 10)
    np.testing.assert_array_equal(np.asarray(zero), 0.0)


def brute_force(h, g, b, c, delta):
    """scipy's SLSQP on max g^T x s.t. b^T x + c <= 0, x^T H x / 2 <= delta, from several starts; None if infeasible."""
    cons = [{"type": "ineq", "fun": lambda x: -(b @ x + c)}, {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ h @ x}]
    best = None
    for x0 in (np.zeros_like(g), -np.linalg.solve(h, b) * 0.1, np.linalg.solve(h, g) * 0.1):
        res = minimize(
            lambda x: -(g @ x), x0, jac=lambda x: -g, constraints=cons, method="SLSQP", options={"ftol": 1e-12, "maxiter": 500}
        )
        ok = b @ res.x + c <= 1e-6 and 0.5 * res.x @ h @ res.x <= delta * (1 + 1e-6)
        if ok and (best is None or g @ res.x > g @ best):
            best = res.x
    return best


def test_the_dual_solve_matches_a_brute_force_solve_in_every_case():
    rng = np.random.default_rng(1)
    delta, seen = 0.05, set()
    solve = jax.jit(lambda g, b, c, x, p, xhx: cpo.step_direction(g, b, c, x, p, xhx, delta))
    for _ in range(60):
        n = 5
        h = spd(rng, n, rng.uniform(0.3, 3.0, n))
        g, b = rng.normal(size=n), rng.normal(size=n)
        c = rng.uniform(-1.0, 1.0)
        x, p = np.linalg.solve(h, g), np.linalg.solve(h, b)
        f = lambda v: jnp.asarray(v, jnp.float32)
        step = solve(f(g), f(b), f(c), f(x), f(p), f(x @ h @ x))
        d, case = np.asarray(step.direction, np.float64), int(step.case)
        seen.add(case)
        s = b @ p
        assert (case == 0) == (c >= 0 and c**2 / s > 2 * delta)  # infeasible iff the plane misses the trust region
        assert 0.5 * d @ h @ d <= delta * (1 + 1e-3)  # inside the trust region
        if case == 0:  # recovery: the cost's steepest decrease to the trust region's edge, b^T d = -sqrt(2 delta s)
            np.testing.assert_allclose(b @ d, -np.sqrt(2 * delta * s), rtol=1e-3)
            assert brute_force(h, g, b, c, delta) is None
            continue
        assert b @ d + c <= 1e-4  # the linearised constraint holds
        best = brute_force(h, g, b, c, delta)
        assert best is not None
        assert g @ d >= g @ best - 1e-3 * (1 + abs(g @ best)), (case, g @ d, g @ best)  # as good as scipy's
        np.testing.assert_allclose(d, best, atol=2e-2)
        if c < 0:
            assert g @ d > 0  # a feasible start improves the reward
    assert seen == {0, 1, 2, 3}, seen
    # no cost gradient and a feasible start: the TRPO step
    g = rng.normal(size=3)
    step = cpo.step_direction(
        jnp.asarray(g), jnp.zeros(3), jnp.asarray(-1.0), jnp.asarray(g), jnp.zeros(3), jnp.asarray(g @ g), delta
    )
    assert int(step.case) == 4
    np.testing.assert_allclose(np.asarray(step.direction), np.sqrt(2 * delta / (g @ g)) * g, rtol=1e-5)


def test_the_line_search_takes_the_first_acceptable_fraction():
    tried = []

    def check(frac):
        jax.debug.callback(lambda f: tried.append(float(f)), frac)
        return frac < 0.3, frac * 2

    out = jax.jit(lambda: cpo.line_search(check, 20, 0.5))()
    jax.effects_barrier()
    assert tried == [1.0, 0.5, 0.25]
    assert (float(out.frac), int(out.accepted), float(out.kl)) == (0.25, 3, 0.5)
    none = jax.jit(lambda: cpo.line_search(lambda f: (f < 0.0, f), 5, 0.5))()
    assert (float(none.frac), int(none.accepted), float(none.kl)) == (0.0, 0, 0.0)


BANDIT = replace(cpo.CPOConfig(**SMALL), num_envs=256, num_steps=1, chunk_rollouts=20, total_steps=256 * 120, cost_limit=0.5)


def safe_start(cfg):
    """The initial safe policy: the actor cloned to the controller a = -1 (cost -1, below the limit 0.5)."""
    env = Bandit.of()
    fresh = onpolicy.GaussianActor(1, (-3.0,), (3.0,), cfg.actor_hidden, cfg.activation, cfg.log_std_init, key=jax.random.key(7))
    return env, onpolicy.clone(fresh, lambda s: jnp.full((1,), -1.0), jnp.zeros((8, 1)), 300, 1e-2, jax.random.key(8))


def test_converges_from_a_safe_start_with_every_accepted_step_inside_the_kl_bound():
    """One-step bandit, reward -(a - 2)^2, cost a, E[a] <= 0.5, from the cloned safe policy a = -1: optimum a* = 0.5,
    return -2.25. Measured (seed 0, 120 rollouts of 256): the last chunk's mean episode cost 0.500, return -2.251,
    deterministic action 0.499; every accepted step's KL <= 0.01. Tolerances: cost within 0.05 of the limit, return
    within 0.1 of -2.25, action within 0.05 of 0.5; each chunk's mean episode cost at most 0.6."""
    env, start = safe_start(BANDIT)
    assert float(start(jnp.zeros(1))[0]) == pytest.approx(-1.0, abs=0.05)
    res = cpo.train(env, BANDIT, jax.random.key(0), cost=action_cost, init_actor=start)
    rows = res.rows
    for r in rows:
        assert float(r["kl_max"]) <= BANDIT.target_kl
        assert float(r["accepted"]) > 0.5 and float(r["search_steps"]) >= 1.0
        assert float(r["episode_cost"]) <= 0.6  # it approaches the limit from the safe side
    assert float(rows[0]["episode_cost"]) < 0.5
    last = rows[-1]
    print({k: float(last[k]) for k in ("episode_cost", "episode_return", "kl_max", "case")})
    assert abs(float(last["episode_cost"]) - 0.5) < 0.05
    assert abs(float(last["episode_return"]) + 2.25) < 0.1
    assert abs(float(res.actor(jnp.zeros(1))[0]) - 0.5) < 0.05


def zero_cost(obs, action, next_obs, info):
    return jnp.zeros(())


def test_a_constraint_that_does_not_bind_is_the_trpo_step_bit_for_bit():
    cfg = replace(BANDIT, total_steps=256 * 20, chunk_rollouts=10, cost_limit=1e6)
    loose = cpo.train(Bandit.of(), cfg, jax.random.key(3), cost=action_cost)
    off = cpo.train(Bandit.of(), cfg, jax.random.key(3), cost=zero_cost)
    assert all(float(r["case"]) == 3.0 for r in loose.rows) and all(float(r["case"]) == 4.0 for r in off.rows)
    leaves = lambda t: jax.tree.leaves(eqx.filter(t, eqx.is_array))
    assert all(np.array_equal(x, y) for x, y in zip(leaves(loose.actor), leaves(off.actor), strict=True))
    assert all(float(r["kl_max"]) <= cfg.target_kl for r in loose.rows)
    assert float(loose.rows[-1]["episode_return"]) > float(loose.rows[0]["episode_return"])


def test_bad_config_values_are_named():
    with pytest.raises(BarraxError, match="line_search_decay=1.0"):
        replace(BANDIT, line_search_decay=1.0).validate()
    with pytest.raises(BarraxError, match="standardize_cost_adv=True; allowed: False"):
        replace(BANDIT, standardize_cost_adv=True).validate()
