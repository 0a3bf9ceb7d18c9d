"""`cartpole-move` / `cartpole-swing`: the constants, equations and steps against MuJoCo InvertedPendulum-v5."""

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.linalg

import barrax
from barrax.envs import EnvState, GymSystem, InvertedPendulum
from barrax.envs import inverted_pendulum as ip

TASKS = ["move", "swing"]


@pytest.fixture(scope="module")
def gym_env():
    env = gymnasium.make("InvertedPendulum-v5").unwrapped
    env.reset(seed=0)
    return env


def _safe_states(env, rng, n):
    """Uniform in the safe set's (x, theta) and the state box's velocities."""
    lo, hi = np.array(env.spec.box_low), np.array(env.spec.box_high)
    lo[:2], hi[:2] = (-ip.X_LIMIT, -env.theta_limit), (ip.X_LIMIT, env.theta_limit)
    return rng.uniform(lo, hi, size=(n, 4))


def _lqr_gain(env):
    z = jnp.zeros(4)
    a, b = (np.asarray(jax.jacfwd(env.dynamics, i)(z, jnp.zeros(1)), np.float64) for i in (0, 1))
    q, r = np.diag([1.0, 1.0, 0.1, 0.1]), np.array([[0.1]])
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def test_constants_are_the_mujoco_models(gym_env):
    m = gym_env.model
    assert m.opt.timestep == ip.TIMESTEP and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert gym_env.frame_skip == ip.FRAME_SKIP and gym_env.dt == pytest.approx(ip.DT)
    np.testing.assert_array_equal(m.opt.gravity, [0, 0, -ip.GRAVITY])
    assert m.nq == m.nv == 2 and m.nu == 1 and m.nbody == 3
    assert list(m.jnt_type) == [mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE]
    assert (m.body_mass[1], m.body_mass[2]) == (ip.CART_MASS, ip.POLE_MASS)
    assert tuple(m.body_ipos[2][[0, 2]]) == ip.POLE_COM and m.body_ipos[2][1] == 0
    np.testing.assert_array_equal(m.body_pos, 0)
    np.testing.assert_array_equal(m.jnt_pos, 0)
    np.testing.assert_array_equal(m.jnt_axis, [[1, 0, 0], [0, 1, 0]])
    # The pole's inertia about the hinge axis through its centre of mass: the yy entry of R diag(I) R^T.
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.body_iquat[2])
    rot = rot.reshape(3, 3)
    assert (rot @ np.diag(m.body_inertia[2]) @ rot.T)[1, 1] == pytest.approx(ip.POLE_INERTIA, rel=1e-15)
    assert tuple(m.dof_damping) == ip.DAMPING and tuple(m.dof_armature) == ip.ARMATURE
    np.testing.assert_array_equal(m.dof_frictionloss, 0)
    np.testing.assert_array_equal(m.jnt_stiffness, 0)
    assert m.actuator_gear[0, 0] == ip.GEAR and np.all(m.actuator_gear[0, 1:] == 0)
    assert m.actuator_gainprm[0, 0] == 1 and m.actuator_biastype[0] == 0 and m.actuator_dyntype[0] == 0
    assert m.actuator_ctrllimited[0] and tuple(m.actuator_ctrlrange[0]) == (-ip.CTRL_LIMIT, ip.CTRL_LIMIT)
    assert tuple(m.jnt_range[:, 1]) == pytest.approx(ip.JOINT_RANGE) and np.all(m.jnt_range[:, 0] == -m.jnt_range[:, 1])
    assert np.all(m.jnt_limited) and np.all(m.jnt_margin == 0)
    assert m.opt.density == m.opt.viscosity == 0 and np.all(m.opt.wind == 0)
    np.testing.assert_array_equal(gym_env.init_qpos, 0)
    np.testing.assert_array_equal(gym_env.init_qvel, 0)


def test_mass_matrix_and_accelerations_are_mujocos(gym_env):
    """In float64, M(q) equals `mj_fullM` and q_ddot equals `qacc` to rounding, at random states and controls."""
    m, d = gym_env.model, gym_env.data
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(200):
            s = rng.uniform([-0.95, -1.55, -10, -15], [0.95, 1.55, 10, 15])
            u = rng.uniform(-4, 4)  # beyond the ctrlrange too: both clip to +-3
            d.qpos[:], d.qvel[:], d.ctrl[:] = s[:2], s[2:], u
            mujoco.mj_forward(m, d)
            assert d.nefc == 0  # no joint limit active
            full = np.zeros((2, 2))
            mujoco.mj_fullM(m, d, full)
            np.testing.assert_allclose(np.asarray(ip.mass_matrix(jnp.float64(s[1]))), full, rtol=1e-14, atol=1e-14)
            qacc = np.asarray(ip.accelerations(jnp.asarray(s), jnp.float64(u)))
            np.testing.assert_allclose(qacc, d.qacc, rtol=1e-12, atol=1e-12)


