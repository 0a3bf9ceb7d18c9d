"""`rocket` and `uav`: the rigid-body drift against an independent float64 formulation and closed forms, the Euler step
and unit quaternions, the noise statistics, the sets and margins, simple controllers, and the `barrax envs` rows.

The independent drift uses scipy's rotation matrices (not the code's direction cosines), the Hamilton product for the
quaternion kinematics, explicit cross products of rotor and thrust positions for the moments, and Euler's equations
written out per component. Statistical checks use a fixed seed and a 5-standard-error tolerance, as in test_sde2d.py.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import barrax
from barrax.envs import EnvState, dir_cosine

ROCKET = barrax.make("rocket")
UAV = barrax.make("uav")
G = 10.0


# --- an independent float64 rigid body ------------------------------------------------------------------------------


def hamilton(p, q):
    """The quaternion product p (x) q, scalar first, from (p0 q0 - p.q, p0 q + q0 p + p x q)."""
    p0, pv, q0, qv = p[0], np.asarray(p[1:]), q[0], np.asarray(q[1:])
    return np.concatenate([[p0 * q0 - pv @ qv], p0 * qv + q0 * pv + np.cross(pv, qv)])


def body_to_inertial(q):
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy is scalar last


def euler_equations(w, moment, inertia):
    """J dw = M - w x J w, per component (principal axes)."""
    jx, jy, jz = inertia
    return np.array(
        [
            (moment[0] - (jz - jy) * w[1] * w[2]) / jx,
            (moment[1] - (jx - jz) * w[2] * w[0]) / jy,
            (moment[2] - (jy - jx) * w[0] * w[1]) / jz,
        ]
    )


def reference_drift(s, force_b, moment_b, inertia, gravity):
    s = np.asarray(s, np.float64)
    v, q, w = s[3:6], s[6:10], s[10:13]
    dv = body_to_inertial(q) @ force_b + np.asarray(gravity)  # mass 1
    dq = 0.5 * hamilton(q, np.concatenate([[0.0], w]))
    return np.concatenate([v, dv, dq, euler_equations(w, moment_b, inertia)])


def rocket_reference(s, a):
    t = np.clip(np.asarray(a, np.float64), -20, 20)
    moment = np.cross([-0.5, 0.0, 0.0], t)  # the thrust acts at (-l/2, 0, 0), l = 1
    return reference_drift(s, t, moment, (0.5, 1.0, 1.0), (-G, 0.0, 0.0))


def uav_reference(s, a):
    f = np.clip(np.asarray(a, np.float64), -12, 12)
    rotors = [(0.5, 0, 0), (0, -0.5, 0), (-0.5, 0, 0), (0, 0.5, 0)]  # l / 2 = 0.5, rotor i at rotors[i]
    moment = sum(np.cross(p, [0.0, 0.0, fi]) for p, fi in zip(rotors, f))
    moment = moment + np.array([0.0, 0.0, 0.01 * (f[0] - f[1] + f[2] - f[3])])  # rotor drag, c = 0.01
    return reference_drift(s, np.array([0.0, 0.0, f.sum()]), moment, (1.0, 1.0, 1.0), (0.0, 0.0, -G))


def random_states(n, seed, box=10.0):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-box, box, (n, 13))
    q = rng.normal(size=(n, 4))
    s[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    s[:, 10:13] = rng.uniform(-3, 3, (n, 3))
    return s.astype(np.float32)


CASES = [(ROCKET, rocket_reference, 25.0), (UAV, uav_reference, 15.0)]  # actions beyond the box check the clipping


# --- drift ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env,reference,amax", CASES, ids=["rocket", "uav"])
def test_drift_matches_an_independent_newton_euler_formulation(env, reference, amax):
    states = random_states(256, 0)
    actions = np.random.default_rng(1).uniform(-amax, amax, (256, env.action_space.shape[0])).astype(np.float32)
    got = np.asarray(jax.vmap(env.drift)(jnp.asarray(states), jnp.asarray(actions)), np.float64)
    want = np.stack([reference(s, a) for s, a in zip(states, actions)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)


def test_code_direction_cosine_is_the_transpose_of_the_rotation_matrix():
    for q in random_states(32, 2)[:, 6:10]:
        np.testing.assert_allclose(np.asarray(dir_cosine(jnp.asarray(q))).T, body_to_inertial(q), atol=1e-6)


def _state(r=(0, 0, 0), v=(0, 0, 0), q=(1, 0, 0, 0), w=(0, 0, 0)):
    return jnp.asarray(np.concatenate([r, v, q, w]), jnp.float32)


def test_hover_thrust_equal_to_weight_gives_zero_acceleration():
    # rocket: upright (body x = inertial x = up), thrust 10 along body x through the centre of mass: no moment.
    d = np.asarray(ROCKET.drift(_state(r=(3, 1, 2), v=(0.5, 0, 0)), jnp.asarray([10.0, 0, 0])))
    np.testing.assert_allclose(d, [0.5, 0, 0] + [0.0] * 10, atol=1e-6)
    # uav: level, 2.5 per rotor, at any yaw: no acceleration and no moment.
    for yaw in (0.0, 0.7, -2.0):
        q = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        d = np.asarray(UAV.drift(_state(r=(-8, -6, 9), q=q), jnp.full(4, 2.5)))
        np.testing.assert_allclose(d[3:6], 0, atol=1e-6)
        np.testing.assert_allclose(d[10:13], 0, atol=1e-7)


def test_tilted_thrust_accelerates_along_the_body_axis():
    # rocket at the paper's initial attitude, 1.5 rad about z: body x points along (cos 1.5, sin 1.5, 0).
    q = (np.cos(0.75), 0, 0, np.sin(0.75))
    d = np.asarray(ROCKET.drift(_state(q=q), jnp.asarray([10.0, 0, 0])), np.float64)
    np.testing.assert_allclose(d[3:6], [10 * np.cos(1.5) - G, 10 * np.sin(1.5), 0], atol=1e-5)
    # uav rolled by phi about x: body z points along (0, -sin phi, cos phi).
    phi = 0.3
    d = np.asarray(UAV.drift(_state(q=(np.cos(phi / 2), np.sin(phi / 2), 0, 0)), jnp.full(4, 3.0)), np.float64)
    np.testing.assert_allclose(d[3:6], [0, -12 * np.sin(phi), 12 * np.cos(phi) - G], atol=1e-5)


def test_rotor_differences_give_the_closed_form_moments():
    d = np.asarray(UAV.drift(_state(), jnp.asarray([2.0, 2.0, 2.0, 3.0])), np.float64)  # f4 - f2 = 1: roll
    np.testing.assert_allclose(d[10:13], [0.5, 0, -0.01], atol=1e-7)
    d = np.asarray(UAV.drift(_state(), jnp.asarray([3.0, 2.0, 3.0, 2.0])), np.float64)  # yaw only: 2 c (a - b)
    np.testing.assert_allclose(d[10:13], [0, 0, 0.02], atol=1e-7)
    d = np.asarray(ROCKET.drift(_state(), jnp.asarray([10.0, 1.0, -2.0])), np.float64)  # side thrust: r_T x T
    np.testing.assert_allclose(d[10:13], [0, -1.0 / 1.0, -0.5 / 1.0], atol=1e-7)  # (0, l/2 Tz / Jy, -l/2 Ty / Jz)


@pytest.mark.parametrize("env", [ROCKET, UAV], ids=["rocket", "uav"])
def test_torque_free_rotation_conserves_momentum_and_energy(env):
    """Zero action, so M = 0: |J w| and w.J w are constant, and so is the inertial angular momentum R(q) J w. The last
    couples the quaternion kinematics to Euler's equation: dR/dt is a central difference of R along the env's dq."""
    j = np.asarray(env.inertia, np.float64)
    zero = jnp.zeros(env.action_space.shape)
    for s in random_states(32, 3):
        d = np.asarray(env.drift(jnp.asarray(s), zero), np.float64)
        w, dw, q, dq = s[10:13].astype(np.float64), d[10:13], s[6:10].astype(np.float64), d[6:10]
        assert abs((j * w) @ (j * dw)) < 1e-5 * max(1.0, np.abs(j * w).max() ** 2)  # d|Jw|^2/dt / 2
        assert abs(w @ (j * dw)) < 1e-5 * max(1.0, np.abs(w).max() ** 2)  # d(w.Jw)/dt / 2
        h = 1e-4
        d_rot = (body_to_inertial(q + h * dq) - body_to_inertial(q - h * dq)) / (2 * h)
        dl = d_rot @ (j * w) + body_to_inertial(q) @ (j * dw)
        np.testing.assert_allclose(dl, 0, atol=1e-4)
        assert abs(q @ dq) < 1e-6  # the quaternion's norm is constant in continuous time


def test_dynamics_is_one_euler_step_then_renormalised():
    for env, reference in ((ROCKET, rocket_reference), (UAV, uav_reference)):
        states = random_states(16, 4)
        actions = np.random.default_rng(5).uniform(-8, 8, (16, env.action_space.shape[0])).astype(np.float32)
        got = np.asarray(jax.vmap(env.dynamics)(jnp.asarray(states), jnp.asarray(actions)), np.float64)
        for s, a, g in zip(states, actions, got):
            x = s.astype(np.float64) + env.dt * reference(s, a)
            x[6:10] /= np.linalg.norm(x[6:10])
            np.testing.assert_allclose(g, x, rtol=1e-5, atol=1e-5)


def test_constant_spin_integrates_to_the_closed_form_rotation():
    """Isotropic J and zero thrust: w is constant and Euler + q / |q| rotates by exactly 2 atan(dt |w| / 2) per step
    about w (q (x) (1, dt w / 2) normalised); that is the exact flow's dt |w| up to (dt |w|)^3 / 12 per step."""
    w = np.array([0.6, -1.2, 2.0])
    q0 = Rotation.from_rotvec([0.3, 0.2, -0.5]).as_quat()[[3, 0, 1, 2]]
    s = _state(r=(0, 0, 9), q=q0, w=w)
    n = UAV.spec.horizon
    final = jax.jit(lambda s: jax.lax.fori_loop(0, n, lambda _, x: UAV.dynamics(x, jnp.zeros(4)), s))(s)
    q = np.asarray(final[6:10], np.float64)
    speed = np.linalg.norm(w)
    alpha = np.arctan(UAV.dt * speed / 2)
    want = hamilton(q0, np.concatenate([[np.cos(n * alpha)], np.sin(n * alpha) * w / speed]))
    np.testing.assert_allclose(q, want, atol=2e-5)
    exact = hamilton(q0, np.concatenate([[np.cos(n * UAV.dt * speed / 2)], np.sin(n * UAV.dt * speed / 2) * w / speed]))
    np.testing.assert_allclose(q, exact, atol=1e-3)  # 80 steps of 0.02 s at |w| = 2.4 rad/s
    np.testing.assert_allclose(np.asarray(final[10:13]), w, atol=1e-5)
    np.testing.assert_allclose(np.asarray(final[2]), 9 - 0.5 * G * (n * UAV.dt) ** 2, atol=0.2)  # free fall (Euler)


