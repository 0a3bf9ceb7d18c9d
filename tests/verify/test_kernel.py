"""Ground-truth viability kernels (hj-reachability): analytic facts on the pendulum, the rollout cross-check, the
disk cache, `compare` and the figure. The 4-D default grids take minutes: set BARRAX_SLOW_KERNELS=1 to run them."""

import dataclasses
import math
import os
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.envs import Pendulum
from barrax.verify import kernel as K

pytestmark = pytest.mark.xdist_group("test_kernel")  # one worker: the module fixtures are computed once

SHAPE = (41, 41)  # coarse: a few seconds to solve
SLOW = pytest.mark.skipif(not os.environ.get("BARRAX_SLOW_KERNELS"), reason="minutes per kernel: set BARRAX_SLOW_KERNELS=1")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("kernels")


@pytest.fixture(scope="module")
def env():
    return barrax.make("pendulum-upright")


@pytest.fixture(scope="module")
def kernel(env, cache_dir):
    return K.viability_kernel(env, SHAPE, cache_dir=cache_dir)


def test_solve_converges_and_records_what_it_did(kernel):
    assert kernel.env_id == "pendulum-upright" and kernel.shape == SHAPE and kernel.values.dtype == np.float32
    assert kernel.converged and 1.0 < kernel.converged_time < 10.0
    assert kernel.history[-1][1] < kernel.settings["tol"] and kernel.wall_time > 0
    assert kernel.settings["num_actions"] == K.DEFAULT_SETTINGS["pendulum-upright"].num_actions
    np.testing.assert_allclose(kernel.axes[0][[0, -1]], [-math.pi / 2, math.pi / 2], rtol=1e-6)
    np.testing.assert_allclose(kernel.axes[1][[0, -1]], [-8, 8])
    # the speed is clipped at +-8, so no action leaves through those faces; only the theta faces (unsafe anyway) count
    assert kernel.exit_faces == ((0, -1), (0, 1))
    assert np.all(kernel.values >= -1 - 1e-6) and np.all(kernel.values <= 1 + 1e-6)


def test_pendulum_analytic_facts(kernel):
    # the torque (|u| <= 2, 3u <= 6 rad/s^2) holds the pendulum against gravity (15 sin theta) for |theta| <= asin(0.4)
    hold = np.stack([np.linspace(-0.3, 0.3, 13), np.zeros(13)], -1)
    assert bool(jnp.all(kernel.inside(hold)))
    assert bool(kernel.inside(jnp.zeros(2))) and bool(kernel.inside(jnp.asarray([0.3, -0.9])))  # upright; CRABS' start
    # beyond asin(0.4) ~ 0.41, at rest or moving outward, the pendulum falls whatever the torque
    for sign in (1, -1):
        th, om = np.meshgrid(np.linspace(0.5, 1.5, 11), np.linspace(0, 8, 9))
        states = sign * np.stack([th.ravel(), om.ravel()], -1)
        assert not bool(jnp.any(kernel.inside(states)))
    assert not bool(jnp.any(kernel.inside(jnp.asarray([[1.45, 6.0], [-1.45, -6.0], [1.4, 3.0]]))))
    # the task is symmetric: V(theta, omega) = V(-theta, -omega)
    assert np.max(np.abs(kernel.values - kernel.values[::-1, ::-1])) < 1e-3
    assert 0.15 < kernel.volume_fraction < 0.25  # measured 0.205 at 41 x 41, 0.209 at 201 x 201


def test_kernel_is_inside_the_safe_set_and_below_the_target(kernel, env):
    states = kernel.states()
    unsafe = np.asarray(jax.vmap(env.spec.is_unsafe)(jnp.asarray(states)))
    assert not np.any((kernel.values.ravel() > 0) & unsafe)
    target = np.asarray(K.target(env, kernel.grid))
    assert np.all(kernel.values <= target + 1e-6)  # V = min over time of l <= l