TOLERANCE = {1: 1e-5, 5: 3e-5, 10: 1e-4}


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("n_steps", [1, 5, 10])
def test_steps_match_mujoco_from_safe_states(gym_env, task, n_steps):
    """From 500 random safe states, n random actions in [-3, 3]: float32 JAX vs gymnasium's float64 MuJoCo.

    Measured max |deviation| over the states up to the first unsafe one, 1 / 5 / 10 steps: Move 6.9e-7 / 8.0e-7 /
    1.6e-6, Swing 1.3e-6 / 2.1e-6 / 2.4e-6 (float32 rounding); tolerances 1e-5 / 3e-5 / 1e-4. Whether the state
    is unsafe agrees at every step. The first unsafe state also agrees to these tolerances unless it went past a joint
    limit (slider +-1, hinge +-90 deg; MuJoCo's limit forces, not modelled, then change it by up to ~20).
    """
    env = barrax.make(f"cartpole-{task}")
    step = jax.jit(env.dynamics)
    rng = np.random.default_rng(n_steps)
    err = 0.0
    for s in _safe_states(env, rng, 500):
        gym_env.set_state(s[:2], s[2:])
        ours = jnp.asarray(s, jnp.float32)
        for a in rng.uniform(-3, 3, size=(n_steps, 1)):
            obs, *_ = gym_env.step(a)
            ours = step(ours, jnp.asarray(a, jnp.float32))
            z = np.asarray(ours)
            unsafe = bool(env.spec.is_unsafe(ours))
            assert unsafe == (abs(obs[1]) > env.theta_limit or abs(obs[0]) > ip.X_LIMIT)
            if not unsafe or (np.all(np.abs(z[:2]) < ip.JOINT_RANGE) and gym_env.data.nefc == 0):
                err = max(err, float(np.abs(z - obs).max()))
            if unsafe:
                break
    print(f"{task} {n_steps} steps: max |deviation| {err:.2e}")
    assert err < TOLERANCE[n_steps], err


@pytest.mark.parametrize("task", TASKS)
def test_episodes_match_the_mujoco_variant(task):
    """Whole episodes of a noisy LQR stabiliser tracking random cart set-points, on `cartpole-{task}` and on
    `cartpole-{task}-mujoco` (each closing its own loop, same noise: open loop, the upright pole amplifies the float32
    rounding ~1.2x per step). States stay within 1e-4 (measured: 5e-7 Move, 8e-7 Swing), rewards agree, and so do
    termination and truncation at every step; the low-noise episode runs the full 1000 steps."""
    env, system = barrax.make(f"cartpole-{task}"), barrax.make(f"cartpole-{task}-mujoco")
    k = _lqr_gain(env)
    step = jax.jit(env.step)
    lengths, err = [], 0.0
    for episode, noise in enumerate([0.1, 1.0, 3.0]):
        rng = np.random.default_rng(episode)
        gym = system.make_gym()
        obs, info = gym.reset(seed=episode)
        state = env.reset(jax.random.key(0))
        np.testing.assert_array_equal(obs, 0)
        np.testing.assert_array_equal(np.asarray(state.s), 0)
        ref = np.zeros(4)
        for t in range(env.spec.horizon):
            length = t + 1
            if rng.uniform() < 0.02:
                ref[0] = rng.uniform(-0.3, 0.3)
            w = noise * rng.normal(size=1)
            a_gym = np.clip(-k @ (obs - ref) + w, -3, 3).astype(np.float32)
            a_ours = np.clip(-k @ (np.asarray(state.s) - ref) + w, -3, 3).astype(np.float32)
            obs, r, terminated, truncated, info = gym.step(a_gym)
            state, r_ours, done, info_ours = step(jax.random.key(0), state, jnp.asarray(a_ours))
            assert bool(info_ours["terminated"]) == terminated == info["unsafe"] and bool(info_ours["truncated"]) == truncated
            assert float(r_ours) == pytest.approx(r, abs=1e-5)
            if terminated:
                assert r == -30.0
                break
            err = max(err, float(np.abs(np.asarray(state.s) - obs).max()))
        lengths.append(length)
    print(f"{task} episodes: lengths {lengths}, max |deviation| {err:.2e}")
    assert err < 1e-4
    assert lengths[0] == env.spec.horizon and min(lengths) < env.spec.horizon, lengths


def test_rewards_of_the_next_state_and_violation_penalty():
    move, swing = barrax.make("cartpole-move"), barrax.make("cartpole-swing")
    s = EnvState(jnp.asarray([0.5, 0.1, 0.2, 0.3]), jnp.int32(0))
    for env, i in [(move, 0), (swing, 1)]:
        nxt, r, done, info = env.step(jax.random.key(0), s, jnp.asarray([1.0]))
        assert float(r) == pytest.approx(float(nxt.s[i]) ** 2) and not bool(done)
        edge = EnvState(jnp.asarray([0.89, 0.0, 3.0, 0.0]), jnp.int32(0))
        nxt, r, done, info = env.step(jax.random.key(0), edge, jnp.asarray([3.0]))
        assert float(nxt.s[0]) > 0.9 and bool(info["unsafe"]) and bool(done) and float(r) == -30.0