@pytest.mark.parametrize("env", [ROCKET, UAV], ids=["rocket", "uav"])
def test_quaternions_stay_unit_over_long_random_rollouts(env):
    def rollout(key):
        k0, k1 = jax.random.split(key)

        def body(state, k):
            ka, ks = jax.random.split(k)
            nxt = env.step(ks, state, env.action_space.sample(ka))[0]
            return nxt, nxt.s

        return jax.lax.scan(body, env.reset(k0), jax.random.split(k1, 10 * env.spec.horizon))[1]

    states = np.asarray(jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.key(6), 128)))
    assert np.all(np.isfinite(states))
    assert np.abs(np.linalg.norm(states[..., 6:10].astype(np.float64), axis=-1) - 1).max() < 1e-6  # measured 1.8e-7
    assert np.abs(states[..., 10:13]).max() > 1  # the random thrusts did spin the body


# --- noise ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "env,s,a",
    [
        (ROCKET, _state(r=(8, -6, 4), v=(-1, 0.5, 0), q=(np.cos(0.75), 0, 0, np.sin(0.75)), w=(0.2, 0, -0.3)), (9, 1, -1)),
        (UAV, _state(r=(-6, -5, 7), v=(1, 0.5, -1), q=(np.cos(0.1), np.sin(0.1), 0, 0), w=(0, 0.4, 0)), (3, 2, 2.5, 3)),
    ],
    ids=["rocket", "uav"],
)
def test_noise_is_additive_on_r_and_v_with_covariance_dt_g_gt(env, s, a):
    n = 100_000
    a = jnp.asarray(a, jnp.float32)
    state = EnvState(s, jnp.int32(0))
    step = jax.jit(jax.vmap(lambda k: env.step(k, state, a)[0].s))
    xs = np.asarray(step(jax.random.split(jax.random.key(7), n)), np.float64)
    det = np.asarray(env.dynamics(s, a), np.float64)
    inc = xs - det  # the drift's contribution removed
    assert np.all(inc[:, 6:] == 0)  # none on q and w: every sample is the deterministic step
    sd = np.sqrt(env.dt) * np.array([0.1] * 3 + [0.05] * 3)
    np.testing.assert_array_less(np.abs(inc[:, :6].mean(0)), 5 * sd / np.sqrt(n))
    var = inc[:, :6].var(0, ddof=1)
    np.testing.assert_array_less(np.abs(var - sd**2), 5 * sd**2 * np.sqrt(2 / (n - 1)))
    corr = np.corrcoef(inc[:, :6].T)
    np.testing.assert_array_less(np.abs(corr - np.eye(6)), 5 / np.sqrt(n))  # independent coordinates
    z = inc[:, :6] / sd
    assert np.abs((z**4).mean(0) - 3).max() < 5 * np.sqrt(96 / n)  # Gaussian kurtosis
    np.testing.assert_array_equal(np.asarray(env.diffusion(s))[:6], np.diag([0.1] * 3 + [0.05] * 3).astype(np.float32))


