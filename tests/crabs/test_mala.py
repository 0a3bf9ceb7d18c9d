"""The CRABS MALA population sampler: exact moments of known box targets, and the same checks fail broken samplers.

Tolerance. The chains are independent (independent uniform starts and noise), so after burn-in each chain's
final state is one draw from the target and a population average of a feature phi is a mean of N = 10,000 iid
draws, with standard error sd(phi) / sqrt(N), where sd(phi) is computed exactly, like the target's moments, by
midpoint integration on a fine grid. A check passes when every |z| = |estimate - exact| / se < 5: a correct,
converged sampler fails one feature with probability 6e-7, the whole file (about 15 features) with < 1e-5.
Residual burn-in and float32 bias are far below one se (measured: |z| <= 2.7 over 45 snapshots of the Gaussian).
A broken sampler must miss by |z| > 10 on some feature (twice the tolerance): omitting the proposal-density
correction, or dropping the Metropolis test at the same step sizes (ULA), does (measured |z| about 15-30 and 40-150).

Protocol: `BURN` adaptive transitions, then `FREEZE` with adapt_rate = 0, because per-chain step-size adaptation
itself biases multimodal targets (module docstring of `barrax.crabs.mala`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.crabs import mala
from barrax.crabs.mala import MalaConfig
from barrax.nn import MLP

pytestmark = pytest.mark.xdist_group("test_mala")  # one worker: the module fixtures are computed once

N = 10_000
CHUNK = 500
BURN = 1000
FREEZE = 500
TOL = 5.0
BROKEN = 10.0


def _exact(logpdf, low, high, features, cells):
    """Exact means and standard deviations of features(x) (x: (n, d)) under exp(logpdf) on the box, by grid midpoints."""
    mids = [(np.linspace(lo, hi, cells + 1)[1:] + np.linspace(lo, hi, cells + 1)[:-1]) / 2 for lo, hi in zip(low, high)]
    x = np.stack([g.ravel() for g in np.meshgrid(*mids, indexing="ij")], -1)
    lp = logpdf(x)
    w = np.where(np.isfinite(lp), np.exp(lp - np.nanmax(np.where(np.isfinite(lp), lp, -np.inf))), 0.0)
    w /= w.sum()
    f = features(x)
    mean = w @ f
    return mean, np.sqrt(w @ (f - mean) ** 2)


def _z(s, features, exact):
    mean, sd = exact
    return (features(np.asarray(s, np.float64)).mean(0) - mean) / (sd / np.sqrt(len(s)))


def _sample(log_density, params, low, high, cfg, rule="mala", state=None, burn=BURN, freeze=FREEZE, seed=0):
    """Burn-in with adaptation, then frozen step sizes; asserts every chain stays in the box after every chunk."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    state = mala.init(jax.random.key(seed), low, high, cfg) if state is None else state
    history = []
    for i, c in enumerate([cfg] * (burn // CHUNK) + [dataclasses.replace(cfg, adapt_rate=0.0)] * (freeze // CHUNK)):
        key = jax.random.key(1000 * seed + i + 1)
        if rule == "mala":
            state, stats = mala.run(state, key, log_density, params, low, high, c, CHUNK)
        else:
            state, stats = mala._run(state, key, log_density, params, low, high, mala._knobs(c, rule), CHUNK)
        s = np.asarray(state.s)
        assert np.all((s >= np.asarray(low)) & (s <= np.asarray(high))), "a chain left the box"
        history.append(stats)
        if i == burn // CHUNK - 1:
            burnt = state
    return state, history, burnt if burn else None


# --- a 2-D Gaussian truncated to a box that cuts it, with temperature 0.25 ------------------------------------

G_LOW, G_HIGH = np.array([-1.0, -2.0]), np.array([2.0, 0.5])
G_MEAN, G_COV = np.array([0.8, -0.3]), np.array([[0.6, 0.25], [0.25, 0.3]])
G_T = 0.25
G_CFG = MalaConfig(chains=N, temperature=G_T, init_step=0.05, steps=CHUNK)


def _gauss(params, s):
    d = s - params["mean"]
    return -0.5 * d @ params["prec"] @ d * G_T  # divided by the temperature: exactly the Gaussian


def _gauss_np(x):
    d = x - G_MEAN
    return -0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(G_COV), d)


G_MU, _ = _exact(_gauss_np, G_LOW, G_HIGH, lambda x: x, 800)


def _gauss_features(x):
    c = x - G_MU
    return np.stack([x[:, 0], x[:, 1], c[:, 0] ** 2, c[:, 1] ** 2, c[:, 0] * c[:, 1]], -1)


G_EXACT = _exact(_gauss_np, G_LOW, G_HIGH, _gauss_features, 800)
G_PARAMS = {"mean": jnp.asarray(G_MEAN, jnp.float32), "prec": jnp.asarray(np.linalg.inv(G_COV), jnp.float32)}


@pytest.fixture(scope="module")
def gauss():
    return _sample(_gauss, G_PARAMS, G_LOW, G_HIGH, G_CFG)


def test_truncated_gaussian_moments_match_the_exact_ones(gauss):
    state, history, _ = gauss
    z = _z(state.s, _gauss_features, G_EXACT)
    assert np.all(np.abs(z) < TOL), f"z-scores of mean x, mean y, var x, var y, cov: {np.round(z, 2)}"
    # The box matters: the truncated moments are far from the untruncated ones.
    assert abs(G_EXACT[0][0] - G_MEAN[0]) > BROKEN * G_EXACT[1][0] / np.sqrt(N)


def test_step_sizes_adapt_to_the_target_acceptance(gauss):
    state, history, burnt = gauss
    adaptive_last = history[BURN // CHUNK - 1]
    assert 0.5 < float(adaptive_last.acceptance) < 0.65
    assert float(adaptive_last.step) > 2 * G_CFG.init_step  # it moved, from 0.05 to ~0.13
    assert 0.45 < float(history[-1].acceptance) < 0.7  # frozen after adaptation
    assert np.all(np.asarray(state.step) == np.asarray(burnt.step))  # adapt_rate = 0 froze them
    assert np.all(np.asarray(state.proposed) == BURN + FREEZE)
    running = np.asarray(state.acceptance)
    assert 0.45 < running.mean() < 0.7 and float(history[-1].valid) == 1.0


def test_the_gaussian_check_catches_a_missing_proposal_correction_and_ula(gauss):
    _, _, burnt = gauss  # both continue MALA's burn-in at its adapted, then frozen, step sizes
    for rule in ("no_correction", "unadjusted"):
        state, _, _ = _sample(_gauss, G_PARAMS, G_LOW, G_HIGH, G_CFG, rule=rule, state=burnt, burn=0)
        z = _z(state.s, _gauss_features, G_EXACT)
        assert np.max(np.abs(z)) > BROKEN, (rule, np.round(z, 2))


# --- a 1-D two-mode mixture (narrow and wide mode), temperature 1 -------------------------------------------

M_LOW, M_HIGH = np.array([-2.5]), np.array([3.0])
M_PARAMS = (0.35, -1.0, 0.25, 0.8, 0.5)  # weight, mean, std of the narrow mode; mean, std of the wide mode
M_CFG = MalaConfig(chains=N, temperature=1.0, init_step=0.05, steps=CHUNK)
SPLIT = -0.4  # between the modes: the fraction of chains left of it is the narrow mode's mass


def _mixture(p, s):
    x = s[0]
    a = jnp.log(p[0]) - jnp.log(p[2]) - 0.5 * ((x - p[1]) / p[2]) ** 2
    b = jnp.log(1 - p[0]) - jnp.log(p[4]) - 0.5 * ((x - p[3]) / p[4]) ** 2
    return jnp.logaddexp(a, b)


def _mixture_np(x):
    w, m1, s1, m2, s2 = M_PARAMS
    x = x[:, 0]
    return np.logaddexp(np.log(w / s1) - 0.5 * ((x - m1) / s1) ** 2, np.log((1 - w) / s2) - 0.5 * ((x - m2) / s2) ** 2)


M_MU = _exact(_mixture_np, M_LOW, M_HIGH, lambda x: x, 100_000)[0][0]


def _mixture_features(x):
    x = x[:, 0]
    return np.stack([x, (x - M_MU) ** 2, (x < SPLIT).astype(float)], -1)


M_EXACT = _exact(_mixture_np, M_LOW, M_HIGH, _mixture_features, 100_000)


@pytest.fixture(scope="module")
def mixture():
    return _sample(_mixture, jnp.asarray(M_PARAMS, jnp.float32), M_LOW, M_HIGH, M_CFG)


def test_two_mode_mean_variance_and_mode_masses_match(mixture):
    state, history, _ = mixture
    z = _z(state.s, _mixture_features, M_EXACT)
    assert np.all(np.abs(z) < TOL), f"z-scores of mean, variance, narrow-mode mass: {np.round(z, 2)}"
    # Uniform starts put 0.38 of the chains left of SPLIT, the target 0.35: the chains did cross between the modes.
    assert abs((SPLIT - M_LOW[0]) / (M_HIGH[0] - M_LOW[0]) - M_EXACT[0][2]) > 5 * M_EXACT[1][2] / np.sqrt(N)
    assert 0.45 < float(history[-1].acceptance) < 0.7


def test_the_two_mode_check_catches_broken_samplers(mixture):
    _, _, burnt = mixture
    for rule in ("no_correction", "unadjusted"):
        state, _, _ = _sample(_mixture, jnp.asarray(M_PARAMS, jnp.float32), M_LOW, M_HIGH, M_CFG, rule=rule, state=burnt, burn=0)
        z = _z(state.s, _mixture_features, M_EXACT)
        assert np.max(np.abs(z)) > BROKEN, (rule, np.round(z, 2))


# --- invalid log densities ----------------------------------------------------------------------------------


def _holed_normal(params, s):
    x = s[0]
    lp = -0.5 * x**2
    return jnp.where(x > params, jnp.nan, jnp.where(x < -2.0, -jnp.inf, lp))


def test_nan_and_minus_inf_regions_are_never_entered_and_starts_there_leave():
    """N(0, 1) on [-3, 3] whose log density is NaN above 1 and -inf below -2: the chains sample N(0, 1) on [-2, 1]."""
    low, high = np.array([-3.0]), np.array([3.0])
    cfg = MalaConfig(chains=N, temperature=1.0, init_step=0.05, steps=CHUNK)
    feats = lambda x: np.stack([x[:, 0], x[:, 0] ** 2], -1)

    def truncated(x):
        return np.where((x[:, 0] > 1.0) | (x[:, 0] < -2.0), -np.inf, -0.5 * x[:, 0] ** 2)

    start = mala.init(jax.random.key(0), low, high, cfg)
    assert np.mean(np.asarray(start.s[:, 0]) > 1.0) > 0.3  # a third of the chains start where log density is NaN
    state, history, _ = _sample(_holed_normal, jnp.float32(1.0), low, high, cfg, state=start)
    x, logp = np.asarray(state.s[:, 0]), np.asarray(state.logp)
    assert np.all((x >= -2.0) & (x <= 1.0)) and np.all(np.isfinite(logp)) and float(history[-1].valid) == 1.0
    np.testing.assert_allclose(logp, -0.5 * x**2, rtol=1e-5, atol=1e-6)
    z = _z(state.s, feats, _exact(truncated, low, high, feats, 100_000))
    assert np.all(np.abs(z) < TOL), np.round(z, 2)


def test_chains_with_no_valid_state_stay_put_without_nans():
    """Log density NaN above -10, i.e. on the whole box: nothing moves, nothing adapts, no NaN leaks into the state."""
    low, high = np.array([-3.0]), np.array([3.0])
    state = mala.init(jax.random.key(0), low, high, M_CFG)
    out, stats = mala.run(state, jax.random.key(1), _holed_normal, jnp.float32(-10.0), low, high, M_CFG, CHUNK)
    assert np.array_equal(np.asarray(out.s), np.asarray(state.s))
    assert np.all(np.asarray(out.step) == M_CFG.init_step)  # not adapted while invalid
    assert float(stats.acceptance) == 0.0 and float(stats.valid) == 0.0 and np.all(np.isnan(np.asarray(out.logp)))


# --- box rejection, exact on a flat density ------------------------------------------------------------------


def test_flat_density_gives_the_uniform_law_on_the_box():
    """Rejecting out-of-box proposals keeps the uniform law exact (clipping them onto the faces would not)."""
    low, high = np.array([-1.0, 10.0]), np.array([1.0, 30.0])
    flat = {"mean": jnp.zeros(2), "prec": jnp.zeros((2, 2))}  # the Gaussian's code (compiled already), zero precision
    state, history, _ = _sample(_gauss, flat, low, high, G_CFG)
    u = (np.asarray(state.s, np.float64) - low) / (high - low)
    # uniform on [0, 1]^2: mean 1/2 (sd 1/sqrt 12), E (u - 1/2)^2 = 1/12 (sd 1/sqrt 180)
    z = np.concatenate([(u.mean(0) - 0.5) / np.sqrt(1 / 12 / N), (((u - 0.5) ** 2).mean(0) - 1 / 12) / np.sqrt(1 / 180 / N)])
    assert np.all(np.abs(z) < TOL), np.round(z, 2)
    assert 0.45 < float(history[BURN // CHUNK - 1].acceptance) < 0.7  # adapted: here every rejection is a box exit


# --- compile once, determinism, fresh params take effect -----------------------------------------------------

_TRACES = []


def _net_density(net, s):
    _TRACES.append(1)
    return net(s)[0]


SMALL = MalaConfig(chains=256, steps=1)


def test_no_retrace_for_new_weights_box_temperature_key_or_state_and_new_weights_take_effect():
    low, high = jnp.array([-1.0, -2.0]), jnp.array([1.0, 2.0])
    net = MLP(2, 1, (16,), "tanh", key=jax.random.key(0))
    state, _ = mala.run(mala.init(jax.random.key(1), low, high, SMALL), jax.random.key(2), _net_density, net, low, high, SMALL)
    traced = len(_TRACES)
    assert traced >= 1
    for seed in range(3, 6):
        net = MLP(2, 1, (16,), "tanh", key=jax.random.key(seed))
        low, high = low - 0.1, high + 0.1
        cfg = dataclasses.replace(SMALL, temperature=0.01 * seed, target_acceptance=0.1 * seed)
        prev = state
        state, _ = mala.run(state, jax.random.key(seed), _net_density, net, low, high, cfg)
        # the transition rejects some chains: their cached logp must still be this net's (recomputed on entry)
        assert np.any(np.asarray(state.accepted) == np.asarray(prev.accepted))
        np.testing.assert_allclose(np.asarray(state.logp), np.asarray(jax.vmap(net)(state.s)[:, 0]), rtol=1e-5, atol=1e-6)
    assert len(_TRACES) == traced


def test_same_key_same_chains_other_key_other_chains():
    net = MLP(2, 1, (16,), "tanh", key=jax.random.key(0))
    box = ([-1.0, -1.0], [1.0, 1.0])
    start = mala.init(jax.random.key(1), *box, SMALL)
    assert np.array_equal(np.asarray(mala.init(jax.random.key(1), *box, SMALL).s), np.asarray(start.s))

    def chain(seed):
        state = start
        for k in jax.random.split(jax.random.key(seed), 10):
            state, _ = mala.run(state, k, _net_density, net, *box, SMALL)
        return state

    a, b, c = chain(7), chain(7), chain(8)
    for x, y in zip(a, b):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.s), np.asarray(c.s))


# --- reinit_outside, init and bad input ---------------------------------------------------------------------


def test_reinit_outside_redraws_only_the_unkept_chains():
    cfg = MalaConfig(chains=1000)
    low, high = np.array([0.0, -5.0]), np.array([1.0, 5.0])
    state = mala.init(jax.random.key(0), low, high, cfg)
    state = state._replace(
        step=jnp.where(jnp.arange(1000) % 3 == 0, 0.1, 0.001),
        logp=jnp.zeros(1000),
        accepted=jnp.full(1000, 5),
        proposed=jnp.full(1000, 9),
    )
    keep = np.asarray(state.s[:, 0]) < 0.5
    new_low, new_high = np.array([0.0, 0.0]), np.array([0.5, 1.0])
    out = mala.reinit_outside(state, jax.random.key(1), keep, new_low, new_high)
    s, s0 = np.asarray(out.s), np.asarray(state.s)
    assert np.array_equal(s[keep], s0[keep]) and np.array_equal(np.asarray(out.step)[keep], np.asarray(state.step)[keep])
    fresh = s[~keep]
    assert np.all((fresh >= new_low) & (fresh <= new_high)) and len(np.unique(fresh[:, 1])) == len(fresh)
    np.testing.assert_allclose(np.asarray(out.step)[~keep], np.exp(np.mean(np.log(np.asarray(state.step)))), rtol=1e-5)
    assert np.all(np.asarray(out.logp)[~keep] == -np.inf) and np.all(np.asarray(out.logp)[keep] == 0)
    assert np.all(np.asarray(out.proposed)[~keep] == 0) and np.all(np.asarray(out.accepted)[keep] == 5)


def test_init_fills_the_box_uniformly():
    cfg = MalaConfig(chains=N)
    state = mala.init(jax.random.key(0), [-1.0, 2.0], [3.0, 2.5], cfg)
    s = np.asarray(state.s)
    assert s.shape == (N, 2) and state.step.shape == (N,) and state.logp.shape == (N,)
    assert np.all((s >= [-1.0, 2.0]) & (s <= [3.0, 2.5]))
    assert np.all(np.abs(s.mean(0) - [1.0, 2.25]) < TOL * np.array([4.0, 0.5]) / np.sqrt(12 * N))
    assert np.all(np.asarray(state.step) == cfg.init_step) and int(state.proposed.sum()) == 0


def test_bad_input_raises_a_clear_error():
    with pytest.raises(BarraxError, match="chains=0"):
        mala.init(jax.random.key(0), [0.0], [1.0], MalaConfig(chains=0))
    with pytest.raises(BarraxError, match="temperature"):
        MalaConfig(temperature=0.0).validate()
    with pytest.raises(BarraxError, match="low < high"):
        mala.init(jax.random.key(0), [0.0, 1.0], [1.0, 1.0], MalaConfig(chains=4))
    state = mala.init(jax.random.key(0), [0.0, 0.0], [1.0, 1.0], MalaConfig(chains=4))
    with pytest.raises(BarraxError, match=r"shape \(2,\)"):
        mala.run(state, jax.random.key(0), _net_density, None, [0.0], [1.0], MalaConfig(chains=4, steps=1))
    with pytest.raises(BarraxError, match="steps"):
        mala.run(state, jax.random.key(0), _net_density, None, [0.0, 0.0], [1.0, 1.0], MalaConfig(chains=4), steps=-1)
    with pytest.raises(BarraxError, match="scalar"):
        mala.run(state, jax.random.key(0), lambda p, s: s, None, [0.0, 0.0], [1.0, 1.0], MalaConfig(chains=4, steps=1))
    with pytest.raises(BarraxError, match="keep_mask"):
        mala.reinit_outside(state, jax.random.key(0), np.ones(3, bool), [0.0, 0.0], [1.0, 1.0])