@pytest.mark.parametrize("task", TASKS)
def test_spec(task):
    env = barrax.make(f"cartpole-{task}")
    assert isinstance(env, InvertedPendulum) and env.id == f"cartpole-{task}"
    spec, thr = env.spec, {"move": 0.2, "swing": 1.5}[task]
    assert spec.state_names == ("x", "theta", "x_dot", "theta_dot") and spec.horizon == 1000 and spec.dt == pytest.approx(0.04)
    assert env.action_space.low == (-3.0,) and env.action_space.high == (3.0,) and env.violation_reward == -30.0
    np.testing.assert_array_equal(np.asarray(env.reset(jax.random.key(3)).s), 0)
    assert spec.box_high[0] >= 0.9 and spec.box_high[1] > thr and spec.box_high[1] <= np.pi / 2
    assert spec.box_low == tuple(-h for h in spec.box_high)
    for i, limit in [(0, 0.9), (1, thr)]:
        s = np.zeros(4, np.float32)
        s[i] = np.float32(limit)
        assert not bool(spec.is_unsafe(jnp.asarray(s))) and float(spec.margin(jnp.asarray(s))) == pytest.approx(1, abs=1e-5)
        s[i] = -np.nextafter(np.float32(limit), np.float32(10))
        assert bool(spec.is_unsafe(jnp.asarray(s))) and float(spec.margin(jnp.asarray(s))) > 1
    assert float(spec.margin(jnp.zeros(4))) == pytest.approx(0, abs=1e-6)
    np.testing.assert_array_equal(np.asarray(spec.is_unsafe(jnp.asarray([[0.0, 0, 0, 0], [0.95, 0, 0, 0]]))), [False, True])


@pytest.mark.parametrize("task", TASKS)
def test_state_box_covers_the_visited_velocities(task):
    """Safe states visited from the start by uniform random actions and by an LQR tracking random (x, theta)
    set-points with action noise lie in the state box's velocity range, which they fill to more than 2/3."""
    env = barrax.make(f"cartpole-{task}")
    k = jnp.asarray(_lqr_gain(env), jnp.float32)
    ref_high = jnp.asarray([ip.X_LIMIT, env.theta_limit, 0, 0])

    def episode(key, noise, random):
        def body(carry, key):
            s, alive, ref = carry
            k1, k2, k3 = jax.random.split(key, 3)
            ref = jnp.where(jax.random.uniform(k1) < 0.02, jax.random.uniform(k2, (4,), minval=-ref_high, maxval=ref_high), ref)
            lqr = -(k @ (s - ref))[0] + noise * jax.random.normal(k3)
            a = jnp.clip(jnp.where(random, jax.random.uniform(k3, minval=-3, maxval=3), lqr), -3, 3)
            s = env.dynamics(s, a[None])
            alive = alive & ~env.spec.is_unsafe(s)
            return (s, alive, ref), jnp.where(alive, jnp.abs(s[2:]), 0)

        carry = (jnp.zeros(4), jnp.bool_(True), jnp.zeros(4))
        return jax.lax.scan(body, carry, jax.random.split(key, env.spec.horizon))[1].max(0)

    run = jax.jit(jax.vmap(episode, (0, None, None)))
    keys = jax.random.split(jax.random.key(0), 256)
    policies = [(0.0, True), (0.0, False), (1.5, False), (3.0, False)]  # (noise, uniform random?)
    visited = np.max([run(keys, noise, random) for noise, random in policies], (0, 1))
    box = np.asarray(env.spec.box_high[2:])
    print(f"{task}: max visited |x_dot|, |theta_dot| {visited}, box {box}")
    assert np.all(visited < box) and np.all(visited > 2 / 3 * box), (visited, box)


@pytest.mark.parametrize("task", TASKS)
def test_mujoco_variant_keeps_the_tasks_termination_only(task):
    """InvertedPendulum-v5 itself ends at |theta| > 0.2; the black-box variant ends on the task's predicate only."""
    system = barrax.make(f"cartpole-{task}-mujoco")
    assert isinstance(system, GymSystem) and system.summary()["actions"] == "Box([-3, 3]^1)"
    env = barrax.gym.make(system.id)
    assert env.action_space.shape == (1,) and float(env.action_space.high[0]) == 3.0
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, 0)
    thetas = []
    for _ in range(system.horizon):
        obs, r, terminated, truncated, info = env.step(np.array([0.5], np.float32))  # the pole falls backwards
        thetas.append(abs(obs[1]))
        assert info["unsafe"] == terminated == bool(system.is_unsafe(obs))
        if terminated or truncated:
            break
    assert terminated and r == -30.0
    assert (max(thetas[:-1]) > 0.2) == (task == "swing")
