"""CRABS adversarial pieces on systems whose answer is known: U, the Equation (4) step, Algorithm 1, Algorithm 3."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import barrax
from barrax.crabs import adversarial, explore, mala
from barrax.crabs.certificate import Barrier
from barrax.crabs.certify import BarrierConfig, _split, train_barrier


class LinearModel(eqx.Module):
    """A 'confidence region' of K linear maps s' = a_k s + b a: the members disagree by their a_k."""

    a: jax.Array
    b: float = 0.0

    def means(self, s, act):
        return self.a[:, None] * s[None] + self.b * act[0]


class RingModel(eqx.Module):
    """s' = c(s) s with c = 0.8 inside the ellipse |theta / 0.6, theta_dot / 3| < 1 and 1.5 outside (smoothly):
    the ellipse is invariant, everything outside it flows out of the safe set."""

    def means(self, s, act):
        r = jnp.sqrt((s[0] / 0.6) ** 2 + (s[1] / 3.0) ** 2)
        return ((0.8 + 0.7 * jax.nn.sigmoid(20 * (r - 1))) * s)[None]


def zero_policy(s):
    return jnp.zeros((1,))


@pytest.fixture(scope="module")
def spec():
    # pendulum-upright's spec: 2-D box, |theta| <= 1.5 safe
    return barrax.make("pendulum-upright").spec


def test_violation_is_the_worst_member(spec):
    h = Barrier(spec, jnp.zeros(2), (8,), key=jax.random.key(0))
    model = LinearModel(jnp.array([0.5, 1.2, 0.9]))
    s = jnp.array([0.4, -1.0])
    expected = max(-float(h(a * s)) for a in (0.5, 1.2, 0.9))
    assert float(adversarial.violation(h, model, s, zero_policy(s))) == pytest.approx(expected, rel=1e-6)
    # outside C_h the chains' objective is far below any value inside
    far = jnp.array([1.49, 7.9])
    assert float(adversarial.objective(h, model, zero_policy, far, 0.01)) < -900 or float(h(far)) >= 0


def _descend(h, model, states, lagrange, steps=1200):
    params, static = _split(h)
    opt = optax.adam(3e-3)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state):
        def loss(p):
            return adversarial.barrier_loss(eqx.combine(p, static), h, model, zero_policy, states, 0.01, 0.0, lagrange=lagrange)

        (_, stats), g = eqx.filter_value_and_grad(loss, has_aux=True)(params)
        upd, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state

    for _ in range(steps):
        params, opt_state = step(params, opt_state)
    return eqx.combine(params, static)


def test_equation4_step_fixes_counterexamples_on_fixed_states(spec):
    """Outside an invariant ellipse the flow expands: the part of C_h beyond it is counterexamples. Adam steps of
    the surrogate with the KKT multiplier (lambda from gradients in s) shrink C_h onto the ellipse; with Equation
    (4)'s printed lambda (gradients in phi) they do not (measured: 1072 -> 0 by step 1000, against 1072 -> 1128
    with C_h growing to 87 % of the box)."""
    h = Barrier(spec, jnp.zeros(2), (16, 16), key=jax.random.key(1))
    model = RingModel()
    states = spec.sample_box(jax.random.key(2), 4000)
    n0 = int(adversarial.counterexamples(h, model, zero_policy, states, 0.01)[0].sum())
    assert n0 > 500
    h1 = _descend(h, model, states, "states")
    assert int(adversarial.counterexamples(h1, model, zero_policy, states, 0.01)[0].sum()) <= n0 // 100
    certified = float(jnp.mean(jax.vmap(h1)(states) >= 0))
    assert 0.02 < certified < 0.15 and float(h1(jnp.zeros(2))) > 0
    printed = _descend(h, model, states, "params")
    assert int(adversarial.counterexamples(printed, model, zero_policy, states, 0.01)[0].sum()) > n0 // 2


