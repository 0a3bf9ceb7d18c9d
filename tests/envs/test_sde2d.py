"""`sde2d`: the drift against the paper's closed form, the integrator, the noise statistics, the sets and termination.

Statistical checks use a fixed seed and a 5-standard-error tolerance: for a correct env a deviation that large has
probability below 1e-6 per check, while the smallest plausible bugs (a missing sqrt(dt), noise on s1, a 10 % wrong
scale) are tens of standard errors away at these sample sizes.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import barrax
from barrax.envs import EnvState, Sde2d, box_obstacle_margin

ENV: Sde2d = barrax.make("sde2d")
DT, SIGMA = 0.06, 0.2
LOW, HIGH = (-1.0, 1.2), (0.0, 1.7)
LEARNED_K = (-0.5309, -3.3263)  # the learned controller in a comment of the original code (examples/l1_test.py)


def paper_drift(s, a):
    """ds1 = 0.8 s2 dt, ds2 = (a - 0.3 s1^3) dt: the paper's 2-D SDE (Section 4), in float64."""
    s = np.asarray(s, np.float64)
    return np.array([0.8 * s[1], np.clip(a, -5, 5) - 0.3 * s[0] ** 3])


def rk4(s, a, t=DT, n=600):
    s = np.asarray(s, np.float64)
    h = t / n
    for _ in range(n):
        k1 = paper_drift(s, a)
        k2 = paper_drift(s + h / 2 * k1, a)
        k3 = paper_drift(s + h / 2 * k2, a)
        k4 = paper_drift(s + h * k3, a)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def numpy_unsafe(s):
    """The closed box in numpy float32; subnormals count as 0, as XLA on CPU flushes them to zero."""
    s = np.asarray(s, np.float32)
    s = np.where(np.abs(s) < np.finfo(np.float32).tiny, np.float32(0), s)
    return bool(np.float32(-1) <= s[0] <= np.float32(0) and np.float32(1.2) <= s[1] <= np.float32(1.7))


def _grid():
    rng = np.random.default_rng(0)
    return rng.uniform(-3, 3, (256, 2)).astype(np.float32), rng.uniform(-7, 7, 256).astype(np.float32)


# --- drift and integration ------------------------------------------------------------------------------------------


def test_drift_matches_the_paper_closed_form():
    states, actions = _grid()  # actions beyond [-5, 5] check the clipping
    got = np.asarray(jax.vmap(ENV.drift)(jnp.asarray(states), jnp.asarray(actions[:, None])))
    want = np.stack([paper_drift(s, a) for s, a in zip(states, actions)])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_drift_jacobian_by_central_finite_differences():
    """d f / d s = [[0, 0.8], [-0.9 s1^2, 0]] and d f / d a = (0, 1), by central differences of the env's drift."""
    states, actions = _grid()
    actions = np.clip(actions, -4.9, 4.9)  # stay off the clip's kinks
    eps = 1e-2
    drift = jax.jit(lambda s, a: ENV.drift(s, a))
    for s, a in zip(states[:32], actions[:32]):
        for i in range(2):
            e = np.zeros(2, np.float32)
            e[i] = eps
            fd = (np.asarray(drift(s + e, a[None]), np.float64) - np.asarray(drift(s - e, a[None]), np.float64)) / (2 * eps)
            want = np.array([0.0, -0.9 * float(s[0]) ** 2]) if i == 0 else np.array([0.8, 0.0])
            np.testing.assert_allclose(fd, want, atol=2e-3)  # cubic: O(eps^2) error 3e-5, plus float32 rounding
        fd_a = (np.asarray(drift(s, (a + eps)[None])) - np.asarray(drift(s, (a - eps)[None]))) / (2 * eps)
        np.testing.assert_allclose(fd_a, [0.0, 1.0], atol=2e-3)


def test_dynamics_is_sixty_euler_substeps_of_the_drift():
    states, actions = _grid()
    got = np.asarray(jax.vmap(ENV.dynamics)(jnp.asarray(states), jnp.asarray(actions[:, None])))
    for s, a, g in zip(states, actions, got):
        x = s.astype(np.float64)
        for _ in range(60):
            x = x + 1e-3 * paper_drift(x, a)
        np.testing.assert_allclose(g, x, rtol=1e-5, atol=1e-5)
    one = dataclasses.replace(ENV, substeps=1)  # substeps=1 is one Euler step of the control step dt
    s, a = jnp.asarray(states[0]), jnp.asarray(actions[:1])
    np.testing.assert_allclose(one.dynamics(s, a), s + DT * ENV.drift(s, a), rtol=1e-6)