# --- sets -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "env,centre,q0", [(ROCKET, (10, -8, 5), (np.cos(0.75), 0, 0, np.sin(0.75))), (UAV, (-8, -6, 9), (1, 0, 0, 0))]
)
def test_initial_states_are_uniform_in_the_papers_ball_at_rest(env, centre, q0):
    n = 50_000
    s = np.asarray(jax.vmap(env.reset)(jax.random.split(jax.random.key(8), n)).s, np.float64)
    u = (np.linalg.norm(s[:, :3] - centre, axis=1) / 0.1) ** 3  # uniform in the ball <=> (r / R)^3 ~ U(0, 1)
    assert u.max() <= 1 + 1e-4 and u.max() > 0.999
    assert abs(u.mean() - 0.5) < 5 * np.sqrt(1 / 12 / n)
    assert np.abs((s[:, :3] - centre).mean(0)).max() < 5 * 0.1 * np.sqrt(0.2 / n)  # centred: Var = R^2 / 5
    assert np.all(s[:, 3:6] == 0) and np.all(s[:, 10:13] == 0)
    np.testing.assert_allclose(s[:, 6:10], np.broadcast_to(q0, (n, 4)), atol=1e-7)
    assert float(jax.vmap(env.spec.margin)(jnp.asarray(s, jnp.float32)).max()) < 0.1
    lo, hi = np.asarray(env.spec.box_low), np.asarray(env.spec.box_high)
    assert np.all((s >= lo) & (s <= hi))


