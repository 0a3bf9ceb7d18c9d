"""The neural SDE recovers sde2d's drift and noise, its likelihood is the Euler-Maruyama Gaussian, its rollouts are
differentiable and match the system's one-step law with the true drift plugged in, it compiles once, rejects bad input."""

import dataclasses
import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from barrax import BarraxError
from barrax.data import replay
from barrax.envs import make_jax
from barrax.envs._base import EnvState
from barrax.models import neural_sde as ns

ENV = make_jax("sde2d")
CFG = ns.config_for(ENV)  # the quick preset: 2000 Adam steps, 10 substeps, dt = 0.06 s
TINY = dataclasses.replace(CFG, drift_hidden=(8,), diffusion_hidden=(8,), batch_size=16, steps=5)


@eqx.filter_jit
def collect(key, s):
    """One `ENV.step` from each state in `s` under uniformly random actions: the black-box data of the paper."""
    k_a, k_step = jax.random.split(key)
    a = jax.random.uniform(k_a, (s.shape[0], 1), jnp.float32, -ENV.action_limit, ENV.action_limit)
    state = EnvState(s, jnp.zeros(s.shape[0], jnp.int32))
    nxt, *_ = jax.vmap(ENV.step)(jax.random.split(k_step, s.shape[0]), state, a)
    return {"obs": s, "action": a, "next_obs": nxt.s}


def box_data(seed: int, n: int) -> dict[str, jax.Array]:
    k_s, k = jax.random.split(jax.random.key(seed))
    return collect(k, ENV.spec.sample_box(k_s, n))


@pytest.fixture(scope="module")
def fitted():
    data = box_data(0, 16384)
    model = ns.init(jax.random.key(1), 2, 1, CFG)
    model, _, metrics = ns.fit(model, ns.init_optimizer(model, CFG), data, 16384, jax.random.key(2), CFG)
    return model, metrics


batch_drift = eqx.filter_jit(lambda m, s, a: jax.vmap(m.drift)(s, a))
batch_diffusion = eqx.filter_jit(lambda m, s: jax.vmap(m.diffusion)(s))


def test_fit_recovers_the_drift_of_sde2d(fitted):
    model, metrics = fitted
    test = box_data(3, 2000)  # held out: other states, actions and noise from the same box
    learned = np.asarray(batch_drift(model, test["obs"], test["action"]))
    true = np.asarray(jax.vmap(ENV.drift)(test["obs"], test["action"]))
    rel = np.sqrt(np.mean((learned - true) ** 2, 0)) / np.sqrt(np.mean(true**2, 0))
    # Measured ~0.6 % (s1, noiseless) and 1.5-2.7 % (s2, whose one-step rate carries noise of std 0.2 / sqrt(0.06)
    # = 0.82 against a drift of RMS 4.2) over seeds and budgets. A one-step (secant) fit would be 7 % off on s1.
    assert np.all(rel < 0.05), rel
    assert np.isfinite(float(metrics["nll"])) and float(metrics["mse"]) < 0.01


def test_fit_recovers_the_noise_of_sde2d(fitted):
    model, _ = fitted
    sigma = np.asarray(batch_diffusion(model, box_data(4, 2000)["obs"]))
    # s2 carries 0.2 dW: measured mean 0.200-0.203 and every state within 0.18-0.22.
    assert abs(sigma[:, 1].mean() - ENV.noise) < 0.05 * ENV.noise, sigma[:, 1].mean()
    assert np.all(np.abs(sigma[:, 1] - ENV.noise) < 0.2 * ENV.noise), (sigma[:, 1].min(), sigma[:, 1].max())
    # s1 is noiseless: the learned diffusion sits at its floor (measured within 0.1 % of it).
    assert np.all(sigma[:, 0] >= CFG.diffusion_floor)
    assert np.all(sigma[:, 0] < 1.5 * CFG.diffusion_floor), sigma[:, 0].max()


def _shifted_model(substeps: int) -> ns.NeuralSDE:
    """A random model with non-trivial normalisation statistics, so every part of the density is exercised."""
    cfg = dataclasses.replace(TINY, substeps=substeps)
    model = ns.init(jax.random.key(5), 2, 1, cfg)
    norm = ns.SDENormalizer(
        jnp.array([0.3, -0.2, 1.0]), jnp.array([1.5, 0.7, 2.0]), jnp.array([0.5, -1.0]), jnp.array([2.0, 3.0])
    )
    return eqx.tree_at(lambda m: m.norm, model, norm)


