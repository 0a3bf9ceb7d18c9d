"""`cartpole-sde`: the drift against a mass-matrix formulation and its linearisation, the Euler sub-steps, the noise
statistics, the paper's initial box and unsafe set with the margin, and controllers from the linearisation.

Statistical checks use a fixed seed and a 5-standard-error tolerance, as in test_sde2d.py.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import barrax
from barrax.envs import EnvState
from barrax.envs.cartpole_sde import CartPoleSde

ENV: CartPoleSde = barrax.make("cartpole-sde")
DT, SIGMA = 0.1, 0.03
CODE_GAIN = (-0.0652, -0.2577, -1.3080, -0.6947)  # the code's initial linear controller (cartpole.py, Controller)
A_LIN = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [0, -1, 0, 0], [0, -2, 0, 0]], np.float64)  # at s = 0, u = 0
B_LIN = np.array([0, 0, 1, 1], np.float64)


def mass_matrix_drift(s, u):
    """M(theta) (x_ddot, theta_ddot) = (u + sin(theta) theta_dot^2, -sin(theta)), M = [[2, -cos], [-cos, 1]], solved
    numerically in float64: the code's closed form `_f` is this system's Cramer's rule."""
    x, theta, v, theta_dot = np.asarray(s, np.float64)
    u = float(np.clip(u, -10, 10))
    m = np.array([[2.0, -np.cos(theta)], [-np.cos(theta), 1.0]])
    acc = np.linalg.solve(m, [u + np.sin(theta) * theta_dot**2, -np.sin(theta)])
    return np.array([v, theta_dot, acc[0], acc[1]])