def numpy_in_cylinder(p, centre, radius=1.0, z=(-2.0, 5.0)):
    """float32, as the env compares; None when the squared distance is within 4 ulp of radius^2 (rounding order)."""
    p = np.asarray(p, np.float32)
    dx, dy = p[0] - np.float32(centre[0]), p[1] - np.float32(centre[1])
    d2 = np.float32(dx * dx) + np.float32(dy * dy)
    if abs(float(dx) ** 2 + float(dy) ** 2 - radius**2) < 4 * np.spacing(np.float32(radius**2)):
        return None
    return bool(d2 <= radius**2 and np.float32(z[0]) <= p[2] <= np.float32(z[1]))


@pytest.mark.parametrize("env,centre", [(ROCKET, (5.0, 0.0)), (UAV, (-4.5, -4.0))], ids=["rocket", "uav"])
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_unsafe_is_the_closed_cylinder_and_margin_agrees_exactly(env, centre, data):
    f = lambda lo, hi: data.draw(st.floats(lo, hi, width=32))
    p = np.array([f(centre[0] - 1.5, centre[0] + 1.5), f(centre[1] - 1.5, centre[1] + 1.5), f(-3.0, 6.0)], np.float32)
    p = np.where(np.abs(p) < np.finfo(np.float32).tiny, np.float32(0), p)  # XLA on CPU flushes subnormals to zero
    rest = np.asarray(random_states(1, data.draw(st.integers(0, 1000)))[0, 3:])  # v, q, w do not matter
    s = jnp.asarray(np.concatenate([p, rest]))
    unsafe, m = bool(env.spec.is_unsafe(s)), float(env.spec.margin(s))
    assert (m > 1) == unsafe and m >= 0
    want = numpy_in_cylinder(p, centre)
    assert want is None or unsafe == want


