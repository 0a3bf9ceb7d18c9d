"""Metropolis-adjusted Langevin (MALA) population sampler: the CRABS adversarial candidates s* (paper Sec. 3, App. D).

A population of independent chains samples the **target density**

    pi(s) ∝ exp(log_density(params, s) / temperature)   for s in the box [low, high],   pi(s) = 0 outside it.

So `temperature` divides the caller's log density (the original's exp(hard_obj / T), T = 0.03): T = 1 samples
exp(log_density) itself, a small T concentrates the chains on the maxima. CRABS passes its `hard_obj`
(u + eps inside the certified set, h - 1000 outside) as `log_density`.

Coordinates. Chains move in the box-normalised z = 2 (s - low) / (high - low) - 1, in [-1, 1]^d, the original's
`StateBox` coordinates, so one scalar step size per chain fits coordinates of very different units and
`init_step = 0.01` means what it meant there. The map is affine, so its Jacobian is a constant and the
z-chain's stationary law, mapped back, is exactly pi. States are stored and returned in s coordinates.

One transition (per chain, step size tau, f(z) = log_density(params, s(z)) / temperature, g = grad f):

    z' = z + tau g(z) + sqrt(2 tau) xi,   xi ~ N(0, I)
    log alpha = f(z') - f(z) + log q(z | z') - log q(z' | z),   log q(b | a) = -|b - a - tau g(a)|^2 / (4 tau)
    accept with probability min(1, alpha); s' outside [low, high] or f(z') non-finite (NaN, +-inf): reject.

A non-finite gradient is replaced by 0 (a fixed function of the state, so the proposal-density correction stays
exact; the move is then a random-walk step). A chain whose *current* state is invalid (log density NaN or +-inf,
or outside the box, e.g. after the box shrank) has pi = 0 there, so it moves to its first valid proposal and its
step size is not adapted until then. Cached values are never trusted across calls: `run` re-evaluates the log
density at every chain on entry, so new `params` (new network weights) take effect at once.

Step sizes adapt per chain, tau <- clip(tau (1 + adapt_rate (min(1, alpha) - target_acceptance)), min_step,
max_step), with the original's 0.574 target (the Rao-Blackwellised min(1, alpha), not the 0/1 outcome).
Adapting a chain's step to where the chain is makes the population biased: on the tests' two-mode mixture
(modes of widths 0.25 and 0.5) the narrow mode holds 0.40 of the chains instead of 0.35 while adapting (about
10 standard errors of 10,000 chains); on a unimodal truncated Gaussian no bias is measurable. With
`adapt_rate = 0` the kernel is exactly pi-invariant, so for samples rather than candidates: adapt, then freeze.

Differences from the original `SLangevinOptimizer.step` (run/main.py in roosephu/crabs, OmniSafe's port):
its forward proposal log-density is -|xi|^2 where the Gaussian gives -|xi|^2 / 2, so its acceptance ratio is not
the Metropolis-Hastings one; here it is. Its "projection back" Adam steps and resampling of failing chains
are left to the caller (see `reinit_outside`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.core  # for jax.core.Tracer: type checkers do not see `import jax` bind the submodule
import jax.numpy as jnp
import numpy as np

from .._config import check_fields
from .._errors import BarraxError


@dataclass(frozen=True)
class MalaConfig:
    """The MALA population; the defaults are the paper's (original `opt_s` config)."""

    chains: int = 10_000
    """Number of chains (candidate states) drawn by `init`."""
    temperature: float = 0.03
    """T in the target exp(log_density / T): the log density is divided by it (smaller: sharper, nearer the maxima)."""
    init_step: float = 0.01
    """Initial Langevin step size tau in the normalised coordinates z in [-1, 1]^d (the proposal std is sqrt(2 tau))."""
    target_acceptance: float = 0.574
    """Acceptance probability the per-chain step size is adapted towards (0.574: optimal for MALA in high d)."""
    adapt_rate: float = 0.01
    """Per transition tau <- tau (1 + adapt_rate (acceptance probability - target)); 0 freezes the step sizes."""
    steps: int = 2000
    """Transitions per `run` call unless `steps` is given (the paper: 2000 per epoch)."""
    min_step: float = 1e-6
    """Lower clamp of tau (z units): a chain stuck on rejections keeps a usable step."""
    max_step: float = 1.0
    """Upper clamp of tau (z units; sqrt(2) proposal std, already the box's half-width scale)."""

    def validate(self) -> None:
        checks = {
            "chains": self.chains >= 1,
            "temperature": self.temperature > 0 and np.isfinite(self.temperature),
            "init_step": self.min_step <= self.init_step <= self.max_step,
            "target_acceptance": 0 < self.target_acceptance < 1,
            "adapt_rate": 0 <= self.adapt_rate < 1,
            "steps": self.steps >= 0,
            "min_step": self.min_step > 0,
            "max_step": self.max_step >= self.min_step and np.isfinite(self.max_step),
        }
        allowed = {
            "chains": ">= 1",
            "temperature": "> 0 and finite",
            "init_step": "in [min_step, max_step]",
            "target_acceptance": "in (0, 1)",
            "adapt_rate": "in [0, 1)",
            "steps": ">= 0",
            "min_step": "> 0",
            "max_step": ">= min_step and finite",
        }
        check_fields(self, "MALA", checks, allowed)


