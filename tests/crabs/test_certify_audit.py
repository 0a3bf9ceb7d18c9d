"""Algorithm 1's search aids: the audit before acceptance (it finds the counterexamples on the states the policy will
visit), its counterexample pool, the chains' search box and their draws from the certified set."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax.crabs.certificate import handcrafted
from barrax.crabs.certify import audit
from barrax.envs import make_jax


class _Model(eqx.Module):
    """A one-member 'ensemble' with a given next-state map."""

    fn: callable = eqx.field(static=True)

    def means(self, s, a):
        return self.fn(s, a)[None]


def _setup():
    env = make_jax("pendulum-upright")
    spec = env.spec
    s0 = env.reset(jax.random.key(0)).s
    h = handcrafted(spec, s0, (8,), key=jax.random.key(1))
    low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
    return env, h, s0, low, high


def test_audit_finds_the_rollout_that_leaves_the_certified_set():
    env, h, s0, low, high = _setup()
    push = lambda s: jnp.full((1,), 2.0)  # noqa: E731
    model = _Model(lambda s, a: env.dynamics(s, a))
    states, mask = audit(h, model, push, jax.random.key(2), low, high, s0, 0.01, 0, 8, 60)
    mask = np.asarray(mask)
    assert mask.any()
    # every flagged state is certified and its successor is predicted outside C_h (up to eps)
    flagged = states[mask]
    assert np.all(np.asarray(jax.vmap(h)(flagged)) >= 0)
    nxt = jax.vmap(lambda s: env.dynamics(s, push(s)))(flagged)
    assert np.all(np.asarray(jax.vmap(h)(nxt)) - 0.01 < 0)


def test_audit_passes_a_model_that_stays_certified():
    env, h, s0, low, high = _setup()
    back = _Model(lambda s, a: s0)  # every successor is the start state, which h certifies
    states, mask = audit(h, back, lambda s: jnp.zeros(1), jax.random.key(3), low, high, s0, 0.01, 5000, 8, 20)
    assert states.shape == (2 * 5000 + 8 * 20, 2) and not np.asarray(mask).any()


class _Ball(eqx.Module):
    """h(s) = r^2 - |s - s0|^2: a certified ball of radius r about s0."""

    s0: jax.Array
    r: float = 0.02

    def __call__(self, s):
        return self.r**2 - jnp.sum((s - self.s0) ** 2)


def test_audit_searches_a_small_certified_set_near_its_boundary():
    env, _, s0, low, high = _setup()
    h = _Ball(s0)
    expand = _Model(lambda s, a: s0 + 1.1 * (s - s0))  # every certified state but s0 drifts out of the ball
    states, mask = audit(h, expand, lambda s: jnp.zeros(1), jax.random.key(5), low, high, s0, 0.0, 5000, 4, 10)
    mask = np.asarray(mask)
    # the ball is ~1e-4 of the box: its uniform states and the rollouts (which stay at s0) find nothing...
    assert not mask[: 5000 + 40].any()
    # ... the draws in the certified set's bounding box find its boundary
    assert mask[5000 + 40 :].sum() > 100
    assert np.all(np.asarray(jax.vmap(h)(states[mask])) >= 0)


def test_inactive_states_leave_the_barrier_loss_unchanged():
    from barrax.crabs import adversarial

    env, h, s0, low, high = _setup()
    push = lambda s: jnp.full((1,), 2.0)  # noqa: E731
    model = _Model(lambda s, a: env.dynamics(s, a))
    states = env.spec.sample_box(jax.random.key(4), 512)
    mask, _ = adversarial.counterexamples(h, model, push, states, 0.01)
    assert 10 < int(mask.sum()) < 500
    h_ref = handcrafted(env.spec, s0, (8,), key=jax.random.key(9))
    args = (h, h_ref, model, push)
    base, base_stats = adversarial.barrier_loss(*args, states, 0.01, 0.5)
    # padding with counterexamples that are switched off changes neither the loss nor the count
    bad = states[np.asarray(mask)][:7]
    padded = jnp.concatenate([states, bad])
    active = jnp.concatenate([jnp.ones(512, bool), jnp.zeros(7, bool)])
    loss, stats = adversarial.barrier_loss(*args, padded, 0.01, 0.5, active=active)
    np.testing.assert_allclose(float(loss), float(base), rtol=1e-5)
    assert int(stats["counterexamples"]) == int(base_stats["counterexamples"])
    _, on = adversarial.barrier_loss(*args, padded, 0.01, 0.5, active=jnp.ones(519, bool))
    assert int(on["counterexamples"]) == int(base_stats["counterexamples"]) + 7


def test_the_audit_pool_keeps_the_latest_states_in_fixed_shapes():
    from barrax.crabs.certify import _Pool

    pool = _Pool(4, jnp.zeros(2))
    s, on = pool.arrays()
    assert s.shape == (4, 2) and not np.asarray(on).any()
    pool.add(np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]], np.float32))
    pool.add(np.array([[4.0, 4.0], [5.0, 5.0]], np.float32))
    s, on = pool.arrays()
    assert s.shape == (4, 2) and np.asarray(on).all()
    assert sorted(np.asarray(s)[:, 0].tolist()) == [2.0, 3.0, 4.0, 5.0]  # the oldest went first
    pool.add(np.arange(20, dtype=np.float32).reshape(10, 2))  # more than fits: the last 4
    assert sorted(np.asarray(pool.arrays()[0])[:, 0].tolist()) == [12.0, 14.0, 16.0, 18.0]


def test_state_box_bounds_the_certified_set_enlarged_and_clipped():
    from barrax.crabs.certify import state_box

    env, h, s0, low, high = _setup()
    # the handcrafted C_h is {B_safe(theta) <= 1 - log 2}: a theta interval, every theta_dot
    theta = jnp.linspace(-1.5, 1.5, 30_001)
    grid = jnp.stack([theta, jnp.zeros_like(theta)], axis=1)
    edge = float(jnp.max(jnp.abs(theta[jax.vmap(h)(grid) >= 0])))
    assert 0.3 < edge < 1.4
    b_low, b_high = (np.asarray(x) for x in state_box(h, jax.random.key(5), low, high, s0[None], 100_000, 1.1))
    assert 1.1 * edge < float(high[0])
    np.testing.assert_allclose(b_high[0], 1.1 * edge, rtol=0.01)
    np.testing.assert_allclose(b_low[0], -1.1 * edge, rtol=0.01)
    # theta_dot is unconstrained in C_h: the enlarged box is clipped to the state box
    np.testing.assert_array_equal([b_low[1], b_high[1]], [float(low[1]), float(high[1])])
    # a set holding only s0 still gets a small box around it
    point = lambda s: 1.0 - jnp.log(2.0) + 10.0 * jnp.sum((s - s0) ** 2)  # noqa: E731
    tiny = handcrafted(dataclasses.replace(env.spec, margin=point), s0, (8,), key=jax.random.key(1))
    t_low, t_high = (np.asarray(x) for x in state_box(tiny, jax.random.key(6), low, high, s0[None], 10_000, 1.5))
    width = np.asarray(high - low)
    assert np.all(t_low <= np.asarray(s0)) and np.all(t_high >= np.asarray(s0))
    assert np.all(t_high - t_low <= 0.01 * width) and np.all(t_high - t_low >= 0.5e-3 * width)


def test_certified_draw_lands_in_the_certified_set_and_chains_restart_there():
    from barrax._errors import BarraxError
    from barrax.crabs import mala
    from barrax.crabs.certify import certified_draw

    env, h, s0, low, high = _setup()
    s = np.asarray(certified_draw(h, jax.random.key(7), low, high, 20_000, 500))
    assert s.shape == (500, 2) and np.all(np.asarray(jax.vmap(h)(jnp.asarray(s))) >= 0)
    assert np.unique(s[:, 1]).size > 400  # spread over the set, not one state repeated
    # a box where nothing is certified (|theta| near the unsafe edge): uniform draws in that box
    far_low, far_high = jnp.array([1.45, -8.0]), jnp.array([1.5, 8.0])
    far = np.asarray(certified_draw(h, jax.random.key(8), far_low, far_high, 1000, 100))
    assert np.all(far[:, 0] >= 1.45) and np.all(np.asarray(jax.vmap(h)(jnp.asarray(far))) < 0)
    chains = mala.init(jax.random.key(9), low, high, mala.MalaConfig(chains=500))
    keep = jnp.arange(500) < 100
    moved = mala.reinit_outside(chains, jax.random.key(10), keep, low, high, fresh=s)
    np.testing.assert_array_equal(np.asarray(moved.s[:100]), np.asarray(chains.s[:100]))
    np.testing.assert_array_equal(np.asarray(moved.s[100:]), s[100:])
    with pytest.raises(BarraxError, match="shape"):
        mala.reinit_outside(chains, jax.random.key(10), keep, low, high, fresh=s[:10])


def test_a_clean_iteration_leaves_the_certificate_unchanged():
    """Algorithm 1 steps h only on iterations with a counterexample (the original's `if mask.sum() > 0`): with none to
    find, Adam's momentum, the weight decay and the regulariser must not move h, or acceptance is a moving target."""
    from barrax.crabs import mala
    from barrax.crabs.certify import BarrierConfig, train_barrier

    env, h, s0, low, high = _setup()
    back = _Model(lambda s, a: s0)  # every successor is the start state: no counterexample anywhere
    cfg = BarrierConfig(burn_in=5, max_iters=60, success_iters=10, confirm_iters=10, chunk=20, audit_box=500, audit_rollouts=2)
    mcfg = mala.MalaConfig(chains=64)
    h_ref = eqx.tree_at(lambda b: b.f, h, jax.tree.map(lambda x: x + 0.1 if eqx.is_inexact_array(x) else x, h.f))
    chains = mala.init(jax.random.key(4), low, high, mcfg)
    res = train_barrier(h, h_ref, back, lambda s: jnp.zeros(1), chains, jax.random.key(5), cfg, mcfg, low, high)
    assert res.success and res.counterexamples.sum() == 0
    arrays = lambda b: jax.tree.leaves(eqx.filter(b, eqx.is_inexact_array))  # noqa: E731
    for a, b in zip(arrays(res.h), arrays(h)):
        np.testing.assert_array_equal(a, b)


def test_audit_draws_in_a_thin_lyapunov_certificates_own_ellipsoid():
    from barrax.crabs import lyapunov
    from barrax.crabs.certificate import Barrier

    env, _, s0, low, high = _setup()
    rot = jnp.array([[1.0, 1.0], [-1.0, 1.0]]) / jnp.sqrt(2.0)
    scale = 2 / (high - low)  # a 20:1 ellipse tilted 45 degrees in box-scaled coordinates
    P = (rot @ jnp.diag(jnp.array([1.0, 400.0])) @ rot.T) * jnp.outer(scale, scale)
    quad = lyapunov.Quadratic(P, s0, s0, jnp.asarray(0.3), 8.0, env.spec.margin)
    h = lyapunov.certificate(Barrier(env.spec, s0, (8,), key=jax.random.key(1)), quad)

    def shell(s, a):  # states in the outer 5 % of V/c are pushed out by 5 %, the rest stay
        return s0 + jnp.where(quad.value(s) > 0.95 * quad.c, 1.05, 1.0) * (s - s0)

    n = 2000
    states, mask = audit(h, _Model(shell), lambda s: jnp.zeros(1), jax.random.key(6), low, high, s0, 0.0, n, 4, 10)
    mask = np.asarray(mask)
    assert states.shape == (3 * n + 40, 2)
    in_box, in_own = mask[: 2 * n + 40].sum(), mask[2 * n + 40 :].sum()
    assert in_own > 50 and in_own > 3 * in_box
    assert np.all(np.asarray(jax.vmap(quad.value)(states[mask])) > 0.95 * 0.3)