def _grid(n=256, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(ENV.spec.box_low), np.asarray(ENV.spec.box_high)
    return rng.uniform(lo, hi, (n, 4)).astype(np.float32), rng.uniform(-14, 14, n).astype(np.float32)


# --- drift and integration ------------------------------------------------------------------------------------------


def test_drift_matches_the_mass_matrix_formulation():
    states, actions = _grid()  # actions beyond [-10, 10] check the clipping
    got = np.asarray(jax.vmap(ENV.drift)(jnp.asarray(states), jnp.asarray(actions[:, None])), np.float64)
    want = np.stack([mass_matrix_drift(s, a) for s, a in zip(states, actions)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_linearisation_at_rest_by_central_finite_differences():
    """d f / d s = A_LIN and d f / d u = B_LIN at the origin: theta_ddot = u - 2 theta (theta = 0 is stable)."""
    drift = jax.jit(lambda s, a: ENV.drift(s, a))
    eps = 1e-3
    zero, u0 = np.zeros(4, np.float32), np.zeros(1, np.float32)
    for i in range(4):
        e = np.zeros(4, np.float32)
        e[i] = eps
        fd = (np.asarray(drift(zero + e, u0), np.float64) - np.asarray(drift(zero - e, u0), np.float64)) / (2 * eps)
        np.testing.assert_allclose(fd, A_LIN[:, i], atol=1e-3)
    fd_u = (np.asarray(drift(zero, u0 + eps)) - np.asarray(drift(zero, u0 - eps))) / (2 * eps)
    np.testing.assert_allclose(fd_u, B_LIN, atol=1e-3)


def test_drift_is_odd_under_the_mirror_symmetry():
    """(x, theta, v, theta_dot, u) -> -(...) maps solutions to solutions, so f(-s, -u) = -f(s, u)."""
    states, actions = _grid(64, 1)
    f = np.asarray(jax.vmap(ENV.drift)(jnp.asarray(states), jnp.asarray(actions[:, None])))
    f_mirror = np.asarray(jax.vmap(ENV.drift)(jnp.asarray(-states), jnp.asarray(-actions[:, None])))
    np.testing.assert_allclose(f_mirror, -f, atol=1e-6)


def test_dynamics_is_ten_euler_substeps_of_the_drift():
    states, actions = _grid(64, 2)
    got = np.asarray(jax.vmap(ENV.dynamics)(jnp.asarray(states), jnp.asarray(actions[:, None])))
    for s, a, g in zip(states, actions, got):
        x = s.astype(np.float64)
        for _ in range(10):
            x = x + 0.01 * mass_matrix_drift(x, a)
        np.testing.assert_allclose(g, x, rtol=1e-5, atol=1e-5)
    one = dataclasses.replace(ENV, substeps=1)
    s, a = jnp.asarray(states[0]), jnp.asarray(actions[:1])
    np.testing.assert_allclose(one.dynamics(s, a), s + DT * ENV.drift(s, a), rtol=1e-6)


def test_equilibrium_is_a_fixed_point():
    np.testing.assert_array_equal(ENV.dynamics(jnp.zeros(4), jnp.zeros(1)), np.zeros(4))
    s = jnp.asarray([1.3, 0.0, 0.0, 0.0])  # any cart position, at rest, hanging straight: x does not matter
    np.testing.assert_allclose(ENV.dynamics(s, jnp.zeros(1)), s, atol=1e-7)


# --- noise ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("s,a,seed", [((-0.067, -0.55, -0.35, 0.53), 0.3, 11), ((0.5, 0.9, 1.0, -2.0), -4.0, 12)])
def test_noise_is_additive_on_x_and_theta_with_covariance_dt_g_gt(s, a, seed):
    n = 200_000
    state = EnvState(jnp.asarray(s, jnp.float32), jnp.int32(0))
    action = jnp.asarray([a], jnp.float32)
    step = jax.jit(jax.vmap(lambda k: ENV.step(k, state, action)[0].s))
    xs = np.asarray(step(jax.random.split(jax.random.key(seed), n)), np.float64)
    det = np.asarray(ENV.dynamics(state.s, action), np.float64)
    inc = xs - det  # the drift's contribution removed
    np.testing.assert_allclose(inc[:, 2:], 0, atol=1e-6)  # no noise on the velocities
    var_want = DT * SIGMA**2  # dt * G G^T = diag(9e-5, 9e-5, 0, 0)
    sd = np.sqrt(var_want)
    assert np.abs(inc[:, :2].mean(0)).max() < 5 * sd / np.sqrt(n)
    assert np.abs(inc[:, :2].var(0, ddof=1) - var_want).max() < 5 * var_want * np.sqrt(2 / (n - 1))
    assert abs(np.corrcoef(inc[:, 0], inc[:, 1])[0, 1]) < 5 / np.sqrt(n)  # independent noise on x and theta
    z = inc[:, :2] / sd
    p = 0.682689492
    assert np.abs(np.mean(np.abs(z) < 1, axis=0) - p).max() < 5 * np.sqrt(p * (1 - p) / n)
    assert np.abs(np.mean(z**4, axis=0) - 3).max() < 5 * np.sqrt(96 / n)


# --- sets -----------------------------------------------------------------------------------------------------------


def test_initial_states_are_uniform_in_the_papers_box():
    n = 100_000
    s = np.asarray(jax.vmap(ENV.reset)(jax.random.split(jax.random.key(13), n)).s, np.float64)
    lo, hi = np.array([-0.167, -0.6]), np.array([0.033, -0.5])
    assert np.all(s[:, :2] >= lo.astype(np.float32)) and np.all(s[:, :2] <= hi.astype(np.float32))
    u = (s[:, :2] - lo) / (hi - lo)
    assert np.abs(u.mean(0) - 0.5).max() < 5 * np.sqrt(1 / 12 / n) and u.min() < 1e-3 and u.max() > 0.999
    assert np.all(s[:, 2] == np.float32(-0.35)) and np.all(s[:, 3] == np.float32(0.53))
    assert float(jax.vmap(ENV.spec.margin)(jnp.asarray(s, jnp.float32)).max()) < 0.5


@settings(max_examples=800, deadline=None)
@given(x=st.floats(-2.5, 1.0, width=32), rest=st.lists(st.floats(-3, 3, width=32), min_size=3, max_size=3))
def test_unsafe_is_x_at_most_minus_0_75_and_margin_agrees_exactly(x, rest):
    s = jnp.asarray([x, *rest], jnp.float32)
    unsafe, m = bool(ENV.spec.is_unsafe(s)), float(ENV.spec.margin(s))
    assert unsafe == (np.float32(x) <= np.float32(-0.75))
    assert (m > 1) == unsafe and m >= 0


def test_boundary_margin_values_and_gradients():
    f = np.float32
    on = jnp.asarray([-0.75, 0.3, 0.0, 0.0], jnp.float32)
    assert bool(ENV.spec.is_unsafe(on)) and float(ENV.spec.margin(on)) == pytest.approx(1, abs=1e-6)
    assert float(ENV.spec.margin(on)) > 1
    out = on.at[0].set(np.nextafter(f(-0.75), f(1)))
    assert not bool(ENV.spec.is_unsafe(out)) and float(ENV.spec.margin(out)) <= 1
    assert float(ENV.spec.margin(out)) == pytest.approx(1, abs=1e-6)
    # outside: exp(-(x + 0.75) / 0.625), in half-widths of the code's unsafe-sample interval [-2, -0.75]
    for x in (-0.5, 0.0, 1.0):
        assert float(ENV.spec.margin(on.at[0].set(x))) == pytest.approx(np.exp(-(x + 0.75) / 0.625), rel=1e-5)
    # inside: 1 + 99.5 * depth, saturating at 100.5 from the middle of [-2, -0.75] on, however far x goes
    assert float(ENV.spec.margin(on.at[0].set(-1.0))) == pytest.approx(1 + 99.5 * 0.4, rel=1e-4)
    for x in (-1.375, -2.0, -10.0):
        assert float(ENV.spec.margin(on.at[0].set(x))) == pytest.approx(100.5, rel=1e-4)
    pts = jnp.asarray([[x, 0.1, 0.0, 0.0] for x in (-3.0, -1.375, -0.75, -0.7, 0.0, 2.0)], jnp.float32)
    grads = np.asarray(jax.vmap(jax.grad(ENV.spec.margin))(pts))
    assert np.all(np.isfinite(grads)) and np.all(grads[:, 1:] == 0)  # only x matters


# --- controllers, episodes ------------------------------------------------------------------------------------------


@jax.jit
@functools.partial(jax.vmap, in_axes=(0, None))
def _episode(key, gain):
    k0, k1 = jax.random.split(key)

    def body(carry, key):
        state, alive, ret = carry
        nxt, r, done, info = ENV.step(key, state, jnp.reshape(gain @ state.s, (1,)))
        return (nxt, alive & ~done, ret + jnp.where(alive, r, 0.0)), (alive & info["unsafe"], nxt.s)

    init = (ENV.reset(k0), jnp.bool_(True), jnp.float32(0))
    (_, _, ret), (unsafe, states) = jax.lax.scan(body, init, jax.random.split(k1, ENV.spec.horizon))
    return ret, unsafe.any(), states


def _episodes(gain, n, seed):
    """n episodes of u = gain @ s: (returns until done, violated, states after each step); compiled once."""
    out = _episode(jax.random.split(jax.random.key(seed), n), jnp.asarray(gain, jnp.float32))
    return tuple(np.asarray(x) for x in out)


def test_lqr_of_the_linearisation_is_safe_and_the_codes_initial_gain_is_not():
    """LQR (Q = diag(10, 1, 1, 1), R = 1) on (A_LIN, B_LIN) stops the cart's initial drift before x = -0.75; the code's
    initial gain is stable too but too slow on x (closed-loop eigenvalue -0.055), so it drifts across."""
    p = scipy.linalg.solve_continuous_are(A_LIN, B_LIN[:, None], np.diag([10.0, 1, 1, 1]), np.eye(1))
    lqr = -(B_LIN[None] @ p)[0]
    ret, unsafe, states = _episodes(lqr, 500, seed=14)
    assert not unsafe.any()
    assert states[..., 0].min() > -0.6  # measured -0.38
    lo, hi = np.asarray(ENV.spec.box_low), np.asarray(ENV.spec.box_high)
    assert np.all((states >= lo) & (states <= hi))  # the state box holds the stabilised trajectories
    assert np.abs(states[:, -1, :2]).mean(0).max() < 0.2  # and they settle near the origin (measured 0.15, 0.10)
    assert -35 < ret.mean() < -15  # measured -24.7 (5.0) over the 100 steps of the code's reward
    _, unsafe, _ = _episodes(CODE_GAIN, 500, seed=14)
    assert unsafe.mean() > 0.95  # measured 100 %


def test_summary_states_noise_horizon_and_dt():
    row = ENV.summary()
    assert row["horizon"] == "100" and row["dt"] == "0.1 s" and row["actions"] == "Box([-10, 10])"
    assert "noise 0.03 dW on x and theta" in row["reward"] and "Euler 10 x 0.01 s" in row["reward"]
    assert row["unsafe set"] == "x <= -0.75 (closed)" and "theta in [-0.6, -0.5]" in row["initial set"]
