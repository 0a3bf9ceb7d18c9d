"""The probabilistic ensemble learns known dynamics and noise, disagrees off the data, compiles once, rejects bad input."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.data import replay
from barrax.envs import make_jax
from barrax.models import PRESETS, EnsembleConfig, fit, init, init_optimizer
from barrax.models import ensemble as ensemble_module

pytestmark = pytest.mark.xdist_group("test_ensemble")  # one worker: the module fixtures are computed once

CFG = EnsembleConfig(hidden=(32, 32), gate_hidden=(16,), steps=1000)
TINY = EnsembleConfig(members=3, hidden=(8,), gate_hidden=(8,), batch_size=16, steps=5)

# A stable linear system s' = A s + B a + noise, noise ~ N(0, diag(NOISE^2)), on s in [-1, 1]^3, a in [-1, 1]^2.
A = np.array([[0.9, 0.1, 0.0], [-0.1, 0.95, 0.05], [0.0, 0.2, 0.8]], np.float32)
B = np.array([[0.1, 0.0], [0.0, 0.2], [0.1, -0.1]], np.float32)
NOISE = np.array([0.02, 0.05, 0.1], np.float32)

# One compiled program per ensemble structure and batch shape (eager vmaps compile op by op, which is slower).
predict_batch = eqx.filter_jit(lambda ens, s, a: jax.vmap(ens.predict)(s, a))
sample_many = eqx.filter_jit(lambda ens, keys, s, a: jax.vmap(ens.sample, in_axes=(0, None, None))(keys, s, a))
jitted = eqx.filter_jit(lambda method, *args: method(*args))


def linear_data(seed: int, n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)  # numpy: eager jax.random would compile per shape
    s = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
    a = rng.uniform(-1.0, 1.0, (n, 2)).astype(np.float32)
    return {"obs": s, "action": a, "next_obs": s @ A.T + a @ B.T + NOISE * rng.standard_normal((n, 3), np.float32)}


@pytest.fixture(scope="module")
def linear():
    data = linear_data(0, 2048)
    ens = init(jax.random.key(1), 3, 2, CFG)
    ens, _, metrics = fit(ens, init_optimizer(ens, CFG), data, 2048, jax.random.key(2), CFG)
    return ens, data, metrics


def test_linear_system_mean_and_noise_std(linear):
    ens, data, metrics = linear
    test = linear_data(3, 500)
    mean, std = map(np.asarray, predict_batch(ens, test["obs"], test["action"]))
    true_mean = test["obs"] @ A.T + test["action"] @ B.T
    rmse = np.sqrt(np.mean((mean - true_mean[:, None]) ** 2, axis=(0, 1)))
    # Means: far below the data scale (~0.5 per dimension) and below the noise itself (2048 samples average it out).
    assert np.all(rmse < NOISE / 2), rmse
    # Std: 2048 samples pin a std down to ~2%, and three seeds landed within 3% of the truth. 10% leaves room for
    # the finite budget and the heteroscedastic head varying over inputs; ignoring the noise, or keeping the
    # initial upper bound (e^0.5 ~ 1.6 target stds), would be far outside it.
    np.testing.assert_allclose(np.mean(std, axis=(0, 1)), NOISE, rtol=0.1)
    assert float(metrics["mse"]) < 2 * float(np.mean(NOISE**2))


def test_pendulum_dynamics():
    env = make_jax("pendulum-upright")
    rng = np.random.default_rng(4)
    n, n_test = 2048, 300
    s = rng.uniform([-1.2, -4.0], [1.2, 4.0], (n + n_test, 2)).astype(np.float32)
    a = rng.uniform(-2.0, 2.0, (n + n_test, 1)).astype(np.float32)
    s_next = np.asarray(jax.jit(jax.vmap(env.dynamics))(s, a))
    data = {"obs": s[:n], "action": a[:n], "next_obs": s_next[:n]}
    ens = init(jax.random.key(5), 2, 1, CFG)
    ens, _, _ = fit(ens, init_optimizer(ens, CFG), data, n, jax.random.key(6), CFG)
    test_s, test_a, test_next = s[n:], a[n:], s_next[n:]  # held out, from the same box
    mean, std = map(np.asarray, predict_batch(ens, test_s, test_a))
    rmse = np.sqrt(np.mean((mean - test_next[:, None]) ** 2, axis=(0, 1)))
    # The scale to beat is the one-step change s' - s (std ~0.12 rad, ~0.48 rad/s): predicting s' = s is off by that.
    # Measured errors are ~1% of it; 5% leaves margin for other seeds and BLAS orderings.
    scale = np.std(s_next - s, axis=0)
    assert np.all(rmse < 0.05 * scale), (rmse, scale)
    # Deterministic dynamics: the learned noise is small on that scale too.
    assert np.all(np.mean(std, axis=(0, 1)) < 0.05 * scale), (std.mean((0, 1)), scale)
    # A scalar action is accepted for a one-dimensional action space.
    assert jitted(ens.sample, jax.random.key(0), test_s[0], test_a[0, 0]).shape == (2,)


def test_disagreement_is_larger_off_the_data(linear):
    ens, data, _ = linear
    s, a = data["obs"][:500], data["action"][:500]
    on = np.mean(np.std(np.asarray(predict_batch(ens, s, a)[0]), axis=1))
    far = np.mean(np.std(np.asarray(predict_batch(ens, 5.0 * s + 3.0, 5.0 * a)[0]), axis=1))
    assert far > 5 * on, (on, far)


def test_shapes_and_sample_distribution(linear):
    ens, data, _ = linear
    s, a = data["obs"][0], data["action"][0]
    mean, std = map(np.asarray, jitted(ens.predict, s, a))
    assert jitted(ens.means, s, a).shape == mean.shape == std.shape == (5, 3)
    assert jitted(ens.sample, jax.random.key(0), s, a).shape == (3,)
    draws = np.asarray(sample_many(ens, jax.random.split(jax.random.key(1), 20_000), s, a))
    # A uniform mixture of the members' Gaussians: its mean is the average mean, its variance adds the spread.
    np.testing.assert_allclose(draws.mean(0), mean.mean(0), atol=4 * float(std.max()) / np.sqrt(20_000))
    np.testing.assert_allclose(draws.std(0), np.sqrt(np.mean(std**2, 0) + np.var(mean, 0)), rtol=0.05)


def test_normaliser_fits_only_the_filled_rows_and_gets_no_gradient():
    data = linear_data(7, 64)
    junk = {k: np.concatenate([v[:40], np.full_like(v[40:], 1e6)]) for k, v in data.items()}  # rows past `size` must not count
    ens = init(jax.random.key(8), 3, 2, TINY)
    ens, _, metrics = fit(ens, init_optimizer(ens, TINY), junk, 40, jax.random.key(9), TINY)
    inputs = np.concatenate([data["obs"][:40], data["action"][:40]], axis=1)
    np.testing.assert_allclose(ens.norm.in_mean, inputs.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ens.norm.in_std, inputs.std(0), rtol=1e-4)
    np.testing.assert_allclose(ens.norm.out_std, (data["next_obs"] - data["obs"])[:40].std(0), rtol=1e-4)
    assert all(bool(np.isfinite(v)) for v in metrics.values())
    grads = eqx.filter_jit(eqx.filter_grad(lambda e: jnp.sum(e.predict(data["obs"][0], data["action"][0])[1])))(ens)
    assert all(float(np.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads.norm))
    assert float(np.abs(grads.members.max_logstd).max()) > 0.0


def test_deterministic_for_the_same_key_and_members_differ():
    data = linear_data(10, 64)
    runs = []
    for _ in range(2):
        ens = init(jax.random.key(11), 3, 2, TINY)
        ens, _, _ = fit(ens, init_optimizer(ens, TINY), data, 64, jax.random.key(12), TINY)
        runs.append(ens)
    for x, y in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1])):
        np.testing.assert_array_equal(x, y)
    s, a = data["obs"][0], data["action"][0]
    draws = [jitted(run.sample, jax.random.key(1), s, a) for run in runs]
    np.testing.assert_array_equal(draws[0], draws[1])
    assert float(np.std(jitted(runs[0].means, s, a), axis=0).max()) > 0  # independent initialisations


def test_fit_from_a_filling_replay_buffer_compiles_once(monkeypatch):
    traces = []
    loss = ensemble_module._loss
    monkeypatch.setattr(ensemble_module, "_loss", lambda *args: (traces.append(1), loss(*args))[1])
    cfg = TINY  # with a capacity (128) no other test uses, so the first call must trace
    buf = replay.empty(128, {"obs": jnp.zeros(3), "action": jnp.zeros(2), "next_obs": jnp.zeros(3)})
    ens = init(jax.random.key(13), 3, 2, cfg)
    opt_state = init_optimizer(ens, cfg)
    sizes = []
    for i in range(3):
        buf = replay.add_batch(buf, linear_data(20 + i, 32))
        ens, opt_state, _ = fit(ens, opt_state, buf.data, buf.size, jax.random.key(i), cfg)
        sizes.append(int(buf.size))
        if i == 0:
            assert traces, "the first call traces"
            first = len(traces)
    assert sizes == [32, 64, 96]
    assert len(traces) == first


def test_ungated_members_learn():
    cfg = EnsembleConfig(members=2, hidden=(32, 32), gated=False, batch_size=128, steps=300)
    data = linear_data(14, 512)
    ens = init(jax.random.key(15), 3, 2, cfg)
    assert ens.members.gate is None
    ens, _, metrics = fit(ens, init_optimizer(ens, cfg), data, 512, jax.random.key(16), cfg)
    # The noise alone gives mse = mean(NOISE^2) ~ 0.0043 and nll = sum(log(sqrt(2 pi e) NOISE)) ~ -4.95.
    assert float(metrics["mse"]) < 0.01
    assert float(metrics["nll"]) < -4.5


def test_bad_input_is_rejected_with_the_shapes():
    ens = init(jax.random.key(0), 3, 2, TINY)
    opt_state = init_optimizer(ens, TINY)
    good = linear_data(1, 16)
    cases = [
        ({**good, "obs": jnp.zeros((16, 4))}, 16, r"data\['obs'\] has shape \(16, 4\); expected \(16, 3\)"),
        ({**good, "next_obs": jnp.zeros((8, 3))}, 16, r"data\['next_obs'\] has shape \(8, 3\); expected \(16, 3\)"),
        ({**good, "action": jnp.zeros((16,))}, 16, r"data\['action'\] has shape \(16,\); expected \(16, 2\)"),
        ({"obs": good["obs"], "action": good["action"]}, 16, "missing next_obs"),
        (good, 0, r"size must be in \[1, 16\].*got 0"),
        (good, 17, r"size must be in \[1, 16\].*got 17"),
    ]
    for data, size, match in cases:
        with pytest.raises(BarraxError, match=match):
            fit(ens, opt_state, data, size, jax.random.key(2), TINY)
    with pytest.raises(BarraxError, match=r"state has shape \(2,\); expected \(3,\)"):
        ens.means(jnp.zeros(2), jnp.zeros(2))
    with pytest.raises(BarraxError, match=r"action has shape \(3,\); expected \(2,\)"):
        ens.predict(jnp.zeros(3), jnp.zeros(3))
    with pytest.raises(BarraxError, match="has 3 members but cfg.members=2"):
        fit(ens, opt_state, good, 16, jax.random.key(2), dataclasses.replace(TINY, members=2))
    with pytest.raises(BarraxError, match="members=0"):
        init(jax.random.key(0), 3, 2, EnsembleConfig(members=0))
    # Under an outer jit the size is traced and checked at run time.
    with pytest.raises(RuntimeError, match="size must be in"):
        jax.jit(lambda n: fit(ens, opt_state, good, n, jax.random.key(2), TINY)[2])(0)


def test_the_jitted_fit_of_a_checked_size_holds_no_host_callback():
    """As for the neural SDE: no run-time check (a host callback, never persistently cached) in the compiled fit of
    a size checked on the host; a traced size keeps it, in the caller's program."""
    from barrax.models._data import transitions

    ens = init(jax.random.key(0), 3, 2, TINY)
    opt_state = init_optimizer(ens, TINY)
    good = linear_data(1, 16)
    data, size = transitions(good, 16, 3, 2)
    assert "callback" not in ensemble_module._fit.lower(ens, opt_state, data, size, jax.random.key(2), TINY).as_text()
    assert "callback" in jax.jit(lambda n: fit(ens, opt_state, good, n, jax.random.key(2), TINY)[2]).lower(3).as_text()