def test_inside_and_value_outside_the_box(kernel):
    s = jnp.asarray([[0.0, 9.0], [2.0, 0.0], [0.0, 0.0]])
    assert kernel.inside(s).tolist() == [False, False, True]
    v = kernel.value(s)
    assert bool(jnp.isnan(v[0])) and bool(jnp.isnan(v[1])) and float(v[2]) > 0.5
    assert kernel.value(jnp.zeros((3, 5, 2))).shape == (3, 5)
    with pytest.raises(BarraxError, match="coordinates"):
        kernel.value(jnp.zeros((4, 3)))


def test_grid_values_interpolate_to_themselves(kernel):
    v = np.asarray(kernel.value(kernel.states()))
    np.testing.assert_allclose(v, kernel.values.ravel(), atol=1e-5)


def test_schemes_and_stopping_rules_agree_on_the_pendulum(kernel, env):
    lf = K.solve_kernel(env, SHAPE, K.KernelSettings(scheme="lax_friedrichs", num_actions=5))
    assert np.mean((lf.values > 0) == (kernel.values > 0)) > 0.98
    early = K.solve_kernel(env, SHAPE, K.KernelSettings(stop="kernel", num_actions=5))
    assert early.converged and early.converged_time <= kernel.converged_time
    assert np.mean((early.values > 0) == (kernel.values > 0)) > 0.995
    assert kernel.kernel_stable_time <= kernel.converged_time


def test_discrete_scheme_agrees_and_is_exact_on_the_rollouts(kernel, env):
    """Dynamic programming on the discrete-time map: the same kernel as the PDE, and no kernel state is lost."""
    dp = K.solve_kernel(env, SHAPE, K.KernelSettings(scheme="discrete", num_actions=5, stop="kernel", stable_time=1.0))
    assert dp.converged and dp.settings["scheme"] == "discrete"
    assert np.mean((dp.values > 0) == (kernel.values > 0)) > 0.97
    assert np.all(dp.values <= np.asarray(K.target(env, dp.grid)) + 1e-6)  # V = min over the future of l
    r = K.cross_check(env, dp, jax.random.key(1), n=300, margin=0.05, num_random=8)
    # measured on 201 x 201 (n = 1000): 0 inside states lost, 0 outside states kept safe
    assert r["inside"]["failures"] <= 3 and r["outside"]["fraction"] <= 0.03, (r["inside"], r["outside"])


def test_cross_check_disagreement_is_small(kernel, env):
    r = K.cross_check(env, kernel, jax.random.key(0), n=300, margin=0.05, num_random=8, policies={"lqr": K.lqr_policy(env)})
    assert r["inside"]["n"] == 300 and r["outside"]["n"] == 300
    # measured on 41 x 41 (n = 500): 0.2 % of inside states fail, no outside state is kept safe; the reversed field
    # of test_cross_check_catches_a_sign_error gives ~80 % failures
    assert r["inside"]["fraction"] <= 0.03, r["inside"]
    assert r["outside"]["fraction"] <= 0.03, r["outside"]
    assert set(r["outside"]["kept_safe_by"]) == {"v_greedy", "margin_greedy", "lqr", "constant", "bang_bang", "random"}
    assert 0.15 < r["inside"]["box_fraction"] < 0.25 and 0.7 < r["outside"]["box_fraction"] < 0.8
    for ex in r["inside"]["examples"]:
        assert ex["value"] > 0.05 and 0 <= ex["v_greedy_unsafe_at_step"] < env.spec.horizon


def test_lqr_policy_balances_the_pendulum(env):
    policy = K.lqr_policy(env)
    s = jnp.asarray([0.3, 0.0])
    for _ in range(100):
        s = env.dynamics(s, policy(s))
    assert float(jnp.abs(s).max()) < 1e-2
    a = policy(jnp.asarray([-1.0, -8.0]))
    assert a.shape == (1,) and float(a[0]) == 2.0  # clipped to the torque box
    with pytest.raises(BarraxError, match="Box"):
        K.lqr_policy(barrax.make("cartpole-balance"))


