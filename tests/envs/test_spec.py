"""SafetySpec invariants (hypothesis), shapes and dtypes, jit/vmap without retracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import barrax
from barrax.envs import SafeEnv, box_obstacle_margin, interval_barrier

JAX_IDS = [i for i in barrax.envs.env_ids() if isinstance(barrax.make(i), SafeEnv)]


def _state(env, draw):
    lo, hi = np.asarray(env.spec.box_low), np.asarray(env.spec.box_high)
    f32 = lambda v: float(np.float32(v))
    return np.array([draw(st.floats(f32(a - (b - a) / 2), f32(b + (b - a) / 2), width=32)) for a, b in zip(lo, hi)], np.float32)


@pytest.mark.parametrize("env_id", JAX_IDS)
def test_initial_states_are_safe_and_well_typed(env_id):
    env = barrax.make(env_id)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 4096))
    assert states.s.shape == (4096, env.spec.dim) and states.s.dtype == jnp.float32
    assert states.t.dtype == jnp.int32 and int(states.t.max()) == 0
    assert not bool(jnp.any(jax.vmap(env.spec.is_unsafe)(states.s)))
    assert bool(jnp.all(jax.vmap(env.spec.margin)(states.s) < 1))


def test_diverse_cartpole_initial_x_spans_minus_two_to_two():
    env = barrax.make("cartpole-balance-diverse")
    x = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 4096)).s[:, 0]
    assert float(x.min()) < -1.9 and float(x.max()) > 1.9 and float(jnp.abs(x).max()) <= 2.0


@pytest.mark.parametrize("env_id", JAX_IDS)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_margin_exceeds_one_exactly_on_unsafe_states(env_id, data):
    env = barrax.make(env_id)
    s = jnp.asarray(_state(env, data.draw))
    m, unsafe = float(env.spec.margin(s)), bool(env.spec.is_unsafe(s))
    assert (m > 1) == unsafe
    assert m >= 0


@settings(max_examples=500, deadline=None)
@given(x=st.floats(-10, 10, width=32), half=st.floats(0.0625, 5, width=32))
def test_interval_barrier_is_zero_at_centre_one_on_boundary(x, half):
    x, half = np.float32(x), np.float32(half)
    b = float(interval_barrier(jnp.float32(x), -half, half))
    assert (b > 1) == (abs(x) > half)
    assert float(interval_barrier(jnp.float32(0), -half, half)) == pytest.approx(0, abs=1e-6)
    assert float(interval_barrier(half, -half, half)) == pytest.approx(1, abs=1e-5)
    assert float(interval_barrier(np.nextafter(half, np.float32(np.inf)), -half, half)) > 1


@settings(max_examples=500, deadline=None)
@given(
    x=st.lists(st.floats(-10, 10, width=32), min_size=2, max_size=2),
    low=st.lists(st.floats(-5, 5, width=32), min_size=2, max_size=2),
    width=st.lists(st.floats(0.125, 5, width=32), min_size=2, max_size=2),
)
def test_box_obstacle_margin_exceeds_one_exactly_on_the_closed_box(x, low, width):
    flush = lambda v: np.where(np.abs(v) < np.finfo(np.float32).tiny, np.float32(0), v)  # XLA on CPU flushes subnormals
    x, low = flush(np.array(x, np.float32)), flush(np.array(low, np.float32))
    high = (low + np.array(width, np.float32)).astype(np.float32)
    m = float(box_obstacle_margin(jnp.asarray(x), tuple(low), tuple(high)))
    assert (m > 1) == bool(np.all((low <= x) & (x <= high))) and m >= 0
    assert float(box_obstacle_margin(jnp.asarray(high), tuple(low), tuple(high))) == pytest.approx(1, abs=1e-6)
    outside = np.nextafter(high, np.float32(np.inf))  # one ulp out on both coordinates: m = exp(-distance in half-widths)
    want = np.exp(-np.linalg.norm((outside.astype(np.float64) - high) / ((high.astype(np.float64) - low) / 2)))
    assert float(box_obstacle_margin(jnp.asarray(outside), tuple(low), tuple(high))) == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("env_id", ["cartpole-balance", "pendulum-upright"])
def test_boundary_states_exactly(env_id):
    env = barrax.make(env_id)
    i, limit = (0, 2.4) if env_id.startswith("cartpole") else (0, 1.5)
    s = np.zeros(env.spec.dim, np.float32)
    s[i] = np.float32(limit)
    assert not bool(env.spec.is_unsafe(jnp.asarray(s))) and float(env.spec.margin(jnp.asarray(s))) <= 1
    s[i] = np.nextafter(np.float32(limit), np.float32(10))
    assert bool(env.spec.is_unsafe(jnp.asarray(s))) and float(env.spec.margin(jnp.asarray(s))) > 1


@pytest.mark.parametrize("env_id", JAX_IDS)
def test_step_shapes_dtypes_and_info(env_id):
    env = barrax.make(env_id)
    state = env.reset(jax.random.key(0))
    action = env.action_space.sample(jax.random.key(1))
    nxt, r, done, info = env.step(jax.random.key(2), state, action)
    assert nxt.s.shape == state.s.shape and nxt.s.dtype == jnp.float32
    assert r.shape == () and r.dtype == jnp.float32
    assert done.dtype == jnp.bool_ and int(nxt.t) == 1
    assert set(info) >= {"unsafe", "cost", "terminated", "truncated"}
    assert env.observe(nxt).shape == (env.spec.dim,)


@pytest.mark.parametrize("env_id", JAX_IDS)
def test_jit_and_vmap_step_compile_once(env_id):
    env = barrax.make(env_id)
    traces = []

    def step(keys, states, actions):
        traces.append(1)
        return jax.vmap(env.step)(keys, states, actions)

    fn = jax.jit(step)
    for seed in range(3):
        keys = jax.random.split(jax.random.key(seed), 64)
        states = jax.vmap(env.reset)(keys)
        actions = jax.vmap(env.action_space.sample)(keys)
        out = fn(keys, states, actions)
        assert out[0].s.shape == (64, env.spec.dim)
    assert len(traces) == 1


def test_horizon_truncates_and_is_not_a_violation():
    env = barrax.make("pendulum-upright")
    state = barrax.envs.EnvState(jnp.zeros(2), jnp.int32(env.spec.horizon - 1))
    _, _, done, info = env.step(jax.random.key(0), state, jnp.zeros(1))
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])


def test_make_unknown_env_names_the_allowed_ones():
    with pytest.raises(barrax.BarraxError, match="unknown env 'nope'.*cartpole-balance"):
        barrax.make("nope")
