"""The CRABS dynamics model: an ensemble of probabilistic (diagonal-Gaussian) residual networks.

Each member predicts `N(mean, diag(std^2))` for the next state; CRABS uses the K means as a coarse confidence
region (paper section 4.3). Members have stacked parameters (built with `eqx.filter_vmap`), are evaluated vmapped
and are trained with independent minibatches and optimiser states. `fit` reads a fixed-capacity buffer and a
traced fill size, so it compiles once per config and buffer shape however full the buffer is.

Gated members follow the original's `GatedTransitionModel`: a sigmoid gate net outputs a reset gate `r` and an
update gate `u`; the main net sees `(r * s_n, a_n)` and returns a residual `delta` and a raw log-std, and
`mean = s + u * delta`. Inputs `(s, a)` and residual targets `s' - s` are standardised with statistics refitted
from the data at every `fit` call (the original never fitted its normaliser); `delta` is de-standardised before
the gate, so `u = 0` means "no change". The loss per member is the diagonal-Gaussian NLL summed over state
dimensions (mean over the batch) plus `coef * sum(max_logstd - min_logstd)`; the original takes means over
dimensions in both terms, which only rescales the loss by `obs_dim`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields
from .._errors import BarraxError
from ..nn import MLP
from ._data import transitions


@dataclass(frozen=True)
class EnsembleConfig:
    """Ensemble hyperparameters (defaults: the original CRABS code, `safe/transition_model.py` and `ensemble.py`)."""

    members: int = 5
    """Ensemble size K."""
    hidden: tuple[int, ...] = (256, 256, 256, 256)
    """Hidden widths of each member's main net (SiLU)."""
    gated: bool = True
    """Gate the residual with a reset/update gate net (the original's GatedTransitionModel); False: mean = s + delta."""
    gate_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the gate net (SiLU, sigmoid output); unused if not `gated`."""
    max_logstd_init: float = 0.5
    """Initial learned upper soft bound of the log-std (in standardised target units)."""
    min_logstd_init: float = -10.0
    """Initial learned lower soft bound of the log-std (in standardised target units)."""
    logstd_bound_coef: float = 0.001
    """Weight of the penalty `sum(max_logstd - min_logstd)` that tightens the learned bounds."""
    learning_rate: float = 1e-3
    """Adam step size."""
    weight_decay: float = 1e-4
    """L2 coefficient added to the clipped gradient before Adam (torch `Adam(weight_decay=...)`, not AdamW), on all
    trainable arrays, the log-std bounds included, as in the original."""
    max_grad_norm: float = 10.0
    """Clip each member's gradient to this norm (the original clips all members' gradients jointly)."""
    batch_size: int = 256
    """Transitions per member per step, drawn with replacement (each member its own; the original shares one)."""
    steps: int = 1000
    """Gradient steps per `fit` call (the original's iterations per epoch)."""
    nll_beta: float = 0.0
    """beta-NLL (Seitzer et al., 2022): each dimension's NLL term is weighted by stop_gradient(std^(2 beta)), so the
    mean's gradient scales as 1/std^(2 - 2 beta). 0 is the plain NLL (the original). With it a member can settle on a
    large std for a dimension it fits badly, which then slows its mean's learning by 1/std^2: on cartpole-move's
    initial data one of five members kept 20-30 % errors in theta's step (std 2.3e-3 against the others' 4e-5-1.2e-4),
    and every certificate check takes the worst member."""

    def validate(self) -> None:
        checks = {
            "members": self.members >= 1,
            "hidden": all(w >= 1 for w in self.hidden),
            "gate_hidden": all(w >= 1 for w in self.gate_hidden),
            "min_logstd_init": self.min_logstd_init < self.max_logstd_init,
            "logstd_bound_coef": self.logstd_bound_coef >= 0,
            "learning_rate": self.learning_rate > 0,
            "weight_decay": self.weight_decay >= 0,
            "max_grad_norm": self.max_grad_norm > 0,
            "batch_size": self.batch_size >= 1,
            "steps": self.steps >= 1,
            "nll_beta": 0 <= self.nll_beta <= 1,
        }
        allowed = {
            "members": "an integer >= 1",
            "hidden": "widths >= 1",
            "gate_hidden": "widths >= 1",
            "min_logstd_init": "< max_logstd_init",
            "logstd_bound_coef": ">= 0",
            "weight_decay": ">= 0",
            "batch_size": "an integer >= 1",
            "steps": "an integer >= 1",
            "nll_beta": "in [0, 1]",
        }
        check_fields(self, "ensemble", checks, allowed)


PRESETS: dict[str, EnsembleConfig] = {
    "paper": EnsembleConfig(),
    "quick": EnsembleConfig(hidden=(128, 128), gate_hidden=(64, 64), steps=500),
}


class Normalizer(eqx.Module):
    """Standardisation statistics of the inputs `(s, a)` and of the residual targets `s' - s` (not trained)."""

    in_mean: jax.Array
    in_std: jax.Array
    out_mean: jax.Array
    out_std: jax.Array


class _Member(eqx.Module):
    net: MLP
    gate: MLP | None
    max_logstd: jax.Array
    min_logstd: jax.Array

    def __init__(self, key: jax.Array, obs_dim: int, act_dim: int, cfg: EnsembleConfig):
        k_net, k_gate = jax.random.split(key)
        self.net = MLP(obs_dim + act_dim, 2 * obs_dim, cfg.hidden, "silu", key=k_net)
        self.gate = MLP(obs_dim + act_dim, 2 * obs_dim, cfg.gate_hidden, "silu", key=k_gate) if cfg.gated else None
        self.max_logstd = jnp.full((obs_dim,), cfg.max_logstd_init, jnp.float32)
        self.min_logstd = jnp.full((obs_dim,), cfg.min_logstd_init, jnp.float32)

    def __call__(self, s: jax.Array, a: jax.Array, norm: Normalizer) -> tuple[jax.Array, jax.Array]:
        """Next-state mean and standardised log-std for one unbatched (s, a)."""
        d = s.shape[0]
        x = (jnp.concatenate([s, a]) - norm.in_mean) / norm.in_std
        if self.gate is None:
            update = 1.0
        else:
            reset, update = jnp.split(jax.nn.sigmoid(self.gate(x)), 2)
            x = jnp.concatenate([reset * x[:d], x[d:]])
        delta, logstd = jnp.split(self.net(x), 2)
        mean = s + update * (norm.out_mean + norm.out_std * delta)
        # PETS soft clamp into the learned [min_logstd, max_logstd]
        logstd = self.max_logstd - jax.nn.softplus(self.max_logstd - logstd)
        logstd = self.min_logstd + jax.nn.softplus(logstd - self.min_logstd)
        return mean, logstd


class Ensemble(eqx.Module):
    """K probabilistic dynamics models with stacked parameters, and the data statistics they were fitted with."""

    members: _Member
    norm: Normalizer
    obs_dim: int = eqx.field(static=True)
    act_dim: int = eqx.field(static=True)

    @property
    def n_members(self) -> int:
        """The number of members K."""
        return self.members.max_logstd.shape[0]

    def _heads(self, s: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:
        s, a = _check_sa(self, s, a)
        norm = jax.lax.stop_gradient(self.norm)
        return eqx.filter_vmap(lambda m: m(s, a, norm))(self.members)

    def means(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """Every member's predicted next-state mean for one unbatched (s, a), shape (K, obs_dim)."""
        return self._heads(s, a)[0]

    def predict(self, s: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Every member's next-state mean and standard deviation, each of shape (K, obs_dim)."""
        mean, logstd = self._heads(s, a)
        return mean, jnp.exp(logstd) * jax.lax.stop_gradient(self.norm.out_std)

    def sample(self, key: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
        """One next state, shape (obs_dim,): a draw from the Gaussian of a uniformly chosen member.

        The original's model rollouts use the chosen member's mean instead: `means(s, a)[i]`.
        """
        k_member, k_noise = jax.random.split(key)
        mean, std = self.predict(s, a)
        i = jax.random.randint(k_member, (), 0, self.n_members)
        return mean[i] + std[i] * jax.random.normal(k_noise, (self.obs_dim,), mean.dtype)


def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: EnsembleConfig) -> Ensemble:
    """A fresh ensemble of `cfg.members` independently initialised members, with identity normalisation."""
    cfg.validate()
    if obs_dim < 1 or act_dim < 1:
        raise BarraxError(f"obs_dim and act_dim must be >= 1, got obs_dim={obs_dim}, act_dim={act_dim}")
    members = _init_members(key, obs_dim, act_dim, cfg)
    zeros_in, zeros_out = jnp.zeros(obs_dim + act_dim), jnp.zeros(obs_dim)
    norm = Normalizer(zeros_in, jnp.ones_like(zeros_in), zeros_out, jnp.ones_like(zeros_out))
    return Ensemble(members, norm, obs_dim, act_dim)


@eqx.filter_jit
def _init_members(key: jax.Array, obs_dim: int, act_dim: int, cfg: EnsembleConfig) -> _Member:
    # Built with a placeholder key (its draws are dead code that XLA removes), then redrawn with one random call:
    # compiling one draw per weight array took seconds on CPU, most of a test's time.
    make = lambda k: _redraw_linears(_Member(jax.random.key(0), obs_dim, act_dim, cfg), k)
    return eqx.filter_vmap(make)(jax.random.split(key, cfg.members))


def _redraw_linears(module, key: jax.Array):
    """Every Linear's weight and bias redrawn from U(+-1/sqrt(fan_in)), the Equinox and torch default."""
    is_linear = lambda x: isinstance(x, eqx.nn.Linear)
    linears = lambda m: [x for x in jax.tree.leaves(m, is_leaf=is_linear) if is_linear(x)]
    old = linears(module)
    sizes = [lin.weight.size + lin.bias.size for lin in old]
    draws = jnp.split(jax.random.uniform(key, (sum(sizes),), minval=-1.0, maxval=1.0), np.cumsum(sizes)[:-1])
    new = []
    for lin, u in zip(old, draws):
        lim = 1.0 / math.sqrt(lin.in_features)
        weight, bias = lim * u[: lin.weight.size].reshape(lin.weight.shape), lim * u[lin.weight.size :]
        new.append(eqx.tree_at(lambda x: (x.weight, x.bias), lin, (weight, bias)))
    return eqx.tree_at(linears, module, new)


def _optimizer(cfg: EnsembleConfig) -> optax.GradientTransformation:
    # Clip, then coupled L2, then Adam: the order of torch's clip_grad_norm_ + Adam(weight_decay=...).
    return optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.add_decayed_weights(cfg.weight_decay),
        optax.adam(cfg.learning_rate),
    )


@eqx.filter_jit
def init_optimizer(ensemble: Ensemble, cfg: EnsembleConfig) -> optax.OptState:
    """Per-member optimiser states (stacked along the member axis) for `fit`."""
    return jax.vmap(_optimizer(cfg).init)(eqx.filter(ensemble.members, eqx.is_array))


def fit(
    ensemble: Ensemble,
    opt_state: optax.OptState,
    data: dict[str, jax.Array],
    size: int | jax.Array,
    key: jax.Array,
    cfg: EnsembleConfig,
) -> tuple[Ensemble, optax.OptState, dict[str, jax.Array]]:
    """`cfg.steps` Adam steps on the Gaussian NLL of the first `size` rows of `data` (`obs`, `action`, `next_obs`).

    The normalisation statistics are refitted from those rows first. Metrics, means over members on the last
    minibatch: `loss` (the objective, in standardised units), `nll` (per transition, summed over state dimensions)
    and `mse` of the means, both in state units. Pass a replay buffer as `buf.data, buf.size`; other keys are ignored.
    """
    cfg.validate()
    if ensemble.n_members != cfg.members:
        raise BarraxError(f"the ensemble has {ensemble.n_members} members but cfg.members={cfg.members}")
    data, size = transitions(data, size, ensemble.obs_dim, ensemble.act_dim)
    return _fit(ensemble, opt_state, data, size, key, cfg)


@eqx.filter_jit
def _fit(ensemble, opt_state, data, size, key, cfg):
    s, s_next = data["obs"].astype(jnp.float32), data["next_obs"].astype(jnp.float32)
    a = data["action"].astype(jnp.float32).reshape(s.shape[0], ensemble.act_dim)
    norm = _fit_normalizer(s, a, s_next, size)
    optimizer = _optimizer(cfg)
    params, static = eqx.partition(ensemble.members, eqx.is_array)

    def member_step(p, o, idx):
        grads, metrics = jax.grad(_loss, has_aux=True)(p, static, norm, s[idx], a[idx], s_next[idx], cfg)
        updates, o = optimizer.update(grads, o, p)
        return eqx.apply_updates(p, updates), o, metrics

    def step(carry, k):
        p, o = carry
        idx = jax.random.randint(k, (cfg.members, cfg.batch_size), 0, size)  # one bootstrap per member
        p, o, metrics = jax.vmap(member_step)(p, o, idx)
        return (p, o), metrics

    (params, opt_state), metrics = jax.lax.scan(step, (params, opt_state), jax.random.split(key, cfg.steps))
    members = eqx.combine(params, static)
    metrics = {name: jnp.mean(v[-1]) for name, v in metrics.items()}
    return Ensemble(members, norm, ensemble.obs_dim, ensemble.act_dim), opt_state, metrics


def _loss(params, static, norm, s, a, s_next, cfg):
    member = eqx.combine(params, static)
    mean, logstd = jax.vmap(member, in_axes=(0, 0, None))(s, a, norm)
    # NLL of the target standardised by out_std: the state-unit NLL minus the constant sum(log out_std)
    z = (s_next - mean) / norm.out_std
    nll, objective = _gaussian_nll(z, logstd, cfg.nll_beta)
    loss = objective + cfg.logstd_bound_coef * jnp.sum(member.max_logstd - member.min_logstd)
    metrics = {
        "loss": loss,
        "nll": nll + jnp.sum(jnp.log(norm.out_std)),
        "mse": jnp.mean((s_next - mean) ** 2),
    }
    return loss, metrics


def _gaussian_nll(z: jax.Array, logstd: jax.Array, beta: float) -> tuple[jax.Array, jax.Array]:
    """(NLL, the beta-NLL objective) of standardised errors `z` (batch, d) under log-stds `logstd`: both are batch
    means of per-dimension sums, the objective's terms weighted by stop_gradient(std^(2 beta))."""
    terms = 0.5 * (z * jnp.exp(-logstd)) ** 2 + logstd + 0.5 * math.log(2 * math.pi)
    weight = jax.lax.stop_gradient(jnp.exp(2 * beta * logstd)) if beta else 1.0
    return jnp.mean(jnp.sum(terms, axis=-1)), jnp.mean(jnp.sum(weight * terms, axis=-1))


def _fit_normalizer(s, a, s_next, size) -> Normalizer:
    mask = (jnp.arange(s.shape[0]) < size)[:, None]
    n = size.astype(jnp.float32)

    def stats(x):
        mean = jnp.sum(jnp.where(mask, x, 0.0), axis=0) / n
        std = jnp.sqrt(jnp.sum(jnp.where(mask, (x - mean) ** 2, 0.0), axis=0) / n)
        return mean, jnp.where(std < 1e-6, 1.0, std)  # a constant column is left unscaled

    in_mean, in_std = stats(jnp.concatenate([s, a], axis=-1))
    out_mean, out_std = stats(s_next - s)
    return Normalizer(in_mean, in_std, out_mean, out_std)


def _check_sa(ensemble: Ensemble, s: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:
    s, a = jnp.asarray(s, jnp.float32), jnp.asarray(a, jnp.float32)
    if s.shape != (ensemble.obs_dim,):
        raise BarraxError(f"state has shape {s.shape}; expected ({ensemble.obs_dim},) (one unbatched state; vmap for batches)")
    if a.shape != (ensemble.act_dim,) and not (ensemble.act_dim == 1 and a.shape == ()):
        raise BarraxError(f"action has shape {a.shape}; expected ({ensemble.act_dim},) (one unbatched action)")
    return s, a.reshape(ensemble.act_dim)