PRESETS: dict[str, MalaConfig] = {
    "paper": MalaConfig(),
    "quick": MalaConfig(chains=2000, steps=500),
}


class MalaState(NamedTuple):
    """The chain population (a pytree; every field has the chains on axis 0)."""

    s: jax.Array
    """(chains, d) current states in s coordinates; a chain only ever moves to states inside the box of that `run`."""
    step: jax.Array
    """(chains,) per-chain step size tau in z units."""
    logp: jax.Array
    """(chains,) log_density(params, s), not divided by the temperature, as of the end of the last `run`;
    -inf for chains `init`/`reinit_outside` drew and `run` has not seen. `run` recomputes it on entry."""
    accepted: jax.Array
    """(chains,) int32: accepted proposals since the chain was (re)drawn."""
    proposed: jax.Array
    """(chains,) int32: transitions since the chain was (re)drawn."""

    @property
    def acceptance(self) -> jax.Array:
        """(chains,) running acceptance fraction of each chain (0 before its first transition)."""
        return self.accepted / jnp.maximum(self.proposed, 1)


class MalaStats(NamedTuple):
    """Summary of one `run` call."""

    acceptance: jax.Array
    """Fraction of accepted proposals over all chains and transitions of the call."""
    step: jax.Array
    """Mean step size tau (z units) over the chains at the end of the call."""
    valid: jax.Array
    """Fraction of chains at the end whose log density is finite (and which are inside the box)."""


class _Knobs(NamedTuple):
    """The numeric config as traced scalars: new values (an annealed temperature, a frozen step) do not retrace."""

    inv_temperature: jax.Array
    target_acceptance: jax.Array
    adapt_rate: jax.Array
    min_step: jax.Array
    max_step: jax.Array
    target_weight: jax.Array
    """1; 0 only in the tests' deliberately broken ULA."""
    correction_weight: jax.Array
    """1 (the Metropolis-Hastings proposal-density ratio); 0 only in the tests' deliberately broken samplers."""


_RULES = {"mala": (1.0, 1.0), "no_correction": (1.0, 0.0), "unadjusted": (0.0, 0.0)}


def _knobs(cfg: MalaConfig, rule: str = "mala") -> _Knobs:
    """Traced knobs of `cfg`; `rule` other than "mala" exists only so the tests can show their checks catch a
    wrong sampler: "no_correction" treats the drifted proposal as symmetric, "unadjusted" is ULA (no MH test)."""
    weights = _RULES[rule]
    f = lambda x: jnp.asarray(x, jnp.float32)
    return _Knobs(
        f(1.0 / cfg.temperature), f(cfg.target_acceptance), f(cfg.adapt_rate), f(cfg.min_step), f(cfg.max_step), *map(f, weights)
    )


