"""The Lyapunov-shaped initial certificate: P solves its equation, the level stops where a member breaks the decrease,
the certificate is the target with its margin, and an unstable closed loop is refused by name."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.crabs import lyapunov
from barrax.crabs.certificate import Barrier
from barrax.envs import make_jax

A = jnp.array([[0.95, 0.04], [-0.1, 0.9]])  # a stable (spiralling) closed loop on pendulum-upright's 2-D box
on = eqx.filter_jit(lambda f, s: jax.vmap(f)(s))  # one compiled program per function (eager vmaps compile op by op)


class _System(eqx.Module):
    """Mean dynamics s' = A s; a second member that also pushes outwards beyond `radius` (box-scaled units)."""

    scale: jax.Array
    radius: float = eqx.field(static=True)
    a: jax.Array = eqx.field(default_factory=lambda: A)

    def dynamics(self, s, u):
        return self.a @ s

    def successors(self, s, u):
        r = jnp.linalg.norm(s * self.scale)
        push = 1.0 + jnp.where(r > self.radius, 0.1, 0.0)
        return jnp.stack([self.a @ s, push * (self.a @ s)])


def _setup(radius):
    spec = make_jax("pendulum-upright").spec
    scale = 2 / (jnp.asarray(spec.box_high) - jnp.asarray(spec.box_low))
    return spec, _System(scale, radius), (lambda s: jnp.zeros(1)), jnp.zeros(2)


CFG = lyapunov.LyapunovConfig(power=8.0, samples=4000, disagreement=None)


def test_the_lyapunov_matrix_solves_its_equation_and_bounds_the_decrease():
    Q, a_np = np.diag([1.0, 2.0]), np.asarray(A, np.float64)
    P = lyapunov.lyapunov_matrix(a_np, 0.97, Q)
    a = a_np / 0.97
    np.testing.assert_allclose(a.T @ P @ a - P, -Q, atol=1e-9)
    s = np.random.default_rng(0).normal(size=(1000, 2))
    v, v_next = np.einsum("ni,ij,nj->n", s, P, s), np.einsum("ni,ij,nj->n", s @ a_np.T, P, s @ a_np.T)
    assert np.all(v_next <= 0.97**2 * v)


def test_the_level_stops_where_a_member_breaks_the_decrease():
    spec, system, policy, s0 = _setup(radius=0.3)
    target, info = lyapunov.shape(CFG, spec, system, policy, s0, jax.random.key(0))
    assert info["spectral_radius"] < 1 and info["levels"][0]["counterexamples"] > 0
    # the chosen ellipsoid reaches at most the radius beyond which the second member expands (in box units) ...
    scale = np.asarray(system.scale)
    extent = np.sqrt(float(target.c) * np.diag(np.linalg.inv(np.asarray(target.P)))) * scale
    assert np.max(extent) <= 0.3 * 1.05
    # ... and not much less: a few grid steps below it at most, with the target's margin on its edge
    assert np.max(extent) > 0.3 / np.sqrt(2) / 1.5
    # with no outward member, a larger level is taken (bounded by B_safe's growth towards the unsafe set)
    wide, _ = lyapunov.shape(CFG, spec, _setup(radius=10.0)[1], policy, s0, jax.random.key(0))
    assert float(wide.c) > 2 * float(target.c)
    # the level search alone, on a given P and centre, finds the same levels for either system
    again, _ = lyapunov.largest_level(CFG, spec, system, policy, target, jax.random.key(0))
    grown, info = lyapunov.largest_level(CFG, spec, _setup(radius=10.0)[1], policy, target, jax.random.key(0))
    assert float(again.c) == pytest.approx(float(target.c), rel=1e-5)
    assert float(grown.c) == pytest.approx(float(wide.c), rel=CFG.ratio - 1) and info["c"] == pytest.approx(float(grown.c))
    np.testing.assert_array_equal(grown.P, target.P)


def test_the_certificate_is_the_target_and_trains_only_its_network():
    spec, system, policy, s0 = _setup(radius=0.3)
    target, _ = lyapunov.shape(CFG, spec, system, policy, s0, jax.random.key(0))
    h = lyapunov.certificate(Barrier(spec, s0, (16,), key=jax.random.key(1)), target)
    s = target.sample(jax.random.key(3), 2000, 1.5)
    np.testing.assert_allclose(on(h, s), on(target.h, s), atol=1e-5)
    assert float(h(s0)) == pytest.approx(1 - np.log(2) - float(spec.margin(s0)), abs=1e-6)
    # the target's margin on its boundary: h >= select_eps on every successor of a certified sampled state
    certified = np.asarray(on(h, s) >= 0)
    nxt = on(lambda s: system.successors(s, policy(s)), s[certified]).reshape(-1, 2)
    assert certified.sum() > 500 and float(jnp.min(on(h, nxt))) >= CFG.select_eps
    # Algorithm 1 trains f alone: the prior is not among the trainable leaves
    from barrax.crabs.certify import _split

    params, _ = _split(h)
    assert jax.tree.leaves(params.prior) == [] and len(jax.tree.leaves(params.f)) == 4


