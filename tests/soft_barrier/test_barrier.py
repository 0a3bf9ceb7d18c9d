"""The soft barrier: Eq. 4's terms against a hand computation, the supermartingale term's Monte Carlo estimate
against a closed form, a fit on sde2d's true system separating S_0 from S_u, compile-once, the certificate, errors."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

from barrax import BarraxError
from barrax import soft_barrier as sb
from barrax.envs import SafetySpec, make_jax
from barrax.models import neural_sde as ns
from barrax.soft_barrier import barrier as barrier_module

ENV = make_jax("sde2d")
SPEC = ENV.spec
LEARNED_K = (-0.5309, -3.3263)  # the original code's learned linear controller for the 2D system (l1_test.py)
TINY = sb.preset(
    "quick", hidden=(8,), steps=3, n_next=2, init_batch=8, unsafe_batch=8, decrease_batch=8, rollouts=4, horizon=5,
    unsafe_candidates=4096,
)  # fmt: skip


class Linear(eqx.Module):
    """u = K s, K of shape (1, n): an Equinox policy, so its gain is traced (no recompile for a new gain)."""

    K: jax.Array

    def __call__(self, s):
        return self.K @ s


def linear(k):
    return Linear(jnp.asarray([k], jnp.float32))


def sigmoid(x):
    return 1 / (1 + np.exp(-x))


# --- Eq. 4 by hand ---------------------------------------------------------------------------------------------


W, C = np.array([1.0, -2.0]), 0.5
hand_B = lambda s: jax.nn.sigmoid(jnp.asarray(W, jnp.float32) @ s + C)
contracting_step = lambda key, s, a: s + 0.1 * a  # deterministic: s' = 0.9 s under a = -s
S_INIT = np.array([[0.0, 0.0], [1.0, 1.0]])
S_UNSAFE = np.array([[2.0, 0.0]])
S_DECREASE = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0], [1.5, 0.0]])


@pytest.mark.parametrize("form", ["mean", "hinge"])
def test_eq4_terms_match_a_hand_computation(form):
    cfg = dataclasses.replace(
        sb.BarrierConfig(), n_next=3, init_weight=2.0, unsafe_weight=0.5, decrease_weight=3.0, decrease_form=form
    )
    loss, terms = sb.barrier_loss(hand_B, contracting_step, lambda s: -s, S_INIT, S_UNSAFE, S_DECREASE, jax.random.key(0), cfg)
    b = lambda s: sigmoid(s @ W + C)
    init = b(S_INIT).mean()  # (sigmoid(0.5) + sigmoid(-0.5)) / 2 = 0.5
    unsafe = (1 - b(S_UNSAFE)).mean()
    increase = b(0.9 * S_DECREASE) - b(S_DECREASE)  # M identical draws: the mean over j is the one value
    decrease = increase.mean() if form == "mean" else np.maximum(increase, 0).mean()
    assert init == pytest.approx(0.5)
    got = [terms["init"], terms["unsafe"], terms["decrease"]]
    np.testing.assert_allclose(got, [init, unsafe, decrease], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(loss, 2.0 * init + 0.5 * unsafe + 3.0 * decrease, rtol=1e-5)
    assert float(terms["loss"]) == float(loss)
    if form == "mean":  # the plain mean lets an increase (second state) be paid for by decreases
        assert increase.max() > 0 > increase.mean()


def test_soft_barrier_is_a_sigmoid_of_an_mlp_on_the_box_scaled_state():
    B = sb.SoftBarrier(SPEC, (5, 4), "tanh", key=jax.random.key(0))
    s = jnp.asarray([1.5, -3.0])
    x = (np.asarray(s) - 0.0) / 3.0  # sde2d's box is [-3, 3]^2
    for layer in B.layers[:-1]:
        x = np.tanh(np.asarray(layer.weight) @ x + np.asarray(layer.bias))
    raw = np.asarray(B.layers[-1].weight) @ x + np.asarray(B.layers[-1].bias)
    np.testing.assert_allclose(B(s), sigmoid(raw[0]), rtol=1e-5)
    values = jax.vmap(B)(SPEC.sample_box(jax.random.key(1), 1000))
    assert B.dim == 2 and values.shape == (1000,) and bool(jnp.all((values > 0) & (values < 1)))


# --- the supermartingale term's Monte Carlo estimate -------------------------------------------------------------

A = jnp.asarray([[1.0, 0.1], [-0.2, 0.9]])
BU = jnp.asarray([0.0, 0.3])
SIGMA = 0.5
WP, CP = jnp.asarray([0.7, -0.4]), 0.1
probit_B = lambda s: norm.cdf(WP @ s + CP)
gaussian_step = lambda key, s, a: A @ s + BU * a[0] + SIGMA * jax.random.normal(key, (2,))  # s' ~ N(A s + b a, sigma^2 I)
gain = linear((-0.5, -1.0))


def exact_next_value(s):
    """E[Phi(w.s' + c)] for s' ~ N(mu, sigma^2 I) is Phi((w.mu + c) / sqrt(1 + sigma^2 |w|^2))."""
    mu = jax.vmap(lambda x: A @ x + BU * gain(x)[0])(s)
    return norm.cdf((mu @ WP + CP) / jnp.sqrt(1 + SIGMA**2 * jnp.sum(WP**2)))


def test_supermartingale_monte_carlo_converges_to_the_linear_gaussian_closed_form():
    s = jax.random.normal(jax.random.key(0), (32, 2))
    exact = np.asarray(exact_next_value(s))
    draws = np.asarray(sb.next_state_values(probit_B, gaussian_step, gain, s, jax.random.key(1), 4096))
    rms = {m: np.sqrt(np.mean((draws[:, :m].mean(axis=1) - exact) ** 2)) for m in (16, 256, 4096)}
    # standard error <= 0.5 / sqrt(M) (B in (0, 1)); the RMS error falls ~4x per 16x more draws
    assert rms[256] < rms[16] / 2 and rms[4096] < rms[256] / 2, rms
    assert rms[4096] < 2 * 0.5 / 64, rms
    # Eq. 4's third term is the mean of these estimates minus B(s) (same key: the same draws)
    _, terms = sb.barrier_loss(probit_B, gaussian_step, gain, s, s, s, jax.random.key(1), sb.BarrierConfig(n_next=4096))
    np.testing.assert_allclose(terms["decrease"], np.mean(draws.mean(axis=1) - np.asarray(jax.vmap(probit_B)(s))), rtol=1e-4)
    exact_term = float(np.mean(exact - np.asarray(jax.vmap(probit_B)(s))))
    assert abs(float(terms["decrease"]) - exact_term) < 4 * 0.5 / np.sqrt(4096 * 32)


class AffineGaussianTransition(eqx.Module):
    """A model stand-in with the Gaussian transition N(A s + b a, sigma^2 I) of `gaussian_step`."""

    obs_dim: int = 2

    def predict(self, s, a):
        return A @ s + BU * a[0], SIGMA * jnp.ones(2)

    def step_with_noise(self, s, a, z):
        mean, std = self.predict(s, a)
        return mean + std * z


def test_the_models_gaussian_transition_draws_antithetic_pairs_unbiased_and_with_less_variance():
    model = ns.GaussianTransition(AffineGaussianTransition())
    s = jax.random.normal(jax.random.key(0), (256, 2))
    exact = np.asarray(exact_next_value(s))
    # a linear B: each pair mean +- std z averages to B(mean) exactly, the conditional expectation
    lin = lambda x: WP @ x + CP
    rows = np.asarray(sb.next_state_values(lin, model, gain, s, jax.random.key(1), 6)).mean(axis=1)
    mu = np.asarray(jax.vmap(lambda x: A @ x + BU * gain(x)[0])(s))
    np.testing.assert_allclose(rows, mu @ np.asarray(WP) + CP, atol=1e-5)
    # the probit B: unbiased (closed form) and a smaller error than independent draws at the same M
    rms = {}
    for name, step in (("antithetic", model), ("independent", gaussian_step)):
        draws = np.asarray(sb.next_state_values(probit_B, step, gain, s, jax.random.key(2), 16))
        rms[name] = np.sqrt(np.mean((draws.mean(axis=1) - exact) ** 2))
    assert rms["antithetic"] < 0.7 * rms["independent"], rms
    many = np.asarray(sb.next_state_values(probit_B, model, gain, s, jax.random.key(3), 4096)).mean(axis=1)
    assert abs(float(np.mean(many - exact))) < 4 * 0.5 / np.sqrt(4096 * 256)
    # an odd M keeps M draws (the last pair is cut)
    assert sb.next_state_values(probit_B, model, gain, s, jax.random.key(4), 5).shape == (256, 5)


# --- fitting on sde2d's true system -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fitted():
    cfg = sb.preset("quick")
    B = sb.init(jax.random.key(0), SPEC, cfg)
    return sb.fit_barrier(B, ENV, linear(LEARNED_K), SPEC, jax.random.key(1), cfg)


@pytest.fixture(scope="module")
def model():
    return ns.init(jax.random.key(0), 2, 1, ns.config_for(ENV))


values = eqx.filter_jit(lambda B, s: jax.vmap(B)(s))


def unsafe_samples(key, n):
    s = SPEC.sample_box(key, n)
    return s[np.asarray(values(SPEC.is_unsafe, s))]


def test_fit_on_the_true_sde2d_maps_s0_near_0_and_su_near_1(fitted):
    B, metrics = fitted
    s0 = jax.vmap(SPEC.sample_initial)(jax.random.split(jax.random.key(5), 1000))
    su = unsafe_samples(jax.random.key(6), 100_000)  # held out: not the fit's pool
    b0, bu = float(values(B, s0).max()), float(values(B, su).min())
    # measured max B on S_0 1.4e-4, min B on S_u 0.987 (quick preset, 800 Adam steps, true step function)
    assert b0 < 0.02 and bu > 0.9, (b0, bu)
    assert metrics["loss"].shape == (800,) and float(metrics["loss"][-1]) < float(metrics["loss"][0])
    assert metrics["unsafe_pool"] > 100 and metrics["decrease_pool"] == 32 * 101  # the learned K never enters S_u


class LinearGaussianModel(eqx.Module):
    """A stand-in learned model with weights (cheap to compile): s' = s + dt (F s + e2 a) + 0.05 xi."""

    F: jax.Array

    def __call__(self, key, s, a):
        return s + 0.06 * (self.F @ s + jnp.asarray([0.0, 1.0]) * a[0]) + 0.05 * jax.random.normal(key, (2,))


def test_fit_compiles_once_for_new_policy_and_model_weights_and_they_take_effect():
    models = [LinearGaussianModel(jnp.asarray(f, jnp.float32)) for f in ([[0.0, 0.8], [-0.3, 0.0]], [[0.0, 1.0], [-0.5, 0.0]])]
    B = sb.init(jax.random.key(0), SPEC, TINY)
    sb.fit_barrier(B, models[0], linear((-1.0, -2.0)), SPEC, jax.random.key(1), TINY)
    traced = len(barrier_module._TRACES)
    assert traced >= 2  # the pools and the scanned Adam steps
    B2 = sb.init(jax.random.key(3), SPEC, TINY)
    B2, metrics = sb.fit_barrier(B2, models[1], linear((-0.5, -3.0)), SPEC, jax.random.key(2), TINY)
    assert len(barrier_module._TRACES) == traced, "new model / policy / barrier weights must not retrace"
    assert np.isfinite(np.asarray(metrics["loss"])).all() and metrics["loss"].shape == (3,)
    # the new weights were used, not cached values
    pools = [barrier_module._pools(m, linear(k), SPEC.is_unsafe, SPEC, jax.random.key(4), TINY, 5) for m, k in
             [(models[0], LEARNED_K), (models[0], (-1.0, -1.0)), (models[1], LEARNED_K)]]  # fmt: skip
    assert not np.allclose(pools[0]["decrease"], pools[1]["decrease"])
    assert not np.allclose(pools[0]["decrease"], pools[2]["decrease"])
    assert len(barrier_module._TRACES) == traced


def test_as_step_accepts_a_neural_sde_an_env_or_a_function(model):
    step = sb.as_step(model)
    assert step.__self__ is model and step.__func__ is ns.NeuralSDE.step  # the model's own Euler-Maruyama step
    s, a, k = jnp.asarray([-2.0, 0.0]), jnp.ones(1), jax.random.key(1)
    np.testing.assert_allclose(sb.as_step(ENV)(k, s, a), ENV.step(k, ENV.reset(k)._replace(s=s), a)[0].s)
    assert sb.as_step(contracting_step) is contracting_step
    with pytest.raises(BarraxError, match="NeuralSDE, a SafeEnv or a function"):
        sb.as_step(3)


# --- the certificate -------------------------------------------------------------------------------------------


def test_certificate_is_one_minus_b_minus_p(fitted):
    B, _ = fitted
    h = sb.certificate(B, 0.9)
    s0 = SPEC.sample_initial(jax.random.key(0))
    su = jnp.asarray([-0.5, 1.45])  # the centre of the unsafe box
    np.testing.assert_allclose(h(s0), 1 - B(s0) - 0.9, rtol=1e-6)
    assert float(h(s0)) >= 0 > float(h(su))  # certified on S_0, not on S_u
    for bad in (0.0, 1.0, -0.1, 1.5, True, "0.9"):
        with pytest.raises(BarraxError, match=r"p must be a number in \(0, 1\)"):
            sb.certificate(B, bad)


# --- errors ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [("n_next", 0), ("hidden", ()), ("hidden", (8, 0)), ("decrease_form", "max"), ("learning_rate", 0.0), ("steps", 1.5),
     ("init_weight", -1.0), ("horizon", 0), ("activation", "gelu"), ("rollouts", True)],
)  # fmt: skip
def test_bad_config_values_are_rejected_by_name(field, value):
    cfg = dataclasses.replace(sb.BarrierConfig(), **{field: value})
    with pytest.raises(BarraxError, match=f"{field}="):
        cfg.validate()
    with pytest.raises(BarraxError, match=f"{field}="):
        sb.barrier_loss(hand_B, contracting_step, lambda s: -s, S_INIT, S_UNSAFE, S_DECREASE, jax.random.key(0), cfg)