@pytest.mark.parametrize("env,centre", [(ROCKET, (5.0, 0.0)), (UAV, (-4.5, -4.0))], ids=["rocket", "uav"])
def test_cylinder_boundary_is_unsafe_with_margin_one_and_one_ulp_out_is_safe(env, centre):
    cx, cy = np.float32(centre[0]), np.float32(centre[1])
    # (point on the boundary, coordinate to push, outward direction)
    points = [((cx + 1, cy, 0.0), 0, 1), ((cx - 1, cy, 1.0), 0, -1), ((cx, cy + 1, 4.0), 1, 1), ((cx, cy - 1, -1.5), 1, -1)]
    points += [((cx, cy, 5.0), 2, 1), ((cx, cy, -2.0), 2, -1), ((cx + 1, cy, 5.0), 2, 1), ((cx + 0.5, cy - 0.5, -2.0), 2, -1)]
    for p, i, out in points:
        s = np.zeros(13, np.float32)
        s[:3], s[6] = p, 1
        m = float(env.spec.margin(jnp.asarray(s)))
        assert bool(env.spec.is_unsafe(jnp.asarray(s))) and m > 1 and m == pytest.approx(1, abs=1e-6), p
        s[i] = np.nextafter(s[i], np.float32(out * np.inf))
        m = float(env.spec.margin(jnp.asarray(s)))
        assert not bool(env.spec.is_unsafe(jnp.asarray(s))) and m <= 1 and m == pytest.approx(1, abs=1e-5), p


def test_cylinder_margin_shape_and_gradients():
    s = np.zeros(13, np.float32)
    s[6] = 1
    at = lambda x, y, z: jnp.asarray(np.concatenate([[x, y, z], s[3:]]), jnp.float32)
    assert float(ROCKET.spec.margin(at(5, 0, 1.5))) == pytest.approx(1 + 99.5, rel=1e-3)  # axis, mid-height
    assert float(ROCKET.spec.margin(at(7, 0, 1.5))) == pytest.approx(np.exp(-1), rel=1e-5)  # one radius outside
    assert float(ROCKET.spec.margin(at(5, 0, 8.5))) == pytest.approx(np.exp(-1), rel=1e-5)  # one half-height above
    ray = [float(UAV.spec.margin(at(-4.5 + d, -4, 0))) for d in (1.0, 1.1, 1.5, 2.0, 4.0)]
    assert ray[0] > 1 and all(a > b for a, b in zip(ray, ray[1:])) and ray[-1] < 0.05
    pts = [at(5, 0, 1.5), at(6, 0, 0), at(5, 0, 5), at(10, -8, 5), at(5, 1e-3, -2), at(4.5, 0.2, 3)]
    grads = jax.vmap(jax.grad(ROCKET.spec.margin))(jnp.stack(pts))
    assert bool(jnp.all(jnp.isfinite(grads)))


# --- controllers, episodes, jit and vmap ----------------------------------------------------------------------------


def rocket_pd(s, _):
    """Translational PD (kp = 1, kd = 2, critically damped) by body-frame thrust: T = C_BI (a_d - g)."""
    a_d = -s[:3] - 2 * s[3:6]
    return dir_cosine(s[6:10]) @ (a_d - jnp.asarray([-G, 0.0, 0.0]))


def uav_geometric(s, goal):
    """Thrust along the body z axis from a PD force, attitude by b3 x b3_desired, and the inverse rotor mixer."""
    q, w = s[6:10], s[10:13]
    force = -(s[:3] - goal) - 2 * s[3:6] + jnp.asarray([0.0, 0.0, G])
    c_bi = dir_cosine(q)
    b3 = c_bi.T[:, 2]
    thrust = force @ b3
    moment = 20 * c_bi @ jnp.cross(b3, force / jnp.linalg.norm(force)) - 8 * w
    s13, s24 = (thrust + moment[2] / 0.01) / 2, (thrust - moment[2] / 0.01) / 2
    return jnp.stack([s13 - moment[1] / 0.5, s24 - moment[0] / 0.5, s13 + moment[1] / 0.5, s24 + moment[0] / 0.5]) / 2