def test_dynamics_is_close_to_the_exact_flow_and_keeps_its_invariant():
    """Against RK4 (600 steps, float64); and E = s2^2/2 + 0.3 s1^4/(4 * 0.8) - a s1/0.8 is conserved under a held a."""
    states, actions = _grid()
    actions = np.clip(actions, -5, 5)
    got = np.asarray(jax.vmap(ENV.dynamics)(jnp.asarray(states), jnp.asarray(actions[:, None])), np.float64)
    ref = np.stack([rk4(s, a) for s, a in zip(states, actions)])
    assert np.abs(got - ref).max() < 1e-3  # measured 4.9e-4 on [-3, 3]^2 x [-5, 5]

    def energy(s, a):
        a = np.asarray(a, np.float64)
        return 0.5 * s[..., 1] ** 2 + 0.3 / (4 * 0.8) * s[..., 0] ** 4 - a / 0.8 * s[..., 0]

    assert np.abs(energy(ref, actions) - energy(states.astype(np.float64), actions)).max() < 1e-9  # the closed form
    assert np.abs(energy(got, actions) - energy(states.astype(np.float64), actions)).max() < 1e-2  # measured 4.8e-3


def test_equilibria_are_fixed_points():
    """(s1, 0) under a = 0.3 s1^3 is an equilibrium of the drift, so the deterministic step keeps it."""
    for s1 in (-1.5, -0.5, 0.0, 1.0):
        s = jnp.asarray([s1, 0.0], jnp.float32)
        a = jnp.asarray([0.3 * s1**3], jnp.float32)
        np.testing.assert_allclose(ENV.drift(s, a), [0.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(ENV.dynamics(s, a), s, atol=1e-6)


# --- noise ----------------------------------------------------------------------------------------------------------


def _next_states(s, a, n, seed):
    state = EnvState(jnp.asarray(s, jnp.float32), jnp.int32(0))
    keys = jax.random.split(jax.random.key(seed), n)
    step = jax.jit(jax.vmap(lambda k: ENV.step(k, state, jnp.asarray([a], jnp.float32))[0].s))
    return np.asarray(step(keys), np.float64), np.asarray(ENV.dynamics(state.s, jnp.asarray([a], jnp.float32)), np.float64)


@pytest.mark.parametrize("s,a,seed", [((-1.5, 0.5), 1.0, 7), ((0.7, -1.2), -4.0, 8)])
def test_noise_mean_is_the_deterministic_step_and_covariance_is_dt_g_gt(s, a, seed):
    n = 200_000
    xs, det = _next_states(s, a, n, seed)
    g = np.asarray(ENV.diffusion(jnp.asarray(s)), np.float64)
    np.testing.assert_array_equal(g, np.array([[0.0], [SIGMA]], np.float32))
    cov_want = DT * np.diag([0.0, SIGMA**2])  # dt * G G^T = diag(0, 0.0024)
    # s1 carries no noise: every sample is the deterministic step, so its variance and the covariance are exactly 0.
    assert np.all(xs[:, 0] == det[0])
    sd = np.sqrt(cov_want[1, 1])
    mean_se = sd / np.sqrt(n)
    assert abs(xs[:, 1].mean() - det[1]) < 5 * mean_se
    var = xs[:, 1].var(ddof=1)
    var_se = cov_want[1, 1] * np.sqrt(2 / (n - 1))  # the sample variance of a Gaussian
    assert abs(var - cov_want[1, 1]) < 5 * var_se
    np.testing.assert_allclose(np.cov(xs.T), cov_want, atol=5 * var_se)
    # Gaussian shape: the fraction within one standard deviation, and the excess kurtosis (SE sqrt(24 / n)).
    z = (xs[:, 1] - det[1]) / sd
    p = 0.682689492
    assert abs(np.mean(np.abs(z) < 1) - p) < 5 * np.sqrt(p * (1 - p) / n)
    assert abs(np.mean(z**4) - 3) < 5 * np.sqrt(96 / n)  # Var(z^4) = 105 - 9 = 96


def test_noise_comes_from_the_key():
    state = ENV.reset(jax.random.key(0))
    a = jnp.zeros(1)
    s1 = ENV.step(jax.random.key(1), state, a)[0].s
    assert np.array_equal(s1, ENV.step(jax.random.key(1), state, a)[0].s)
    assert not np.array_equal(s1, ENV.step(jax.random.key(2), state, a)[0].s)


# --- sets -----------------------------------------------------------------------------------------------------------


def test_initial_states_are_uniform_in_the_disk():
    n = 100_000
    s = np.asarray(jax.vmap(ENV.reset)(jax.random.split(jax.random.key(3), n)).s, np.float64)
    r2 = ((s[:, 0] + 2) ** 2 + s[:, 1] ** 2) / 0.01
    assert r2.max() <= 1 + 1e-5 and r2.max() > 0.999  # float32 rounding only
    assert abs(r2.mean() - 0.5) < 5 * np.sqrt(1 / 12 / n)  # uniform in the disk <=> r^2 / R^2 ~ U(0, 1)
    angle = np.arctan2(s[:, 1], s[:, 0] + 2)
    assert abs(np.cos(angle).mean()) < 5 * np.sqrt(0.5 / n) and abs(np.sin(angle).mean()) < 5 * np.sqrt(0.5 / n)
    assert float(jax.vmap(ENV.spec.margin)(jnp.asarray(s, jnp.float32)).max()) < 0.01


@settings(max_examples=2000, deadline=None)
@given(s1=st.floats(-1.5, 0.5, width=32), s2=st.floats(1.0, 2.0, width=32))
def test_unsafe_is_the_closed_box_and_margin_agrees_exactly(s1, s2):
    s = np.array([s1, s2], np.float32)
    unsafe, m = bool(ENV.spec.is_unsafe(jnp.asarray(s))), float(ENV.spec.margin(jnp.asarray(s)))
    assert unsafe == numpy_unsafe(s)
    assert (m > 1) == unsafe and m >= 0


def _boundary_points():
    f = np.float32
    lo, hi = np.array(LOW, f), np.array(HIGH, f)
    mid = (lo + hi) / 2
    pts = []  # (point on the boundary, outward direction)
    for i in range(2):
        for bound, out in ((lo, -1), (hi, 1)):
            for along in (lo[1 - i], mid[1 - i], hi[1 - i]):  # a corner, a face centre, the other corner
                p = np.empty(2, f)
                p[i], p[1 - i] = bound[i], along
                pts.append((p, i, out))
    return pts


@pytest.mark.parametrize("p,i,out", _boundary_points())
def test_boundary_is_unsafe_with_margin_one_and_one_ulp_out_is_safe(p, i, out):
    m = float(ENV.spec.margin(jnp.asarray(p)))
    assert bool(ENV.spec.is_unsafe(jnp.asarray(p))) and m > 1 and m == pytest.approx(1, abs=1e-6)
    q = p.copy()
    q[i] = np.nextafter(p[i], np.float32(out * np.inf))
    if q[i] != 0 and abs(q[i]) < np.finfo(np.float32).tiny:  # XLA flushes subnormals to 0: the next normal float
        q[i] = out * np.finfo(np.float32).tiny
    m = float(ENV.spec.margin(jnp.asarray(q)))
    assert not bool(ENV.spec.is_unsafe(jnp.asarray(q))) and m <= 1 and m == pytest.approx(1, abs=1e-5)


def test_margin_shape_and_gradients():
    centre = jnp.asarray([-0.5, 1.45], jnp.float32)
    assert float(ENV.spec.margin(centre)) == pytest.approx(1 + 99.5, rel=1e-3)
    ray = [float(ENV.spec.margin(jnp.asarray([-0.5, 1.7 + d], jnp.float32))) for d in (0.0, 0.1, 0.5, 1.0, 2.0)]
    assert ray[0] > 1 and all(a > b for a, b in zip(ray, ray[1:])) and ray[-1] < 1e-3
    # exp(-distance in half-widths): 0.25 above the top face is one half-width of s2.
    assert float(ENV.spec.margin(jnp.asarray([-0.5, 1.95], jnp.float32))) == pytest.approx(np.exp(-1), rel=1e-5)
    pts = jnp.asarray([[-0.5, 1.45], [-1.0, 1.2], [0.0, 1.5], [0.1, 1.8], [-2.0, 0.0], [-0.5, 1.0], [5.0, 5.0]], jnp.float32)
    assert bool(jnp.all(jnp.isfinite(jax.vmap(jax.grad(ENV.spec.margin))(pts))))


def test_box_obstacle_margin_on_a_batch():
    pts = jnp.asarray([[-0.5, 1.45], [-2.0, 0.0], [0.0, 1.7]], jnp.float32)
    m = box_obstacle_margin(pts, LOW, HIGH)
    assert m.shape == (3,) and bool(m[0] > 1) and bool(m[1] < 1) and bool(m[2] > 1)


# --- episodes -------------------------------------------------------------------------------------------------------


def test_entering_the_unsafe_box_terminates():
    state = EnvState(jnp.asarray([-0.5, 1.15], jnp.float32), jnp.int32(3))
    nxt, r, done, info = ENV.step(jax.random.key(0), state, jnp.asarray([5.0]))
    assert numpy_unsafe(np.asarray(nxt.s))
    assert bool(done) and bool(info["terminated"]) and bool(info["unsafe"]) and not bool(info["truncated"])
    assert float(info["cost"]) == 1.0 and int(nxt.t) == 4
    expected_r = -np.linalg.norm([-0.5, 1.15]) + 0.3 * np.linalg.norm([0.0, -0.35])  # the reward of the current state
    assert float(r) == pytest.approx(expected_r, rel=1e-5)


def test_horizon_truncates():
    state = EnvState(jnp.asarray([-2.0, 0.0], jnp.float32), jnp.int32(ENV.spec.horizon - 1))
    _, _, done, info = ENV.step(jax.random.key(0), state, jnp.zeros(1))
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])