def test_presets_are_valid():
    for cfg in PRESETS.values():
        cfg.validate()
    assert PRESETS["paper"] == EnsembleConfig()


def test_beta_nll_scales_the_gradients_by_the_detached_std():
    z = jnp.array([[0.3, -2.0], [1.5, 0.1]])
    logstd = jnp.array([[-1.0, 0.5], [0.2, -3.0]])
    for beta in (0.0, 0.5, 1.0):
        nll, _ = ensemble_module._gaussian_nll(z, logstd, beta)
        objective = lambda z, ls, b=beta: ensemble_module._gaussian_nll(z, ls, b)[1]  # noqa: E731
        g_z, g_l = jax.grad(objective, argnums=(0, 1))(z, logstd)
        w = jnp.exp(2 * beta * logstd) / z.shape[0]
        # the mean's gradient: z / std^2 weighted by std^(2 beta); the log-std's: the NLL's, weighted (no d weight)
        np.testing.assert_allclose(g_z, w * z * jnp.exp(-2 * logstd), rtol=1e-5)
        np.testing.assert_allclose(g_l, w * (1 - z**2 * jnp.exp(-2 * logstd)), rtol=1e-5)
        plain = jnp.mean(jnp.sum(0.5 * (z / jnp.exp(logstd)) ** 2 + logstd + 0.5 * np.log(2 * np.pi), axis=-1))
        np.testing.assert_allclose(nll, plain, rtol=1e-6)  # the reported NLL does not depend on beta
    with pytest.raises(BarraxError, match="nll_beta"):
        EnsembleConfig(nll_beta=1.5).validate()