@dataclass(frozen=True)
class ReversedPendulum(Pendulum):
    """The pendulum with its continuous-time field reversed: a sign error in the dynamics, for the cross-check."""

    def dynamics(self, s, a):
        return 2 * s - super().dynamics(s, a)


def test_cross_check_catches_a_sign_error(env):
    wrong = ReversedPendulum(**{f.name: getattr(env, f.name) for f in dataclasses.fields(env)})
    bad = K.solve_kernel(wrong, (31, 31), K.KernelSettings(num_actions=5))
    r = K.cross_check(env, bad, jax.random.key(0), n=200, margin=0.05, num_random=4)
    assert r["inside"]["fraction"] > 0.5


def test_cache_round_trip(env, cache_dir, kernel):
    t = time.perf_counter()
    again = K.viability_kernel(env, SHAPE, cache_dir=cache_dir)
    assert time.perf_counter() - t < 2.0
    assert again.loaded_from is not None and kernel.loaded_from is None
    np.testing.assert_array_equal(again.values, kernel.values)
    assert again.converged_time == kernel.converged_time and again.exit_faces == kernel.exit_faces
    assert again.settings == kernel.settings and again.history == kernel.history
    for a, b in zip(again.axes, kernel.axes):
        np.testing.assert_array_equal(a, b)
    files = list(cache_dir.glob("pendulum-upright_41x41_*.npz"))
    assert len(files) == 1 and not list(cache_dir.glob(".*tmp"))
    # other settings are another file
    other = K.cache_key(env, SHAPE, K.KernelSettings(tol=1e-4), env.spec.box_low, env.spec.box_high)
    assert other != files[0].stem and other.startswith("pendulum-upright_41x41_")


def test_default_cache_dir_follows_barrax_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("BARRAX_CACHE", str(tmp_path))
    assert K.default_cache_dir() == tmp_path / "kernels"
    monkeypatch.delenv("BARRAX_CACHE")
    assert K.default_cache_dir() == K.Path.home() / ".cache" / "barrax" / "kernels"