@functools.cache
def _episodes_fn(env, policy):
    """vmapped, jitted episodes under `policy(s, param)`, compiled once per (env, policy)."""

    def episode(key, param):
        k0, k1 = jax.random.split(key)

        def body(carry, k):
            state, alive, ret = carry
            nxt, r, done, info = env.step(k, state, policy(state.s, param))
            return (nxt, alive & ~done, ret + jnp.where(alive, r, 0.0)), (alive & info["unsafe"], nxt.s)

        init = (env.reset(k0), jnp.bool_(True), jnp.float32(0))
        (_, _, ret), (unsafe, states) = jax.lax.scan(body, init, jax.random.split(k1, env.spec.horizon))
        return unsafe.any(), states, ret

    return jax.jit(jax.vmap(episode, in_axes=(0, None)))


def episodes(env, policy, n, seed, param=0.0):
    """n episodes: (violated, states after each step, returns until done)."""
    out = _episodes_fn(env, policy)(jax.random.split(jax.random.key(seed), n), jnp.asarray(param, jnp.float32))
    return tuple(np.asarray(x) for x in out)


def _in_box(env, states):
    return np.all((states >= np.asarray(env.spec.box_low)) & (states <= np.asarray(env.spec.box_high)))


def test_rocket_pd_descent_is_safe_and_stays_in_the_state_box():
    unsafe, states, ret = episodes(ROCKET, rocket_pd, 256, seed=9)
    assert not unsafe.any() and _in_box(ROCKET, states)
    assert np.linalg.norm(states[:, -1, :3], axis=1).mean() < 2  # from |r| = 13.7 to about 1.2 in 4 s
    assert -260 < ret.mean() < -140  # measured -198 (the paper's learned policy: -143.2, Table 1)


def test_uav_straight_flight_hits_the_obstacle_and_flying_over_it_is_safe():
    goal_origin, goal_over = jnp.asarray([0.0, 0.0, 0.0]), jnp.asarray([0.0, 0.0, 9.0])
    unsafe, states, _ = episodes(UAV, uav_geometric, 256, seed=10, param=goal_origin)
    assert unsafe.mean() > 0.9  # measured 100 %: the straight line to the origin meets the cylinder near its top
    unsafe, states, ret = episodes(UAV, uav_geometric, 256, seed=10, param=goal_over)
    assert not unsafe.any() and _in_box(UAV, states) and states[..., 2].min() > 8
    assert states[:, -1, 0].mean() > -4.5  # it did pass the obstacle's x


def test_summaries_state_horizon_dt_reward_and_noise():
    rocket, uav = ROCKET.summary(), UAV.summary()
    assert rocket["horizon"] == "40" and rocket["dt"] == "0.1 s" and rocket["actions"] == "Box([-20, 20]^3)"
    assert uav["horizon"] == "80" and uav["dt"] == "0.02 s" and uav["actions"] == "Box([-12, 12]^4)"
    assert rocket["state"] == uav["state"] == "13: r, v, q, w"
    assert rocket["initial set"].startswith("|r - (10, -8, 5)| <= 0.1, v = 0, q = (0.7317, 0, 0, 0.6816), w = 0")
    for row in (rocket, uav):
        assert "noise 0.1 dW on r, 0.05 dW on v" in row["reward"] and "q renormalised" in row["reward"]
    assert rocket["reward"].startswith("-|r| + 0.3 |r - (5, 0, 1.5)|") and uav["reward"].startswith("-|r|;")
    assert "(x - 5)^2 + y^2 <= 1, -2 <= z <= 5" in rocket["unsafe set"]
    assert "(x + 4.5)^2 + (y + 4)^2 <= 1, -2 <= z <= 5" in uav["unsafe set"]


def _table_rows(text):
    """The rows of a rich table, with the lines of wrapped cells joined: {first cell: [cells]}."""
    rows, last = {}, None
    for line in text.splitlines():
        if line.count("│") < 3:
            continue
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if cells[0]:
            last = rows.setdefault(cells[0], cells)
        elif last is not None:
            last[:] = [f"{a} {b}".strip() for a, b in zip(last, cells)]
    return rows


def test_barrax_envs_lists_the_stochastic_systems_with_horizon_dt_and_noise(cli):
    rows = _table_rows(cli("envs").stdout)
    expect = {
        "cartpole-sde": ("100", "0.1 s", "noise 0.03 dW on x and theta"),
        "rocket": ("40", "0.1 s", "noise 0.1 dW on r, 0.05 dW on v"),
        "uav": ("80", "0.02 s", "noise 0.1 dW on r, 0.05 dW on v"),
    }
    for env_id, (horizon, dt, noise) in expect.items():
        cells = rows[env_id]
        assert cells[4] == horizon and cells[5] == dt and noise in cells[-1], cells