def test_bad_shapes_presets_and_inputs_raise_barrax_errors(model):
    cfg, key, pol = sb.BarrierConfig(), jax.random.key(0), lambda s: -s
    with pytest.raises(BarraxError, match=r"s_init has shape \(2,\)"):
        sb.barrier_loss(hand_B, contracting_step, pol, S_INIT[0], S_UNSAFE, S_DECREASE, key, cfg)
    with pytest.raises(BarraxError, match=r"s_unsafe has shape \(0, 2\)"):
        sb.barrier_loss(hand_B, contracting_step, pol, S_INIT, S_UNSAFE[:0], S_DECREASE, key, cfg)
    with pytest.raises(BarraxError, match="same state dimension"):
        sb.barrier_loss(hand_B, contracting_step, pol, S_INIT, np.zeros((3, 3)), S_DECREASE, key, cfg)
    with pytest.raises(BarraxError, match=r"maps a state of shape \(2,\) to shape \(3,\)"):
        sb.barrier_loss(hand_B, lambda k, s, a: jnp.zeros(3), pol, S_INIT, S_UNSAFE, S_DECREASE, key, cfg)
    with pytest.raises(BarraxError, match="action has shape"):  # the neural SDE's own check, through the policy
        sb.barrier_loss(hand_B, model, pol, S_INIT, S_UNSAFE, S_DECREASE, key, cfg)
    with pytest.raises(BarraxError, match="unknown barrier preset 'fast'"):
        sb.preset("fast")
    with pytest.raises(BarraxError, match="bad barrier config override"):
        sb.preset("quick", widths=(3,))
    with pytest.raises(BarraxError, match="unknown barrier activation 'gelu'"):
        sb.SoftBarrier(SPEC, (4,), "gelu", key=key)
    with pytest.raises(BarraxError, match="hidden widths must be positive integers"):
        sb.SoftBarrier(SPEC, (4, -1), key=key)
    spec4 = dataclasses.replace(SPEC, state_names=("a", "b", "c", "d"), box_low=(-1.0,) * 4, box_high=(1.0,) * 4)
    with pytest.raises(BarraxError, match="takes 4-D states but the system's state has dim 2"):
        sb.fit_barrier(sb.init(key, spec4, TINY), ENV, linear(LEARNED_K), SPEC, key, TINY)
    with pytest.raises(BarraxError, match="trains a SoftBarrier"):
        sb.fit_barrier(hand_B, ENV, linear(LEARNED_K), SPEC, key, TINY)


def test_fit_without_unsafe_draws_or_safe_rollout_states_raises():
    key, B = jax.random.key(0), sb.init(jax.random.key(0), SPEC, TINY)
    never = dataclasses.replace(SPEC, is_unsafe=lambda s: jnp.bool_(False))
    with pytest.raises(BarraxError, match="none of 4096 uniform draws from the state box is unsafe"):
        sb.fit_barrier(B, ENV, linear(LEARNED_K), never, key, TINY)
    with pytest.raises(BarraxError, match="every state of the 4 rollouts is unsafe"):
        sb.fit_barrier(B, ENV, linear(LEARNED_K), SPEC, key, TINY, unsafe=lambda s: jnp.bool_(True))
    assert isinstance(never, SafetySpec)