def _box(low, high, d: int | None = None) -> tuple[jax.Array, jax.Array]:
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    if low.ndim != 1 or low.shape != high.shape or (d is not None and low.shape[0] != d):
        want = f"({d},)" if d is not None else "(d,)"
        raise BarraxError(f"box low and high must both have shape {want}, got {low.shape} and {high.shape}")
    if not isinstance(low, jax.core.Tracer) and not isinstance(high, jax.core.Tracer):
        lo, hi = np.asarray(low), np.asarray(high)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise BarraxError(f"box needs finite low < high in every coordinate, got low={lo.tolist()} high={hi.tolist()}")
    return low, high


def _uniform(key: jax.Array, n: int, low: jax.Array, high: jax.Array) -> jax.Array:
    u = jax.random.uniform(key, (n, low.shape[0]))
    return jnp.clip(low + (high - low) * u, low, high)


def init(key: jax.Array, low, high, cfg: MalaConfig) -> MalaState:
    """`cfg.chains` chains drawn uniformly in the box [low, high] (arrays of shape (d,)), step sizes `cfg.init_step`."""
    cfg.validate()
    low, high = _box(low, high)
    n = cfg.chains
    return MalaState(
        s=_uniform(key, n, low, high),
        step=jnp.full((n,), cfg.init_step, jnp.float32),
        logp=jnp.full((n,), -jnp.inf, jnp.float32),
        accepted=jnp.zeros((n,), jnp.int32),
        proposed=jnp.zeros((n,), jnp.int32),
    )


@eqx.filter_jit
def _reinit_outside(state: MalaState, key: jax.Array, keep_mask: jax.Array, low, high, fresh=None) -> MalaState:
    n = state.s.shape[0]
    fresh = _uniform(key, n, low, high) if fresh is None else fresh
    typical = jnp.exp(jnp.mean(jnp.log(state.step)))
    return MalaState(
        s=jnp.where(keep_mask[:, None], state.s, fresh),
        step=jnp.where(keep_mask, state.step, typical),
        logp=jnp.where(keep_mask, state.logp, -jnp.inf),
        accepted=jnp.where(keep_mask, state.accepted, 0),
        proposed=jnp.where(keep_mask, state.proposed, 0),
    )


def reinit_outside(state: MalaState, key: jax.Array, keep_mask, low, high, fresh=None) -> MalaState:
    """Re-draw the chains where `keep_mask` (chains,) is False uniformly in the box [low, high] (or at the states
    `fresh` (chains, d), e.g. drawn by the caller from a region of interest); keep the others.

    Re-drawn chains get the population's geometric-mean step size, logp -inf (not yet evaluated) and zeroed
    counts. CRABS calls it after resetting its state box, e.g. with `keep_mask` = "inside the new box".
    """
    low, high = _box(low, high, state.s.shape[1])
    keep_mask = jnp.asarray(keep_mask, bool)
    if keep_mask.shape != state.step.shape:
        raise BarraxError(f"keep_mask must have shape {state.step.shape} (one flag per chain), got {keep_mask.shape}")
    if fresh is not None:
        fresh = jnp.asarray(fresh, jnp.float32)
        if fresh.shape != state.s.shape:
            raise BarraxError(f"fresh states must have the chains' shape {state.s.shape}, got {fresh.shape}")
    return _reinit_outside(state, key, keep_mask, low, high, fresh)


def _density(log_density: Callable, params: Any, low: jax.Array, high: jax.Array) -> Callable:
    """z -> (log_density(params, s(z)), grad_z of it, s(z)) for one chain, with the gradient's non-finite entries zeroed."""
    centre, half = (high + low) / 2, (high - low) / 2

    def logp(z):
        out = jnp.asarray(log_density(params, centre + half * z))
        if out.shape != ():
            raise BarraxError(f"log_density(params, s) must return a scalar for one state s, got shape {out.shape}")
        return out.astype(jnp.float32)

    def value_grad(z):
        value, grad = jax.value_and_grad(logp)(z)
        return value, jnp.where(jnp.isfinite(grad), grad, 0.0), centre + half * z

    return value_grad