def test_corrupt_cache_is_a_clear_error_and_recompute_fixes_it(env, tmp_path):
    shape = (21, 21)
    settings = K.KernelSettings(max_time=0.5, num_actions=5)
    first = K.viability_kernel(env, shape, cache_dir=tmp_path, settings=settings)
    (path,) = tmp_path.glob("*.npz")
    data = path.read_bytes()
    for damage in (b"not an npz file", data[: len(data) // 2], b""):
        path.write_bytes(damage)
        with pytest.raises(BarraxError, match="corrupt") as e:
            K.viability_kernel(env, shape, cache_dir=tmp_path, settings=settings)
        assert str(path) in str(e.value) and "recompute=True" in str(e.value)
    fixed = K.viability_kernel(env, shape, cache_dir=tmp_path, settings=settings, recompute=True)
    np.testing.assert_allclose(fixed.values, first.values)
    assert K.viability_kernel(env, shape, cache_dir=tmp_path, settings=settings).loaded_from == str(path)


def test_compare_scores_certificates(kernel):
    own = K.compare(kernel, kernel.value)
    assert own["soundness"] == 1.0 and own["coverage"] == 1.0 and own["n_false_safe"] == 0
    assert own["n_certified"] == own["n_kernel"] == int(np.sum(kernel.values > 0))

    everything = K.compare(kernel, lambda s: jnp.ones(s.shape[0]))
    assert everything["soundness"] == pytest.approx(kernel.volume_fraction)
    assert everything["coverage"] == 1.0 and everything["n_certified"] == everything["n_grid"] == 41 * 41
    fs = everything["false_safe"]
    assert len(fs) == 20 and all(f["value"] <= 0 for f in fs)
    assert [f["value"] for f in fs] == sorted(f["value"] for f in fs) and fs[0]["value"] == pytest.approx(-1.0)

    nothing = K.compare(kernel, lambda s: jnp.zeros(s.shape[0], bool))  # a bool mask
    assert nothing["soundness"] == 1.0 and nothing["coverage"] == 0.0 and nothing["n_certified"] == 0

    small = K.compare(kernel, lambda s: 0.1 - jnp.linalg.norm(s / jnp.asarray([1.5, 8.0]), axis=-1), batch=100)
    assert small["soundness"] == 1.0 and 0 < small["coverage"] < 1

    with pytest.raises(BarraxError, match="shape"):
        K.compare(kernel, lambda s: jnp.ones((s.shape[0], 2)))


def test_kernel_figure_2d(kernel, env, tmp_path):
    traj = np.stack([np.linspace(0.3, 0.0, 50), np.linspace(-0.9, 0.0, 50)], -1)
    out = K.kernel_figure(kernel, env, tmp_path / "k.png", certificate=kernel.value, trajectories=traj)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_4d_smoke_on_a_tiny_grid(tmp_path):
    """The 4-D path (cartpole, discrete actions, every face an exit face) on 9^4 nodes, a short horizon."""
    env = barrax.make("cartpole-balance")
    k = K.viability_kernel(env, (9, 9, 9, 9), cache_dir=tmp_path, settings=K.KernelSettings(max_time=0.5, chunk=0.25))
    assert k.shape == (9,) * 4 and len(k.exit_faces) == 8 and k.converged_time == 0.5
    assert not bool(k.inside(jnp.asarray([0.0, 0.0, 0.3, 0.0])))  # unsafe: |theta| > 12 deg
    assert K.compare(k, lambda s: jnp.ones(s.shape[0]))["n_grid"] == 9**4
    assert K.kernel_figure(k, env, tmp_path / "k4.png", certificate=lambda s: 0.1 - jnp.abs(s[:, 2])).exists()


def test_bad_input():
    with pytest.raises(BarraxError, match="JAX env"):
        K.viability_kernel("hopper")
    with pytest.raises(BarraxError, match="accuracy"):
        K.KernelSettings(accuracy="best")
    with pytest.raises(BarraxError, match="scheme"):
        K.KernelSettings(scheme="godunov")
    with pytest.raises(BarraxError, match="grid shape"):
        K.solve_kernel(barrax.make("pendulum-upright"), (11,))
    with pytest.raises(BarraxError, match="drift"):
        K.vector_field(barrax.make("pendulum-upright"), "drift")


# ---------------------------------------------------------------------------------------------------- slow: 4-D


@pytest.mark.slow
@SLOW
@pytest.mark.parametrize("env_id", ["cartpole-balance", "cartpole-move", "cartpole-swing"])
def test_default_4d_kernels_cross_check(env_id, tmp_path):
    """The default grids, through the user's cache ($BARRAX_CACHE): minutes each the first time."""
    env = barrax.make(env_id)
    k = K.viability_kernel(env)
    assert k.shape == K.DEFAULT_SHAPES[env_id] and 0.02 < k.volume_fraction < 0.5
    policies = None if env_id == "cartpole-balance" else {"lqr": K.lqr_policy(env, q=[1.0, 10.0, 0.1, 0.1])}
    r = K.cross_check(env, k, jax.random.key(0), n=1000, margin=0.2, policies=policies)
    # measured (margin 0.2): balance 31^4 0 % / 3.6 %; swing 21^4 (T = 30 s) 0.5 % / 0.1 %; move 31^4 (discrete
    # scheme, margin 0.05) 0 % / 3 %
    inside_bound = {"cartpole-balance": 0.05, "cartpole-swing": 0.1, "cartpole-move": 0.05}[env_id]
    assert r["inside"]["fraction"] <= inside_bound and r["outside"]["fraction"] <= 0.1
    assert K.kernel_figure(k, env, tmp_path / f"kernel-{env_id}.png").exists()
