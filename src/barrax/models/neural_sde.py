"""The soft-barrier generative model: a neural SDE `ds = G(s, a) dt + Sigma(s) dW` over the state.

Wang et al. (ICML'23), Section 3.2, model the unknown stochastic system as a discrete-time SDE (their Eq. 2)
`s(t+1) = G(s(t), pi(s(t))) + Sigma(s(t)) W(t)` with a drift net G and a diffusion net Sigma, and fit it by the maximum
likelihood of the observed states (Eq. 3): `L_g = -sum_t log P(s(t) | N(s_hat(t), Sigma(s_hat(t))))`, "the likelihood of
the observed s(t) under the normal distribution of the SDE representation". Rollouts of the policy through the model
are differentiated to train the policy and the barrier (Eqs. 4 and 5, Algorithm 1, lines 5 to 7).

Here G(s, a) is the continuous-time drift (state units per second) and Sigma(s) a positive diagonal (state units per
sqrt(second)), `floor + scale * softplus(net(s))`. Eq. 3 is read as the Gaussian transition density of one observed
step of `dt` seconds from the observed (s, a), with the action held:

    s' ~ N(m(s, a), dt * diag(Sigma(s))^2),    m = `substeps` explicit Euler steps of ds/dt = G(s, a) over dt.

With `substeps = 1` this is exactly the Euler-Maruyama density `N(s + G(s, a) dt, Sigma(s)^2 dt)`. With more substeps
the mean is the Euler flow of the drift, which is the Gaussian law of the `substeps`-step Euler-Maruyama solve used by
`step` to first order in dt, and exactly the structure of the repo's SDE envs (deterministic Euler substeps, then one
Euler-Maruyama increment drawn at the step's start state). One Euler step is not enough: on `sde2d` (dt = 0.06 s) the
secant (s' - s) / dt that a one-step fit recovers differs from the true drift by 7 % (s1) and 3.5 % (s2) RMS over
its state box, while the 10-substep Euler flow of the true drift is within 0.6 % and 0.3 % of the system's (60
substeps). Reading choices, against the letter of Eq. 3:

- s_hat(t) is the model's one-step prediction from the *observed* s(t-1) (teacher forcing), not a free-running
  synthetic process: the likelihood of one sampled process under another is a random quantity, not the likelihood
  of the data, and Lemma 2 (the paper's consistency argument) needs the transition density P_hat(s' | s).
- Sigma is evaluated at the observed start state s(t-1), where Euler-Maruyama evaluates it, not at s_hat(t).
- Sigma is a diagonal standard deviation per sqrt(second), so the covariance of one step is dt Sigma^2.

The original code (`wangyixu14/safe_unknown_control`) fits a torchsde *latent* SDE by its ELBO instead (a GRU encoder,
a posterior drift, a KL to the prior drift that carries the controller, a linear decoder); the paper's text describes
the state-space model implemented here.

`step` integrates one observed dt with Diffrax (`diffeqsolve`, `Euler` on a `MultiTerm` of an `ODETerm` and a
diagonal `ControlTerm`, Brownian motion from a `VirtualBrownianTree`: exact in law at every query time and safe to
differentiate through, unlike `UnsafeBrownianPath`); `rollout` scans it under a policy. The noise is reparametrised
(a function of the key only), so rollouts are differentiable with respect to the policy and the model parameters.
The Brownian tree costs several times a hand-written Euler-Maruyama scan (docs/design-decisions.md).
`fit` reads a fixed-capacity buffer and a traced fill size, so it compiles once per config and buffer shape.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, overload

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optax

from .._config import check_fields
from .._errors import BarraxError
from ..nn import ACTIVATIONS, MLP
from ._data import transitions


@dataclass(frozen=True)
class NeuralSDEConfig:
    """Neural SDE hyperparameters. Set `dt` from the system (`config_for(env)` does)."""

    drift_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the drift net G(s, a)."""
    diffusion_hidden: tuple[int, ...] = (32,)
    """Hidden widths of the diffusion net Sigma(s) (one positive output per state dimension)."""
    activation: str = "silu"
    """Hidden activation of both nets (one of `barrax.nn.ACTIVATIONS`); smooth, as the paper's Remark 1 asks."""
    diffusion_floor: float = 1e-2
    """Lower bound of every diagonal entry of Sigma(s), in state units per sqrt(second); keeps the likelihood finite
    on noiseless coordinates. A tiny floor lets those coordinates dominate the loss (on `sde2d`, 1e-3 instead of
    1e-2 raised the drift error on s2 from about 2 % to 3 %) and a large one adds spurious noise to rollouts (on the
    13-D rigid bodies 1e-2 of attitude noise moved the rocket's model 3 m off the system in 40 steps: the soft-barrier
    presets set it per system, see `soft_barrier.train.MODEL_FLOORS`)."""
    dt: float = 0.06
    """Seconds per observed transition: the system's `spec.dt` (the default is `sde2d`'s)."""
    substeps: int = 10
    """Euler(-Maruyama) substeps per observed transition, in the likelihood's mean and in `step` / `rollout`."""
    residual_normalised: bool = True
    """Drift = out_mean + out_std * net(normalised (s, a)), with the statistics of the observed rates (s' - s) / dt;
    False: the net outputs G in state units per second. Inputs are standardised either way."""
    learning_rate: float = 3e-3
    """Adam step size at the start of every `fit` call."""
    final_learning_rate: float = 3e-4
    """Adam step size at the end of every `fit` call (cosine decay over the call's `steps`; equal to
    `learning_rate` for a constant step). Restarts at each call, so refits keep learning."""
    batch_size: int = 256
    """Transitions per Adam step, drawn with replacement from the filled rows."""
    steps: int = 2000
    """Adam steps per `fit` call (one `lax.scan`)."""

    def validate(self) -> None:
        checks = {
            "drift_hidden": all(isinstance(w, int) and w >= 1 for w in self.drift_hidden),
            "diffusion_hidden": all(isinstance(w, int) and w >= 1 for w in self.diffusion_hidden),
            "activation": self.activation in ACTIVATIONS,
            "diffusion_floor": self.diffusion_floor > 0 and math.isfinite(self.diffusion_floor),
            "dt": self.dt > 0 and math.isfinite(self.dt),
            "substeps": isinstance(self.substeps, int) and self.substeps >= 1,
            "learning_rate": self.learning_rate > 0,
            "final_learning_rate": 0 <= self.final_learning_rate <= self.learning_rate,
            "batch_size": isinstance(self.batch_size, int) and self.batch_size >= 1,
            "steps": isinstance(self.steps, int) and self.steps >= 1,
        }
        allowed = {
            "drift_hidden": "positive integers",
            "diffusion_hidden": "positive integers",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "diffusion_floor": "> 0",
            "dt": "> 0 seconds",
            "substeps": "an integer >= 1",
            "learning_rate": "> 0",
            "final_learning_rate": "in [0, learning_rate]",
            "batch_size": "an integer >= 1",
            "steps": "an integer >= 1",
        }
        check_fields(self, "neural SDE", checks, allowed)