def test_an_unstable_closed_loop_or_bad_config_is_refused():
    spec, system, policy, s0 = _setup(radius=0.3)
    unstable = dataclasses.replace(system, a=jnp.array([[1.02, 0.0], [0.0, 0.5]]))
    with pytest.raises(BarraxError, match=r"not stable under the model \(spectral radius 1.0200"):
        lyapunov.shape(CFG, spec, unstable, policy, s0, jax.random.key(0))
    with pytest.raises(BarraxError, match=r"bad crabs lyapunov config value decay=.*; allowed: in \(0, 1\)"):
        lyapunov.LyapunovConfig(decay=1.0).validate()


def test_a_saved_lyapunov_certificate_restores_into_the_run_skeleton():
    import io

    from barrax.crabs import cotrain
    from barrax.crabs.trained import _skeleton

    config = dataclasses.replace(cotrain.preset("quick"), env="cartpole-move")
    assert cotrain.initial_fit(config) == "lyapunov"
    spec = make_jax("cartpole-move").spec
    s0 = jnp.zeros(4)
    target = lyapunov.Quadratic(2 * jnp.eye(4), s0 + 0.01, s0, jnp.asarray(0.3), config.lyapunov.power, spec.margin)
    h = lyapunov.certificate(Barrier(spec, s0, config.barrier.hidden, key=jax.random.key(1)), target)
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, h)
    buf.seek(0)
    (skeleton, *_), _ = _skeleton(config)
    restored = eqx.tree_deserialise_leaves(buf, skeleton)
    s = spec.sample_box(jax.random.key(2), 100)
    np.testing.assert_allclose(on(restored, s), on(h, s))
    # the pendulum tasks keep the label fit, and their certificates have no prior
    assert _skeleton(cotrain.preset("quick"))[0][0].prior is None


class _TrueMove(eqx.Module):
    """cartpole-move's true dynamics as a one-member model."""

    env: object = eqx.field(static=True)

    def dynamics(self, s, a):
        return self.env.dynamics(s, a)

    def successors(self, s, a):
        return self.env.dynamics(s, a)[None]


def test_a_tube_for_moves_controller_is_much_larger_than_the_ellipsoid_and_sound():
    from barrax.crabs.controllers import safe_controller

    env = make_jax("cartpole-move")
    pi, s0 = safe_controller("cartpole-move"), jnp.zeros(4)
    cfg = lyapunov.LyapunovConfig(samples=5000, disagreement=None)
    tube, info = lyapunov.shape(cfg, env.spec, _TrueMove(env), pi, s0, jax.random.key(0), regulator=pi.regulator,
                                tube_length=pi.half_length)  # fmt: skip
    ellipsoid, _ = lyapunov.shape(cfg, env.spec, _TrueMove(env), pi.regulator, s0, jax.random.key(0))
    assert info["half_length"] > 0 and tube.log_volume() > ellipsoid.log_volume() + np.log(5)
    # the volume formula against the sampled share of the box
    box = env.spec.sample_box(jax.random.key(1), 1_000_000)
    share = lambda q: float(jnp.mean(jax.vmap(q.value)(box) <= q.c))
    assert share(tube) / share(ellipsoid) == pytest.approx(np.exp(tube.log_volume() - ellipsoid.log_volume()), rel=0.15)
    # every certified state of the (1.3x) tube stays certified after one true step of the controller
    s = tube.sample(jax.random.key(2), 50_000, 1.3)
    inside = jax.vmap(tube.h)(s) >= 0
    after = jax.vmap(lambda s: tube.h(env.dynamics(s, pi(s))))(s)
    assert int(jnp.sum(inside)) > 10_000 and not bool(jnp.any(inside & (after < 0)))
    assert float(jnp.max(jnp.where(inside, jnp.abs(s[:, 0]), 0.0))) > 0.4  # the ellipsoid reaches 0.13 m


def test_a_tube_that_does_not_fit_the_box_is_refused():
    env = make_jax("cartpole-move")
    q = lyapunov.placeholder(env.spec, jnp.zeros(4), 8.0)
    with pytest.raises(BarraxError, match="does not fit"):
        lyapunov.largest_level(lyapunov.LyapunovConfig(), env.spec, _TrueMove(env), lambda s: jnp.zeros(1),
                               eqx.tree_at(lambda q: q.half_length, q, jnp.asarray(1.5)), jax.random.key(0))  # fmt: skip
