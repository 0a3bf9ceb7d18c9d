"""Bound propagation: sound on every primitive and system we use, exact on linear maps, tighter than intervals."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import barrax
from barrax._errors import BarraxError
from barrax.envs import interval_barrier
from barrax.verify.bounds import batched_bounds, bounds, interval

_MLP_TANH = eqx.nn.MLP(2, 1, 32, 2, activation=jnp.tanh, key=jax.random.key(1))
_MLP_RELU = eqx.nn.MLP(2, 3, 32, 2, activation=jax.nn.relu, key=jax.random.key(2))
_PENDULUM = barrax.make("pendulum-upright")
_CARTPOLE = barrax.make("cartpole-balance")
_MOVE = barrax.make("cartpole-move")

# name -> (function of a 2-D state, a box that the function is defined on)
FUNCTIONS = {
    "sin": lambda s: jnp.sin(3 * s[0]) + jnp.cos(2 * s[1]),
    "tanh_sigmoid": lambda s: jnp.tanh(s[0] * s[1]) + jax.nn.sigmoid(4 * s[0] - s[1]),
    "exp_log": lambda s: jnp.exp(s[0]) + jnp.log1p(s[1] ** 2) + jnp.log(2 + jnp.sin(s[0])),
    "powers": lambda s: s[0] ** 3 - 2 * s[1] ** 2 + s[0] * s[1],
    "abs_relu_max": lambda s: jnp.abs(s[0] - s[1]) + jax.nn.relu(s[0]) - jnp.maximum(s[0], s[1]) + jnp.minimum(s[1], 0.3),
    "clip_where": lambda s: jnp.where(s[0] > s[1], jnp.clip(s[0], -0.5, 0.5), s[1] ** 2),
    "divide": lambda s: s[0] / (2.5 + jnp.sin(s[1])) + 1.0 / (3 + s[0]),
    "sqrt": lambda s: jnp.sqrt(s[0] ** 2 + s[1] ** 2 + 0.1),
    "softplus": lambda s: jax.nn.softplus(5 * s[0]) - jax.nn.softplus(s[0] - s[1]),
    "angle_normalize": lambda s: ((4 * s[0] + jnp.pi) % (2 * jnp.pi)) - jnp.pi,
    "interval_barrier": lambda s: interval_barrier(s[0], -0.8, 0.8) + interval_barrier(s[1], -1.5, 1.5),
    "reduce": lambda s: jnp.max(jnp.stack([s[0], s[1], s[0] * s[1]])) + jnp.min(jnp.stack([s[0], -s[1]])),
    "mlp_tanh": lambda s: _MLP_TANH(s)[0],
    "mlp_relu": lambda s: jnp.max(_MLP_RELU(s)),
    "pendulum": lambda s: _PENDULUM.dynamics(s, jnp.clip(-10 * s[0] - 2 * s[1], -2, 2)[None]),
    "cartpole": lambda s: _CARTPOLE.dynamics(jnp.stack([s[0], s[1], 0.1 * s[0], s[1]]), (s[0] > 0).astype(jnp.int32)),
    "inverted_pendulum": lambda s: _MOVE.dynamics(jnp.stack([0.3 * s[0], 0.1 * s[1], s[1], -s[0]]), jnp.stack([s[0] + s[1]])),
}


def _samples(lo, hi, n=512, seed=0):
    lo, hi = np.asarray(lo), np.asarray(hi)
    corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(len(lo), -1).T
    rand = np.random.default_rng(seed).uniform(lo, hi, size=(n, len(lo)))
    return jnp.asarray(np.vstack([corners, rand, (lo + hi) / 2]), jnp.float32)


_jit_values = jax.jit(lambda fn, xs: jax.vmap(fn)(xs), static_argnums=0)


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
@settings(max_examples=25, deadline=None)
@given(
    centre=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    radius=st.tuples(st.floats(1e-4, 0.5), st.floats(1e-4, 0.5)),
    linear=st.booleans(),
)
def test_bounds_contain_every_sampled_value(name, centre, radius, linear):
    fn = FUNCTIONS[name]
    lo = np.asarray(centre, np.float32) - np.asarray(radius, np.float32)
    hi = np.asarray(centre, np.float32) + np.asarray(radius, np.float32)
    # The prover's path: rules jitted one primitive at a time (one jit of a whole system's bounds compiles for minutes).
    b = jax.tree.map(lambda c: c[0], batched_bounds(fn, jnp.asarray(lo)[None], jnp.asarray(hi)[None], linear=linear))
    xs = _samples(lo, hi)
    ys = _jit_values(fn, xs)
    for out_b, y in zip(jax.tree.leaves(b, is_leaf=lambda x: hasattr(x, "lo")), [ys]):
        assert bool(jnp.all(jnp.isfinite(out_b.lo)) and jnp.all(jnp.isfinite(out_b.hi))), (name, lo, hi)
        assert bool(jnp.all(y >= out_b.lo)), (name, lo, hi, float(jnp.min(y - out_b.lo)))
        assert bool(jnp.all(y <= out_b.hi)), (name, lo, hi, float(jnp.max(y - out_b.hi)))
        # The linear bounds themselves hold pointwise, not only their concretisation.
        dx = xs - (lo + hi) / 2  # the affine bounds are in the offset from the box centre
        lower = jnp.einsum("d...,nd->n...", out_b.al, dx) + out_b.bl
        upper = jnp.einsum("d...,nd->n...", out_b.au, dx) + out_b.bu
        assert bool(jnp.all(y >= lower - 1e-5 * (1 + jnp.abs(y)))) and bool(jnp.all(y <= upper + 1e-5 * (1 + jnp.abs(y))))


@pytest.mark.parametrize("name", ["sin", "mlp_tanh", "angle_normalize"])
def test_traced_and_batched_bounds_agree(name):
    fn = FUNCTIONS[name]
    lo = jnp.asarray([[-0.3, 0.2], [0.7, -1.0], [0.79, 1.4]])
    hi = lo + jnp.asarray([0.05, 0.2])
    batched = batched_bounds(fn, lo, hi)
    traced = jax.jit(jax.vmap(lambda a, c: bounds(fn, a, c)))(lo, hi)
    np.testing.assert_allclose(batched.lo, traced.lo, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(batched.hi, traced.hi, rtol=1e-5, atol=1e-5)


def test_linear_maps_are_exact_and_dependencies_cancel():
    w = jnp.asarray([[2.0, -3.0], [0.5, 1.0]])
    lo, hi = jnp.asarray([-1.0, 0.0]), jnp.asarray([1.0, 2.0])
    b_lo, b_hi = interval(lambda s: w @ s + 1.0, lo, hi)
    exact_lo = w @ ((lo + hi) / 2) + 1.0 - jnp.abs(w) @ ((hi - lo) / 2)
    exact_hi = w @ ((lo + hi) / 2) + 1.0 + jnp.abs(w) @ ((hi - lo) / 2)
    np.testing.assert_allclose(b_lo, exact_lo, atol=1e-5)
    np.testing.assert_allclose(b_hi, exact_hi, atol=1e-5)
    # x - x: zero width with linear bounds, the interval rule alone cannot see it.
    lin = interval(lambda s: s[0] * 3 - 3 * s[0], lo, hi)
    ibp = interval(lambda s: s[0] * 3 - 3 * s[0], lo, hi, linear=False)
    assert float(lin[1] - lin[0]) < 1e-4  # only the documented rounding slack (1e-6 relative per operation) remains
    np.testing.assert_allclose(ibp, (-6.0, 6.0), atol=1e-4)


def test_known_ranges_are_tight():
    one = lambda f, a, b: interval(lambda s: f(s[0]), jnp.asarray([a]), jnp.asarray([b]))
    np.testing.assert_allclose(one(jnp.sin, 0.0, math.pi), (0.0, 1.0), atol=1e-5)
    np.testing.assert_allclose(one(jnp.cos, -0.5, 4.0), (-1.0, 1.0), atol=1e-5)
    np.testing.assert_allclose(one(lambda x: x**2, -1.0, 2.0), (0.0, 4.0), atol=1e-5)
    np.testing.assert_allclose(one(jnp.abs, -3.0, 1.0), (0.0, 3.0), atol=1e-5)
    np.testing.assert_allclose(one(jnp.tanh, 0.5, 1.0), (math.tanh(0.5), math.tanh(1.0)), atol=1e-5)
    np.testing.assert_allclose(one(jax.nn.relu, -1.0, -0.5), (0.0, 0.0), atol=1e-6)
    # A decided comparison selects one branch exactly.
    np.testing.assert_allclose(one(lambda x: jnp.where(x > 0, x, -100.0), 1.0, 2.0), (1.0, 2.0), atol=1e-5)


def test_bounds_shrink_linearly_with_the_box_and_beat_intervals():
    """For a smooth network the bound width is O(r): first-order tight; intervals blow up with depth."""
    fn = FUNCTIONS["mlp_tanh"]
    c = jnp.asarray([0.2, -0.3])
    widths, ibp_widths = [], []
    for r in (1e-1, 1e-2, 1e-3):
        lo, hi = interval(fn, c - r, c + r)
        ilo, ihi = interval(fn, c - r, c + r, linear=False)
        widths.append(float(hi - lo))
        ibp_widths.append(float(ihi - ilo))
        assert lo >= ilo - 1e-6 and hi <= ihi + 1e-6
    grad = jax.grad(fn)(c)
    true_width_small = 2 * 1e-3 * float(jnp.sum(jnp.abs(grad)))
    assert widths[2] < 1.05 * true_width_small + 1e-5
    assert 8 < widths[1] / widths[2] < 12
    assert widths[0] < ibp_widths[0]


def test_unbounded_divisor_gives_infinite_not_nan_bounds():
    lo, hi = interval(lambda s: 1.0 / s[0], jnp.asarray([-1.0]), jnp.asarray([1.0]))
    assert float(lo) == -math.inf and float(hi) == math.inf


def test_unsupported_primitive_is_named():
    with pytest.raises(BarraxError, match="cumsum"):
        interval(lambda s: jnp.cumsum(s)[1], jnp.zeros(2), jnp.ones(2))


def test_bad_box_shapes_are_rejected():
    with pytest.raises(BarraxError, match="1-D"):
        interval(lambda s: s[0], jnp.zeros((2, 2)), jnp.ones((2, 2)))