PRESETS: dict[str, NeuralSDEConfig] = {
    # The original's hidden width (128), Adam step (1e-3) and SDE iterations per outer epoch (300).
    "paper": NeuralSDEConfig(drift_hidden=(128, 128), diffusion_hidden=(128,), steps=300),
    "quick": NeuralSDEConfig(),
}


def config_for(env: Any, preset: str = "quick", **overrides: Any) -> NeuralSDEConfig:
    """The named preset with `dt` set to the system's `env.spec.dt`, then `overrides` applied."""
    if preset not in PRESETS:
        raise BarraxError(f"unknown neural SDE preset {preset!r}; allowed: {', '.join(sorted(PRESETS))}")
    try:
        cfg = dataclasses.replace(PRESETS[preset], dt=float(env.spec.dt), **overrides)
    except TypeError as e:
        raise BarraxError(f"bad neural SDE config override: {e}") from None
    cfg.validate()
    return cfg


class SDENormalizer(eqx.Module):
    """Standardisation statistics of the inputs `(s, a)` and of the observed rates `(s' - s) / dt` (not trained)."""

    in_mean: jax.Array
    in_std: jax.Array
    out_mean: jax.Array
    out_std: jax.Array


class NeuralSDE(eqx.Module):
    """Drift and diagonal diffusion nets, the data statistics they were fitted with, and the integration grid.

    All methods take one unbatched state (and action); `jax.vmap` them for batches.
    """

    drift_net: MLP
    diffusion_net: MLP
    norm: SDENormalizer
    obs_dim: int = eqx.field(static=True)
    act_dim: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    diffusion_floor: float = eqx.field(static=True)
    residual_normalised: bool = eqx.field(static=True)

    def drift(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """G(s, a), shape (obs_dim,), in state units per second."""
        s, a = _check_sa(self, s, a)
        return self._drift(s, a)

    def diffusion(self, s: jax.Array) -> jax.Array:
        """The diagonal of Sigma(s), shape (obs_dim,), every entry >= `diffusion_floor`, in state units per sqrt(s)."""
        s, _ = _check_sa(self, s, None)
        return self._diffusion(s)

    def predict(self, s: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Mean and standard deviation, each (obs_dim,), of the Gaussian transition density of one observed dt."""
        s, a = _check_sa(self, s, a)
        return self._flow(s, a), math.sqrt(self.dt) * self._diffusion(s)

    def log_prob(self, s: jax.Array, a: jax.Array, s_next: jax.Array) -> jax.Array:
        """log N(s_next; predict(s, a)), summed over state dimensions: minus one term of the paper's Eq. 3."""
        s, a = _check_sa(self, s, a)
        s_next, _ = _check_sa(self, s_next, None)
        return _gaussian_log_prob(s_next, self._flow(s, a), math.sqrt(self.dt) * self._diffusion(s))

    def step(self, key: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
        """A draw of the state one observed dt later: `substeps` Euler-Maruyama steps with Diffrax, action held."""
        s, a = _check_sa(self, s, a)
        return euler_maruyama(key, s, a, self._drift, self._diffusion, self.dt, self.substeps)

    def step_with_noise(self, s: jax.Array, a: jax.Array, z: jax.Array) -> jax.Array:
        """One observed dt driven by a given standard-normal z (obs_dim,): `mean + std * z` with (mean, std) =
        `predict(s, a)`, the fitted Gaussian transition of Eq. 3 (the Euler flow of the drift, then one
        Euler-Maruyama increment sqrt(dt) Sigma(s) z at the start state, as the systems' `step_with_noise`). It is
        `step`'s law to first order in dt; use it to drive the model and a system by the same increments."""
        s, a = _check_sa(self, s, a)
        return self._flow(s, a) + math.sqrt(self.dt) * self._diffusion(s) * jnp.asarray(z, jnp.float32)

    def rollout(self, key: jax.Array, s0: jax.Array, policy: Callable, params: Any, horizon: int) -> jax.Array:
        """States `(s0, s1, ..., s_horizon)`, shape (horizon + 1, obs_dim), under `a = policy(params, s)`.

        Differentiable with respect to `params` and to the model (the noise depends on `key` only); vmap over
        `key` and `s0` for many trajectories. An Equinox policy module `pi` goes in as `lambda p, s: p(s), pi`.
        """
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise BarraxError(f"horizon must be a Python int >= 1, got {horizon!r}")
        s0, _ = _check_sa(self, s0, None)
        _check_sa(self, s0, jax.eval_shape(policy, params, s0))

        def body(s, k):
            s_next = self.step(k, s, policy(params, s))
            return s_next, s_next

        _, states = jax.lax.scan(body, s0, jax.random.split(key, horizon))
        return jnp.concatenate([s0[None], states])

    def _drift(self, s: jax.Array, a: jax.Array) -> jax.Array:
        norm = jax.lax.stop_gradient(self.norm)
        raw = self.drift_net((jnp.concatenate([s, a]) - norm.in_mean) / norm.in_std)
        return norm.out_mean + norm.out_std * raw if self.residual_normalised else raw

    def _diffusion(self, s: jax.Array) -> jax.Array:
        # softplus(raw) = 1 explains all of the observed rates' spread as noise: out_std * sqrt(dt) per sqrt(second)
        norm = jax.lax.stop_gradient(self.norm)
        d = self.obs_dim
        scale = norm.out_std * math.sqrt(self.dt)
        return self.diffusion_floor + scale * jax.nn.softplus(self.diffusion_net((s - norm.in_mean[:d]) / norm.in_std[:d]))

    def _flow(self, s: jax.Array, a: jax.Array) -> jax.Array:
        h = self.dt / self.substeps
        return jax.lax.fori_loop(0, self.substeps, lambda _, x: x + h * self._drift(x, a), s)


class GaussianTransition(eqx.Module):
    """The model as the discrete-time SDE of the paper's Eq. 2: a step function `(key, s, a) -> s'` drawing
    s' = mean + std * z, z ~ N(0, I), with (mean, std) = `model.predict(s, a)` (`NeuralSDE.step_with_noise`).

    The law the model was fitted with (Eq. 3), and `step`'s law to first order in dt, without the Brownian tree,
    so several times faster than `step` for policy gradients and barrier fits (docs/design-decisions.md).
    """

    model: NeuralSDE

    def __call__(self, key: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
        return self.model.step_with_noise(s, a, jax.random.normal(key, (self.model.obs_dim,), jnp.float32))

    def step(self, key: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
        """The same as calling it."""
        return self(key, s, a)


def euler_maruyama(
    key: jax.Array,
    s: jax.Array,
    a: jax.Array,
    drift: Callable[[jax.Array, jax.Array], jax.Array],
    diffusion: Callable[[jax.Array], jax.Array],
    dt: float,
    substeps: int,
) -> jax.Array:
    """`ds = drift(s, a) dt + diag(diffusion(s)) dW` from `s` over `dt` seconds in `substeps` Euler-Maruyama steps.

    Solved with `diffrax.diffeqsolve` (Ito, `Euler` on a `MultiTerm`), the Brownian motion a `VirtualBrownianTree`
    on [0, dt] drawn from `key`. Works for any drift and diagonal diffusion, e.g. a system's true ones.
    """
    h = dt / substeps
    brownian = diffrax.VirtualBrownianTree(0.0, dt, tol=h / 2, shape=jax.ShapeDtypeStruct(s.shape, s.dtype), key=key)
    terms = diffrax.MultiTerm(
        diffrax.ODETerm(lambda t, y, args: args[0](y, args[2])),
        diffrax.ControlTerm(lambda t, y, args: lx.DiagonalLinearOperator(args[1](y)), brownian),
    )
    sol = diffrax.diffeqsolve(terms, diffrax.Euler(), 0.0, dt, h, s, args=(drift, diffusion, a), max_steps=substeps)
    assert sol.ys is not None  # diffeqsolve's default SaveAt(t1=True) saves the end state
    return sol.ys[-1]


def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: NeuralSDEConfig) -> NeuralSDE:
    """A fresh model (Equinox default initialisation) with identity normalisation."""
    cfg.validate()
    if isinstance(obs_dim, bool) or isinstance(act_dim, bool) or obs_dim < 1 or act_dim < 1:
        raise BarraxError(f"obs_dim and act_dim must be >= 1, got obs_dim={obs_dim}, act_dim={act_dim}")
    k_drift, k_diff = jax.random.split(key)
    drift_net = MLP(obs_dim + act_dim, obs_dim, cfg.drift_hidden, cfg.activation, key=k_drift)
    diffusion_net = MLP(obs_dim, obs_dim, cfg.diffusion_hidden, cfg.activation, key=k_diff)
    zeros_in, zeros_out = jnp.zeros(obs_dim + act_dim), jnp.zeros(obs_dim)
    norm = SDENormalizer(zeros_in, jnp.ones_like(zeros_in), zeros_out, jnp.ones_like(zeros_out))
    return NeuralSDE(
        drift_net,
        diffusion_net,
        norm,
        obs_dim,
        act_dim,
        float(cfg.dt),
        cfg.substeps,
        float(cfg.diffusion_floor),
        cfg.residual_normalised,
    )


def _trainable(model: NeuralSDE):
    return eqx.filter((model.drift_net, model.diffusion_net), eqx.is_inexact_array)


@eqx.filter_jit
def init_optimizer(model: NeuralSDE, cfg: NeuralSDEConfig) -> optax.OptState:
    """The Adam moments of the drift and diffusion nets, for `fit` (the step size is applied by `fit`)."""
    return optax.scale_by_adam().init(_trainable(model))


def nll(model: NeuralSDE, s: jax.Array, a: jax.Array, s_next: jax.Array) -> jax.Array:
    """The paper's Eq. 3 per transition: the mean of `-log_prob` over a batch of transitions (leading axis)."""
    return -jnp.mean(jax.vmap(model.log_prob)(s, a, s_next))


def fit(
    model: NeuralSDE,
    opt_state: optax.OptState,
    data: dict[str, jax.Array],
    size: int | jax.Array,
    key: jax.Array,
    cfg: NeuralSDEConfig,
) -> tuple[NeuralSDE, optax.OptState, dict[str, jax.Array]]:
    """`cfg.steps` Adam steps on Eq. 3 over the first `size` rows of `data` (`obs`, `action`, `next_obs`).

    The normalisation statistics are refitted from those rows first. Metrics on the last minibatch: `nll` (per
    transition, summed over state dimensions, in state units) and `mse` of the predicted mean. Pass a replay buffer
    as `buf.data, buf.size`; other keys are ignored. `dt`, `substeps`, the floor and the drift form are the model's;
    `cfg` must agree with them.
    """
    cfg.validate()
    built = (model.dt, model.substeps, model.diffusion_floor, model.residual_normalised)
    if built != (cfg.dt, cfg.substeps, cfg.diffusion_floor, cfg.residual_normalised):
        raise BarraxError(
            f"the model was built with (dt, substeps, diffusion_floor, residual_normalised)={built}, "
            f"but cfg has {(cfg.dt, cfg.substeps, cfg.diffusion_floor, cfg.residual_normalised)}"
        )
    data, size = transitions(data, size, model.obs_dim, model.act_dim)
    return fit_unchecked(model, opt_state, data, size, key, cfg)


@eqx.filter_jit
def fit_unchecked(model, opt_state, data, size, key, cfg):
    """`fit` without its argument checks, for a caller that checked them once before a loop of fits."""
    s, s_next = data["obs"].astype(jnp.float32), data["next_obs"].astype(jnp.float32)
    a = data["action"].astype(jnp.float32).reshape(s.shape[0], model.act_dim)
    model = eqx.tree_at(lambda m: m.norm, model, _fit_normalizer(s, a, s_next, size, model.dt))
    adam = optax.scale_by_adam()
    params, static = eqx.partition((model.drift_net, model.diffusion_net), eqx.is_inexact_array)

    def loss_fn(p, idx):
        m = eqx.tree_at(lambda x: (x.drift_net, x.diffusion_net), model, eqx.combine(p, static))
        return _loss(m, s[idx], a[idx], s_next[idx])

    def step(carry, xs):
        p, o = carry
        k, lr = xs
        idx = jax.random.randint(k, (cfg.batch_size,), 0, size)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(p, idx)
        updates, o = adam.update(grads, o, p)
        updates = jax.tree.map(lambda u: -lr * u, updates)
        return (eqx.apply_updates(p, updates), o), metrics

    xs = (jax.random.split(key, cfg.steps), _learning_rates(cfg))
    (params, opt_state), metrics = jax.lax.scan(step, (params, opt_state), xs)
    model = eqx.tree_at(lambda x: (x.drift_net, x.diffusion_net), model, eqx.combine(params, static))
    return model, opt_state, {name: v[-1] for name, v in metrics.items()}


def _learning_rates(cfg: NeuralSDEConfig) -> jax.Array:
    """The step size of each of a `fit` call's steps: cosine from `learning_rate` to `final_learning_rate`."""
    frac = jnp.arange(cfg.steps, dtype=jnp.float32) / max(cfg.steps - 1, 1)
    lo, hi = cfg.final_learning_rate, cfg.learning_rate
    return lo + (hi - lo) * 0.5 * (1 + jnp.cos(jnp.pi * frac))


def _loss(model, s, a, s_next):
    mean, std = jax.vmap(model.predict)(s, a)
    loss = -jnp.mean(jax.vmap(_gaussian_log_prob)(s_next, mean, std))
    return loss, {"nll": loss, "mse": jnp.mean((s_next - mean) ** 2)}


def _gaussian_log_prob(x, mean, std):
    z = (x - mean) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * math.log(2 * math.pi))


def _fit_normalizer(s, a, s_next, size, dt) -> SDENormalizer:
    mask = (jnp.arange(s.shape[0]) < size)[:, None]
    n = size.astype(jnp.float32)

    def stats(x):
        mean = jnp.sum(jnp.where(mask, x, 0.0), axis=0) / n
        std = jnp.sqrt(jnp.sum(jnp.where(mask, (x - mean) ** 2, 0.0), axis=0) / n)
        return mean, jnp.where(std < 1e-6, 1.0, std)  # a constant column is left unscaled

    in_mean, in_std = stats(jnp.concatenate([s, a], axis=-1))
    out_mean, out_std = stats((s_next - s) / dt)
    return SDENormalizer(in_mean, in_std, out_mean, out_std)


@overload
def _check_sa(model: NeuralSDE, s, a: None) -> tuple[jax.Array, None]: ...
@overload
def _check_sa(model: NeuralSDE, s, a: jax.ShapeDtypeStruct) -> tuple[jax.Array, jax.ShapeDtypeStruct]: ...
@overload
def _check_sa(model: NeuralSDE, s, a: Any) -> tuple[jax.Array, jax.Array]: ...
def _check_sa(model: NeuralSDE, s, a):
    s = jnp.asarray(s, jnp.float32)
    if s.shape != (model.obs_dim,):
        raise BarraxError(f"state has shape {s.shape}; expected ({model.obs_dim},) (one unbatched state; vmap for batches)")
    if a is None:
        return s, None
    shape = tuple(a.shape) if isinstance(a, jax.ShapeDtypeStruct) else jnp.shape(a)
    if shape != (model.act_dim,) and not (model.act_dim == 1 and shape == ()):
        raise BarraxError(f"action has shape {shape}; expected ({model.act_dim},) (one unbatched action)")
    if isinstance(a, jax.ShapeDtypeStruct):
        return s, a
    return s, jnp.asarray(a, jnp.float32).reshape(model.act_dim)