def test_algorithm1_accepts_a_contracting_system_and_rolls_back_an_impossible_one(spec):
    low, high = jnp.asarray(spec.box_low), jnp.asarray(spec.box_high)
    mcfg = mala.MalaConfig(chains=256)
    cfg = BarrierConfig(hidden=(16,), burn_in=20, max_iters=400, success_iters=40, confirm_iters=60, chunk=20)
    h = Barrier(spec, jnp.zeros(2), cfg.hidden, key=jax.random.key(3))
    chains = mala.init(jax.random.key(4), low, high, mcfg)
    good = train_barrier(h, h, LinearModel(jnp.array([0.5, 0.6])), zero_policy, chains, jax.random.key(5), cfg, mcfg, low, high)
    assert good.success and good.iterations >= cfg.success_iters + cfg.confirm_iters
    # Leaving the safe set in one step from everywhere but the origin (s' = 3 s): no certificate with s0 = 0 and a
    # non-trivial set exists; the budget runs out and h_ref comes back unchanged.
    cfg_bad = dataclasses.replace(cfg, max_iters=100)
    bad = train_barrier(h, h, LinearModel(jnp.array([3.0])), zero_policy, chains, jax.random.key(6), cfg_bad, mcfg, low, high)
    if not bad.success:
        assert bad.h is h and bad.iterations == 100
    else:  # it may succeed only by shrinking C_h to (numerically) the start state
        states = spec.sample_box(jax.random.key(7), 20_000)
        assert float(jnp.mean(jax.vmap(bad.h)(states) >= 0)) < 0.01


def test_safe_action_takes_the_first_certified_candidate_else_the_safeguard(spec):
    from barrax.rl import sac

    state = sac.init(jax.random.key(0), 2, (-2.0,), (2.0,), sac.SACConfig(actor_hidden=(8,)))
    h = Barrier(spec, jnp.zeros(2), (8,), key=jax.random.key(1))
    s = jnp.array([0.2, 0.0])
    safeguard = lambda s: jnp.array([1.5])
    # A model whose successor is s + b a: with b = 0 every candidate keeps s, which is certified.
    ok_model = LinearModel(jnp.array([1.0]), 0.0)
    a, used = explore.safe_action(jax.random.key(2), state.actor, safeguard, h, ok_model, s, 16, 2.0, False)
    assert not bool(used)
    cands = explore.candidates(jax.random.key(2), state.actor, s, 16, 2.0, False)
    np.testing.assert_allclose(a, cands[0])
    # A model that throws every state far out of the safe set: no candidate is certified.
    bad_model = LinearModel(jnp.array([50.0]), 0.0)
    a, used = explore.safe_action(jax.random.key(2), state.actor, safeguard, h, bad_model, s, 16, 2.0, True)
    assert bool(used) and float(a[0]) == 1.5
    # Uniform candidates span the action box; noisy ones narrow from wide to the mean.
    u = explore.candidates(jax.random.key(3), state.actor, s, 4000, 2.0, True)
    assert float(u.min()) < -1.9 and float(u.max()) > 1.9
    n = explore.candidates(jax.random.key(3), state.actor, s, 100, 2.0, False)
    assert float(jnp.abs(n[-10:] - state.actor(s)).max()) < float(jnp.abs(n[:10] - state.actor(s)).max())


def test_episodes_count_every_step_and_violation():
    env = barrax.make("pendulum-upright")

    def push(key, params, s):  # full torque away from upright: falls over within the horizon
        return jnp.sign(s[0] + 1e-3)[None] * 2.0, jnp.zeros((), bool)

    tr = explore.episodes(env, push, None, jax.random.key(0), 3)
    assert tr.alive.shape == (3, env.spec.horizon)
    steps = np.asarray(tr.alive).sum(1)
    assert int(tr.violations) == 3 and np.all(steps < env.spec.horizon)
    # after the violating step nothing is alive, and the violation is the last alive step
    for e in range(3):
        last = steps[e] - 1
        assert bool(tr.terminated[e, last]) and not np.asarray(tr.terminated[e, :last]).any()


class _Ball(eqx.Module):
    """h(s) = r^2 - |s / half|^2 (box-scaled): a certified ellipse about the origin, 1 % of the box's area."""

    half: jax.Array
    r: float = 0.11

    def __call__(self, s):
        return self.r**2 - jnp.sum((s / self.half) ** 2)


def test_chains_outside_the_certified_set_are_drawn_into_it(spec):
    low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
    h = _Ball((high - low) / 2)
    cfg = mala.MalaConfig(chains=500)
    chains = mala.init(jax.random.key(0), low, high, cfg)
    inside = lambda c: float(jnp.mean(jax.vmap(h)(c.s) >= 0))  # noqa: E731
    assert inside(chains) < 0.05
    # the original's hard objective, in our sign convention: h - 1000 outside rises towards C_h
    params = (h, LinearModel(jnp.array([0.5])), zero_policy, 0.01)
    chains, _ = mala.run(chains, jax.random.key(1), adversarial.chain_objective, params, low, high, cfg, 300)
    assert inside(chains) > 0.9, inside(chains)  # with -h - 1000 (the old sign) they drift to the box's corners