@eqx.filter_jit
def _run(
    state: MalaState,
    key: jax.Array,
    log_density: Callable,
    params: Any,
    low: jax.Array,
    high: jax.Array,
    knobs: _Knobs,
    steps: int,
) -> tuple[MalaState, MalaStats]:
    value_grad = jax.vmap(_density(log_density, params, low, high))
    centre, half = (high + low) / 2, (high - low) / 2
    inv_t = knobs.inv_temperature
    n, d = state.s.shape

    def in_box(s):
        return jnp.all((s >= low) & (s <= high), axis=-1)

    def valid_of(s, logp):
        return jnp.isfinite(logp) & in_box(s)

    z0 = (state.s - centre) / half
    logp0, grad0, _ = value_grad(z0)

    def transition(carry, k):
        s, logp, grad, tau, accepted, proposed = carry
        k_xi, k_u = jax.random.split(k)
        xi = jax.random.normal(k_xi, (n, d))
        z = (s - centre) / half
        g = grad * inv_t
        zp = z + tau[:, None] * g + jnp.sqrt(2 * tau)[:, None] * xi
        logp_p, grad_p, s_p = value_grad(zp)
        ok_p = valid_of(s_p, logp_p)
        valid = valid_of(s, logp)
        log_fwd = -0.5 * jnp.sum(xi**2, axis=-1)  # log q(z'|z): |z' - z - tau g(z)|^2 / (4 tau) = |xi|^2 / 2
        log_bwd = -jnp.sum((z - zp - tau[:, None] * grad_p * inv_t) ** 2, axis=-1) / (4 * tau)
        log_alpha = knobs.target_weight * (logp_p - logp) * inv_t + knobs.correction_weight * (log_bwd - log_fwd)
        log_alpha = jnp.where(valid, log_alpha, jnp.inf)  # from pi = 0, any valid proposal is accepted
        log_alpha = jnp.where(ok_p, log_alpha, -jnp.inf)
        alpha = jnp.exp(jnp.minimum(log_alpha, 0.0))
        alpha = jnp.where(jnp.isnan(alpha), 0.0, alpha)
        accept = jax.random.uniform(k_u, (n,)) < alpha
        adapted = jnp.clip(tau * (1 + knobs.adapt_rate * (alpha - knobs.target_acceptance)), knobs.min_step, knobs.max_step)
        tau = jnp.where(valid, adapted, tau)
        s = jnp.where(accept[:, None], s_p, s)
        logp = jnp.where(accept, logp_p, logp)
        grad = jnp.where(accept[:, None], grad_p, grad)
        carry = (s, logp, grad, tau, accepted + accept, proposed + 1)
        return carry, jnp.mean(accept)

    carry = (state.s, logp0, grad0, state.step, state.accepted, state.proposed)
    (s, logp, _, tau, accepted, proposed), acc = jax.lax.scan(transition, carry, jax.random.split(key, steps))
    stats = MalaStats(
        acceptance=jnp.sum(acc) / max(steps, 1),
        step=jnp.mean(tau),
        valid=jnp.mean(valid_of(s, logp)),
    )
    return MalaState(s, tau, logp, accepted, proposed), stats


def run(
    state: MalaState,
    key: jax.Array,
    log_density: Callable[[Any, jax.Array], jax.Array],
    params: Any,
    low,
    high,
    cfg: MalaConfig,
    steps: int | None = None,
) -> tuple[MalaState, MalaStats]:
    """`steps` (default `cfg.steps`) MALA transitions of every chain, as one jitted `lax.scan` vmapped over chains.

    `log_density(params, s) -> scalar` for one state s of shape (d,); the target is exp(log_density / T) on
    [low, high] (module docstring). Pass the networks as `params` (a pytree of arrays): they are traced, so new
    weights reuse the compiled code. `log_density` itself is static: pass the same function object every call
    (a module-level function, not a fresh lambda), or an Equinox module / `jax.tree_util.Partial`, whose arrays
    are traced as well. It compiles once per (log_density, steps, shapes and params structure): new params, a
    new box and new numeric config values (e.g. an annealed temperature) reuse the compiled code. `steps = 0`
    only re-evaluates `logp` for the given params.
    """
    cfg.validate()
    steps = cfg.steps if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise BarraxError(f"steps must be a non-negative integer, got {steps!r}")
    if state.s.ndim != 2:
        raise BarraxError(f"state.s must have shape (chains, d), got {state.s.shape}")
    low, high = _box(low, high, state.s.shape[1])
    return _run(state, key, log_density, params, low, high, _knobs(cfg), int(steps))