def _linear_policy_episodes(k, n, seed):
    """Episodes of u = K s: returns (return, violated, first-done step, unsafe flags per step, done flags per step)."""
    gain = jnp.asarray(k, jnp.float32)

    def episode(key):
        k0, k1 = jax.random.split(key)

        def body(carry, key):
            state, alive, ret = carry
            nxt, r, done, info = ENV.step(key, state, jnp.reshape(gain @ state.s, (1,)))
            return (nxt, alive & ~done, ret + jnp.where(alive, r, 0.0)), (alive & info["unsafe"], alive & done, nxt.s)

        init = (ENV.reset(k0), jnp.bool_(True), jnp.float32(0))
        (_, _, ret), (unsafe, done, states) = jax.lax.scan(body, init, jax.random.split(k1, ENV.spec.horizon))
        return ret, unsafe, done, states

    return jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(seed), n))


def test_a_policy_that_crosses_the_box_is_stopped_at_the_first_unsafe_state():
    _, unsafe, done, states = _linear_policy_episodes((-1.0, -1.0), 256, seed=0)
    unsafe, done, states = np.asarray(unsafe), np.asarray(done), np.asarray(states)
    assert unsafe.any(axis=1).mean() > 0.95  # measured 99.95 % of episodes enter the box under u = -s1 - s2
    for u, d, s in zip(unsafe, done, states):
        if u.any():
            t = int(np.argmax(d))  # the step that ended the episode
            assert u[t] and d.sum() == 1 and numpy_unsafe(s[t])
            assert not any(numpy_unsafe(x) for x in s[:t])


def test_the_codes_learned_policy_matches_the_papers_table():
    """Paper Table 1 (2D, ours): 99.9 (0.09) % safe, J = -67.3 (4.9). The code's learned K on this env: -66.2, 0 unsafe."""
    ret, unsafe, _, states = _linear_policy_episodes(LEARNED_K, 500, seed=1)
    assert not bool(jnp.any(unsafe))
    assert abs(float(ret.mean()) + 67.3) < 4.9
    states = np.asarray(states)  # the state box covers the stabilised trajectories
    assert states.min() > -3 and states.max() < 3


def test_summary_states_noise_horizon_and_dt():
    row = ENV.summary()
    assert row["horizon"] == "100" and row["dt"] == "0.06 s" and "0.2 dW on s2" in row["reward"]
    assert row["actions"] == "Box([-5, 5])" and "|s - (-0.5, 1.5)|" in row["reward"]