@pytest.mark.parametrize("substeps", [1, 3])
def test_log_prob_is_the_gaussian_euler_maruyama_density(substeps):
    model = _shifted_model(substeps)
    rng = np.random.default_rng(6)
    s = rng.uniform(-2, 2, (50, 2)).astype(np.float32)
    a = rng.uniform(-3, 3, (50, 1)).astype(np.float32)
    s_next = s + rng.normal(0, 0.3, (50, 2)).astype(np.float32)
    got = np.asarray(eqx.filter_jit(lambda m: jax.vmap(m.log_prob)(s, a, s_next))(model))
    drift = eqx.filter_jit(lambda m, x, u: jax.vmap(m.drift)(x, u))
    # Direct computation: the mean is `substeps` Euler steps of the drift (s + G dt when substeps = 1), the
    # covariance dt * diag(Sigma(s))^2 at the start state.
    h = model.dt / substeps
    mean = s.astype(np.float64)
    for _ in range(substeps):
        mean = mean + h * np.asarray(drift(model, mean.astype(np.float32), a), np.float64)
    std = math.sqrt(model.dt) * np.asarray(batch_diffusion(model, s), np.float64)
    want = stats.norm.logpdf(s_next, mean, std).sum(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    cov = np.diag(std[0] ** 2)
    np.testing.assert_allclose(got[0], stats.multivariate_normal(mean[0], cov).logpdf(s_next[0]), rtol=1e-4)
    np.testing.assert_allclose(float(eqx.filter_jit(ns.nll)(model, s, a, s_next)), -want.mean(), rtol=1e-4)
    pred_mean, pred_std = eqx.filter_jit(lambda m: jax.vmap(m.predict)(s, a))(model)
    np.testing.assert_allclose(pred_mean, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pred_std, std, rtol=1e-5)


class TrueSde2d(ns.NeuralSDE):
    """The neural SDE's integrator and rollout with sde2d's true drift and diffusion plugged in."""

    def _drift(self, s, a):
        return ENV.drift(s, a)

    def _diffusion(self, s):
        return ENV.diffusion(s)[:, 0]  # one Wiener process acting on s2 only: the diagonal (0, 0.2)


@eqx.filter_jit
def one_step_samples(model, keys, s0, action):
    """`len(keys)` draws of the state one step after s0 under the held action: the model's rollout and the env's."""
    model_next = jax.vmap(lambda k: model.rollout(k, s0, lambda p, s: p, action, 1)[1])(keys)
    state = EnvState(jnp.broadcast_to(s0, (keys.shape[0], 2)), jnp.zeros(keys.shape[0], jnp.int32))
    env_next = jax.vmap(ENV.step, in_axes=(0, 0, None))(keys, state, action)[0].s
    return model_next, env_next


def test_true_drift_and_diffusion_reproduce_the_systems_one_step_law():
    base = ns.init(jax.random.key(7), 2, 1, CFG)
    true_model = TrueSde2d(*(getattr(base, f.name) for f in dataclasses.fields(base)))
    n = 20_000
    keys = jax.random.split(jax.random.key(8), n)
    var2 = ENV.noise**2 * ENV.dt
    for s0, action in [((-2.0, 0.05), 1.0), ((1.5, -1.0), -3.0)]:
        samples = one_step_samples(true_model, keys, jnp.array(s0), jnp.array([action]))
        model_next, env_next = (np.asarray(x, np.float64) for x in samples)
        # Means: sampling error 4 * sqrt(2 var / n) ~ 0.002 on s2, plus the 10- vs 60-substep drift difference.
        np.testing.assert_allclose(model_next.mean(0), env_next.mean(0), atol=4 * math.sqrt(2 * var2 / n) + 1e-3)
        # Variance of s2: 0.2^2 dt, to sampling error (~1 % per sample set). s1 is noiseless in the env; the
        # model's s1 picks up only the s2 noise integrated within the step, (0.8 * 0.2)^2 dt^3 / 3 ~ 2e-6.
        np.testing.assert_allclose([model_next[:, 1].var(), env_next[:, 1].var()], var2, rtol=0.05)
        assert env_next[:, 0].var() < 1e-10
        assert model_next[:, 0].var() < 1e-3 * var2


def _rollout_cost(model, gain, keys, s0):
    """A smooth cost of 16 model rollouts of 20 steps under a linear policy a = gain @ s."""
    policy = lambda p, s: jnp.tanh(p @ s)[None] * 5.0
    states = jax.vmap(lambda k, x: model.rollout(k, x, policy, gain, 20))(keys, s0)
    return jnp.mean(jnp.sum(states**2, axis=(1, 2)))


def test_rollout_gradients_match_finite_differences(fitted):
    model, _ = fitted
    keys = jax.random.split(jax.random.key(9), 16)
    s0 = jax.random.uniform(jax.random.key(10), (16, 2), jnp.float32, -1.5, 1.5)
    gain = jnp.array([-0.5, -1.0])
    cost = eqx.filter_jit(_rollout_cost)
    g_model, g_gain = eqx.filter_jit(eqx.filter_grad(lambda mp: _rollout_cost(mp[0], mp[1], keys, s0)))((model, gain))
    # Central differences in float32 (the same keys: reparametrised noise), on one policy and one model parameter.
    eps = 1e-2
    fd = (cost(model, gain.at[0].add(eps), keys, s0) - cost(model, gain.at[0].add(-eps), keys, s0)) / (2 * eps)
    np.testing.assert_allclose(float(g_gain[0]), float(fd), rtol=0.01)
    bias = lambda m: m.drift_net.layers[-1].bias
    shift = lambda d: eqx.tree_at(bias, model, bias(model).at[1].add(d))
    fd_model = (cost(shift(eps), gain, keys, s0) - cost(shift(-eps), gain, keys, s0)) / (2 * eps)
    np.testing.assert_allclose(float(bias(g_model)[1]), float(fd_model), rtol=0.01)
    assert float(np.abs(g_model.diffusion_net.layers[-1].bias).max()) > 0  # the noise scale gets gradient too
    assert all(float(np.abs(g).max()) == 0.0 for g in jax.tree.leaves(g_model.norm))


def test_rollout_shapes_vmap_and_determinism(fitted):
    model, _ = fitted
    policy = lambda p, s: p @ s
    gain = jnp.array([[-0.5, -1.0]])
    many = eqx.filter_jit(jax.vmap(lambda k, x: model.rollout(k, x, policy, gain, 7)))
    keys = jax.random.split(jax.random.key(11), 5)
    s0 = jnp.tile(jnp.array([[-2.0, 0.0]]), (5, 1))
    states = np.asarray(many(keys, s0))
    assert states.shape == (5, 8, 2)
    np.testing.assert_array_equal(states[:, 0], s0)
    np.testing.assert_array_equal(states, np.asarray(many(keys, s0)))  # the same keys give the same paths
    assert np.all(np.std(states[:, -1], axis=0) > 0)  # different keys give different paths
    np.testing.assert_array_equal(model.drift(s0[0], 1.0), model.drift(s0[0], jnp.ones(1)))  # scalar actions are fine


def test_fit_from_a_filling_replay_buffer_compiles_once(monkeypatch):
    traces = []
    loss = ns._loss
    monkeypatch.setattr(ns, "_loss", lambda *args: (traces.append(1), loss(*args))[1])
    buf = replay.empty(96, {"obs": jnp.zeros(2), "action": jnp.zeros(1), "next_obs": jnp.zeros(2)})
    model = ns.init(jax.random.key(12), 2, 1, TINY)
    opt_state = ns.init_optimizer(model, TINY)
    first = None
    for i in range(3):
        buf = replay.add_batch(buf, box_data(20 + i, 32))
        model, opt_state, metrics = ns.fit(model, opt_state, buf.data, buf.size, jax.random.key(i), TINY)
        assert np.isfinite(float(metrics["nll"]))
        if first is None:
            assert traces, "the first call traces"
            first = len(traces)
    assert int(buf.size) == 96 and len(traces) == first


def test_normaliser_fits_only_the_filled_rows_and_gets_no_gradient():
    data = {k: np.asarray(v) for k, v in box_data(13, 64).items()}
    junk = {k: np.concatenate([v[:40], np.full_like(v[40:], 1e6)]) for k, v in data.items()}
    model = ns.init(jax.random.key(14), 2, 1, TINY)
    model, _, metrics = ns.fit(model, ns.init_optimizer(model, TINY), junk, 40, jax.random.key(15), TINY)
    inputs = np.concatenate([data["obs"][:40], data["action"][:40]], axis=1)
    rates = (data["next_obs"][:40] - data["obs"][:40]) / CFG.dt
    np.testing.assert_allclose(model.norm.in_mean, inputs.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(model.norm.in_std, inputs.std(0), rtol=1e-4)
    np.testing.assert_allclose(model.norm.out_mean, rates.mean(0), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(model.norm.out_std, rates.std(0), rtol=1e-3)
    assert all(bool(np.isfinite(v)) for v in metrics.values())


def test_the_drift_form_follows_residual_normalised():
    s, a = jnp.array([0.5, -1.0]), jnp.array([2.0])
    for flag in (True, False):
        model = _shifted_model(1)
        model = dataclasses.replace(model, residual_normalised=flag)
        x = (jnp.concatenate([s, a]) - model.norm.in_mean) / model.norm.in_std
        raw = model.drift_net(x)
        want = model.norm.out_mean + model.norm.out_std * raw if flag else raw
        np.testing.assert_allclose(model.drift(s, a), want, rtol=1e-6)


def test_bad_config_is_rejected_naming_the_value():
    bad = [
        ("drift_hidden", (64, 0)),
        ("diffusion_hidden", (-1,)),
        ("activation", "gelu"),
        ("diffusion_floor", 0.0),
        ("dt", -0.1),
        ("substeps", 0),
        ("learning_rate", 0.0),
        ("final_learning_rate", 1.0),
        ("batch_size", 0),
        ("steps", 0),
    ]
    for name, value in bad:
        with pytest.raises(BarraxError, match=re.escape(f"{name}={value!r}")):
            ns.init(jax.random.key(0), 2, 1, dataclasses.replace(CFG, **{name: value}))
    with pytest.raises(BarraxError, match="obs_dim and act_dim"):
        ns.init(jax.random.key(0), 0, 1, CFG)
    with pytest.raises(BarraxError, match="unknown neural SDE preset 'fast'"):
        ns.config_for(ENV, "fast")
    with pytest.raises(BarraxError, match="override"):
        ns.config_for(ENV, hidden=(3,))
    for cfg in ns.PRESETS.values():
        cfg.validate()
    assert ns.config_for(make_jax("cartpole-sde"), "paper").dt == 0.1


def test_the_jitted_fit_of_a_checked_size_holds_no_host_callback():
    """A concrete size is checked on the host, so the compiled fit has no run-time check: a program with a host
    callback is never written to the persistent compilation cache (each process would compile it again). A traced
    size keeps the run-time check, in the caller's program."""
    from barrax.models._data import transitions

    model = ns.init(jax.random.key(0), 2, 1, TINY)
    opt_state = ns.init_optimizer(model, TINY)
    good = {k: np.asarray(v) for k, v in box_data(1, 16).items()}
    data, size = transitions(good, 16, 2, 1)
    assert "callback" not in ns.fit_unchecked.lower(model, opt_state, data, size, jax.random.key(2), TINY).as_text()
    outer = jax.jit(lambda n: ns.fit(model, opt_state, good, n, jax.random.key(2), TINY)[2])
    assert "callback" in outer.lower(3).as_text()


def test_bad_shapes_are_rejected():
    model = ns.init(jax.random.key(0), 2, 1, TINY)
    opt_state = ns.init_optimizer(model, TINY)
    good = {k: np.asarray(v) for k, v in box_data(1, 16).items()}
    cases = [
        ({**good, "obs": np.zeros((16, 3))}, 16, r"data\['obs'\] has shape \(16, 3\); expected \(16, 2\)"),
        ({**good, "next_obs": np.zeros((8, 2))}, 16, r"data\['next_obs'\] has shape \(8, 2\); expected \(16, 2\)"),
        ({**good, "action": np.zeros((16, 2))}, 16, r"data\['action'\] has shape \(16, 2\); expected \(16, 1\) or \(16,\)"),
        ({"obs": good["obs"], "action": good["action"]}, 16, "missing next_obs"),
        (good, 0, r"size must be in \[1, 16\].*got 0"),
        (good, 17, r"size must be in \[1, 16\].*got 17"),
    ]
    for data, size, match in cases:
        with pytest.raises(BarraxError, match=match):
            ns.fit(model, opt_state, data, size, jax.random.key(2), TINY)
    with pytest.raises(BarraxError, match=r"built with \(dt, substeps.*\(0.1, 10"):
        ns.fit(model, opt_state, good, 16, jax.random.key(2), dataclasses.replace(TINY, dt=0.1))
    with pytest.raises(RuntimeError, match="size must be in"):  # traced under an outer jit: checked at run time
        jax.jit(lambda n: ns.fit(model, opt_state, good, n, jax.random.key(2), TINY)[2])(0)
    s, a, k = jnp.zeros(2), jnp.zeros(1), jax.random.key(0)
    with pytest.raises(BarraxError, match=r"state has shape \(3,\); expected \(2,\)"):
        model.drift(jnp.zeros(3), a)
    with pytest.raises(BarraxError, match=r"state has shape \(2, 2\)"):
        model.diffusion(jnp.zeros((2, 2)))
    with pytest.raises(BarraxError, match=r"action has shape \(2,\); expected \(1,\)"):
        model.step(k, s, jnp.zeros(2))
    with pytest.raises(BarraxError, match=r"state has shape \(3,\)"):
        model.log_prob(s, a, jnp.zeros(3))
    with pytest.raises(BarraxError, match=r"action has shape \(3,\)"):  # the policy's output is checked too
        model.rollout(k, s, lambda p, x: jnp.zeros(3), None, 5)
    with pytest.raises(BarraxError, match="horizon must be a Python int >= 1, got 0"):
        model.rollout(k, s, lambda p, x: jnp.zeros(1), None, 0)
