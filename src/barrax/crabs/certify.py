"""Algorithm 1: learn a barrier certificate h for a fixed policy under the model's confidence region.

Each iteration moves every MALA chain one step towards large U(s, pi(s), h) inside C_h, then, if a chain is a
counterexample, takes one Adam step on `adversarial.barrier_loss` (Equation 4 over the chains' counterexamples +
Reg(phi; h_ref)); a clean iteration leaves h unchanged, as in the original code. As the original
code does, h is accepted once no chain finds a counterexample for `success_iters` iterations in a row, after
which the chains are re-drawn uniformly and must stay clean for `confirm_iters` more iterations (training goes on
meanwhile; a counterexample sends it back to the first phase). Out of `max_iters`, the previous certificate
`h_ref` is returned unchanged and the result says so: a failed epoch never loosens the certificate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields, integer, widths
from .._errors import BarraxError
from .._tree import where
from . import adversarial, mala
from .certificate import Barrier


@dataclass(frozen=True)
class BarrierConfig:
    """Training the certificate (defaults: the original code's `BarrierCertOptimizer` and `train()`)."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of f in h = 1 - softplus(f(s) - f(s0)) - B_safe(s)."""
    lr: float = 3e-4
    """Adam step size."""
    weight_decay: float = 1e-4
    """Decoupled weight decay (AdamW)."""
    eps: float = 0.01
    """A chain is a counterexample if h(s) >= 0 and U(s, pi(s)) + eps > 0 (0.05 when pretraining)."""
    reg_coef: float = 0.001
    """Weight of Reg(phi; h_ref) = mean relu(h_ref - h) over the chains, which keeps C_h from shrinking."""
    max_counterexamples: int = 256
    """Counterexamples per step that enter Equation (4) (the worst by U; per-state gradients cost memory)."""
    burn_in: int = 2000
    """MALA steps before the first update."""
    max_iters: int = 20_000
    """Iterations before giving up (h rolls back to h_ref)."""
    success_iters: int = 1000
    """Consecutive clean iterations that end the first phase."""
    confirm_iters: int = 5000
    """Consecutive clean iterations after re-drawing the chains that accept h."""
    chunk: int = 250
    """Iterations per jitted chunk (the success test runs between chunks, per iteration)."""
    box_enlarge: float = 0.0
    """If > 0 (the original's `StateBox` used 1.5): the chains search the bounding box of the certified set (among
    `box_samples` uniform states, the chains and s0), enlarged this many times about its centre and clipped to the
    state box, and are re-drawn from the certified set itself. 0 (default): the whole state box, uniform re-draws.
    Off by default (docs/design-decisions.md)."""
    box_samples: int = 100_000
    """Uniform box states that locate the certified set for `box_enlarge`."""
    audit_box: int = 100_000
    """Before a certificate is accepted (ours, not the paper's): uniform box states checked for counterexamples the
    chains missed; 0 with `audit_rollouts` = 0 switches the audit off."""
    audit_rollouts: int = 256
    """... and model rollouts of the policy from s0 (a random ensemble member per step) whose states are checked:
    the states the shielded policy will visit first."""
    audit_horizon: int = 200
    """Steps per audit rollout."""
    audit_pool: int = 0
    """If > 0: the audit's counterexamples are kept (the latest this many) and enter every later iteration's loss and
    success test with the chains', so a hole the chains missed stays closed once found (measured only together with
    `box_enlarge`, so off by default)."""

    def validate(self) -> None:
        positive = ("max_counterexamples", "max_iters", "success_iters", "confirm_iters", "chunk", "audit_horizon")
        checks = {name: integer(getattr(self, name)) for name in positive}
        checks |= {
            "lr": self.lr > 0,
            "box_enlarge": self.box_enlarge == 0 or (self.box_enlarge >= 1 and self.box_samples > 0),
            "hidden": widths(self.hidden),
        }
        checks |= {name: getattr(self, name) >= 0 for name in ("audit_box", "audit_rollouts", "audit_pool")}
        checks |= {name: getattr(self, name) >= 0 for name in ("eps", "reg_coef", "weight_decay", "burn_in")}
        allowed = {name: "an integer >= 1" for name in positive}
        allowed |= {"lr": "> 0", "box_enlarge": "0, or >= 1 with box_samples > 0", "hidden": "a non-empty tuple of widths >= 1"}
        allowed |= {name: ">= 0" for name in ("audit_box", "audit_rollouts", "audit_pool", "eps", "reg_coef")}
        allowed |= {name: ">= 0" for name in ("weight_decay", "burn_in")}
        check_fields(self, "crabs barrier", checks, allowed)


class BarrierResult(NamedTuple):
    h: Barrier
    """The accepted certificate, or h_ref if training failed."""
    chains: mala.MalaState
    success: bool
    iterations: int
    counterexamples: np.ndarray
    """Counterexamples among the chains per iteration."""


def optimizer(lr, weight_decay) -> optax.GradientTransformation:
    """Algorithm 1's AdamW (floats, or the traced scalars of `_hyper`: the state's structure is the same)."""
    return optax.adamw(lr, weight_decay=weight_decay)


def _split(h: Barrier):
    """(trainable f params, the rest): only f is trained; s0 and the box scaling are constants."""
    spec = jax.tree.map(lambda _: False, h)
    spec = eqx.tree_at(lambda b: b.f, spec, replace=jax.tree.map(eqx.is_inexact_array, h.f))
    return eqx.partition(h, spec)


def _hyper(cfg: BarrierConfig) -> dict:
    """The step's float settings as traced scalars, so that pretraining and the epochs (which differ in them and in
    the iteration budgets) share one compiled `_chunk`."""
    return {k: jnp.float32(getattr(cfg, k)) for k in ("lr", "weight_decay", "eps", "reg_coef")}


@eqx.filter_jit
def _chunk(params, static, opt_state, h_ref, model, policy, chains, pool, key, low, high, hyper, max_cx: int, mcfg, n: int):
    opt = optimizer(hyper["lr"], hyper["weight_decay"])
    pool_s, pool_on = pool

    def iteration(carry, k):
        params, opt_state, chains = carry
        h = eqx.combine(params, static)
        chains, _ = mala.run(chains, k, adversarial.chain_objective, (h, model, policy, hyper["eps"]), low, high, mcfg, 1)
        states = jnp.concatenate([chains.s, pool_s])
        active = jnp.concatenate([jnp.ones(chains.s.shape[0], bool), pool_on])

        def loss(p):
            h = eqx.combine(p, static)
            return adversarial.barrier_loss(
                h, h_ref, model, policy, states, hyper["eps"], hyper["reg_coef"], max_cx, active=active
            )

        (_, stats), grads = eqx.filter_value_and_grad(loss, has_aux=True)(params)
        updates, new_opt_state = opt.update(grads, opt_state, params)
        # As in the original, h only moves on iterations with a counterexample: otherwise Adam's momentum, the weight
        # decay and the regulariser alone would keep moving C_h's boundary and make new counterexamples, so a streak
        # of clean iterations (the acceptance test) would be rare.
        params, opt_state = where(
            stats["counterexamples"] > 0, (eqx.apply_updates(params, updates), new_opt_state), (params, opt_state)
        )
        return (params, opt_state, chains), stats["counterexamples"]

    (params, opt_state, chains), counts = jax.lax.scan(iteration, (params, opt_state, chains), jax.random.split(key, n))
    return params, opt_state, chains, counts


def _certified_bounds(h, s: jax.Array, low, high, enlarge: float) -> tuple[jax.Array, jax.Array]:
    """The bounding box of the certified states among `s` and h's s0, enlarged `enlarge` times about its centre,
    clipped to [low, high] and at least 0.1 % of it wide in every coordinate."""
    inside = (jax.vmap(h)(s) >= 0)[:, None]
    lo = jnp.min(jnp.where(inside, s, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(inside, s, -jnp.inf), axis=0)
    lo, hi = jnp.minimum(lo, h.s0), jnp.maximum(hi, h.s0)  # s0 anchors the box even if h(s0) < 0
    centre, half = (lo + hi) / 2, jnp.maximum((hi - lo) / 2 * enlarge, 5e-4 * (high - low))
    return jnp.maximum(centre - half, low), jnp.minimum(centre + half, high)


@eqx.filter_jit
def state_box(h, key, low, high, extra: jax.Array, n: int, enlarge: float) -> tuple[jax.Array, jax.Array]:
    """`(low, high)` of the chains' search box: the bounding box of the certified states (h >= 0) among `n` uniform
    states of [low, high], `extra` (m, d) and h's s0, enlarged `enlarge` times about its centre, clipped to
    [low, high], and at least 0.1 % of the state box wide in every coordinate."""
    s = jnp.concatenate([jax.random.uniform(key, (n, low.shape[0]), jnp.float32, low, high), extra, h.s0[None]])
    return _certified_bounds(h, s, low, high, enlarge)


@eqx.filter_jit
def certified_draw(h, key, low, high, n: int, m: int) -> jax.Array:
    """`m` states drawn uniformly from the certified set {h >= 0} within [low, high] (with replacement, among `n`
    uniform candidates; uniform in the box if no candidate is certified)."""
    k_c, k_i = jax.random.split(key)
    cand = jax.random.uniform(k_c, (n, low.shape[0]), jnp.float32, low, high)
    inside = jax.vmap(h)(cand) >= 0
    weights = jnp.where(jnp.any(inside), inside.astype(jnp.float32), 1.0)
    return cand[jax.random.choice(k_i, n, (m,), p=weights / jnp.sum(weights))]


AUDIT_REFINE = 8
"""Rounds that locate the certified set's bounding box for the audit (each may grow it 1.5 times)."""


@eqx.filter_jit
def audit(h, model, policy, key, low, high, s0, eps, n_box: int, n_roll: int, horizon: int) -> tuple[jax.Array, jax.Array]:
    """`(states, mask)`: counterexamples (h(s) >= 0 and U(s, pi(s)) + eps > 0) among `n_box` uniform box states, the
    states of `n_roll` model rollouts of `policy` from `s0` (a random ensemble member's mean per step), and `n_box`
    uniform states of the certified set's bounding box (enlarged 1.5 times, located from the other states and then
    refined `AUDIT_REFINE` times from its own draws). Without the last, a certified set that is a small part of the
    box (an initial cart-pole certificate holds 0.005 % of it, 5 of 100,000 uniform states) has its boundary all but
    unaudited. A certificate whose `prior` can sample its own set (a `lyapunov.Quadratic`) also has `n_box` states
    drawn uniformly in the prior's ellipsoid enlarged 1.1 times: a thin tilted ellipsoid fills a small part of its
    bounding box (measured: 4 audits of a cartpole-swing certificate's bounding box found none of the 12
    counterexamples that 200k draws in its ellipsoid found, all at V/c 0.94-0.99)."""
    k_box, k_roll, k_near, k_refine = jax.random.split(key, 4)
    d = low.shape[0]
    box = jax.random.uniform(k_box, (n_box, d), jnp.float32, low, high)

    def rollout(k):
        def step(s, k):
            means = model.means(s, policy(s))
            nxt = means[jax.random.randint(k, (), 0, means.shape[0])]
            return jnp.clip(nxt, low, high), nxt

        return jax.lax.scan(step, s0, jax.random.split(k, horizon))[1]

    visited = jax.vmap(rollout)(jax.random.split(k_roll, n_roll)).reshape(-1, d)
    states = jnp.concatenate([box, visited])
    near = states[:0]
    if n_box:
        bounds = _certified_bounds(h, states, low, high, 1.5)

        def refine(k, bounds):  # the known certified states may span a fraction of the set: grow up to 1.5x a round
            near = jax.random.uniform(k, (n_box, d), jnp.float32, *bounds)
            return _certified_bounds(h, jnp.concatenate([states, near]), low, high, 1.5)

        for k in jax.random.split(k_refine, AUDIT_REFINE):
            bounds = refine(k, bounds)
        near = jax.random.uniform(k_near, (n_box, d), jnp.float32, *bounds)
    prior = getattr(h, "prior", None)
    own = states[:0]
    if prior is not None and hasattr(prior, "sample") and n_box:
        own = prior.sample(jax.random.fold_in(key, 1), n_box, 1.1)
    states = jnp.concatenate([states, near, own])
    mask, _ = adversarial.counterexamples(h, model, policy, states, eps)
    return states, mask


class _Pool:
    """A fixed-capacity ring of states with an activity mask: its arrays keep their shapes, so `_chunk` compiles once."""

    def __init__(self, capacity: int, fill: jax.Array):
        self.s = np.tile(np.asarray(fill, np.float32), (capacity, 1))
        self.on = np.zeros(capacity, bool)
        self.pos = 0

    def add(self, states: np.ndarray) -> None:
        states = states[-self.s.shape[0] :]
        idx = (self.pos + np.arange(len(states))) % self.s.shape[0]
        self.s[idx], self.on[idx] = states, True
        self.pos = int((self.pos + len(states)) % self.s.shape[0])

    def arrays(self) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(self.s), jnp.asarray(self.on)


def _search_box(h, k, keep: bool, chains: mala.MalaState, low, high, cfg: BarrierConfig):
    """(low, high, chains): the chains' box for `h` and the chains re-drawn in it (all of them, or those outside it if
    `keep`), at states of the certified set (where the counterexamples are) if `box_enlarge` is set."""
    if not cfg.box_enlarge:
        return low, high, mala.reinit_outside(chains, k, jnp.full(chains.s.shape[0], keep), low, high)
    b_low, b_high = state_box(h, jax.random.fold_in(k, 1), low, high, chains.s, cfg.box_samples, cfg.box_enlarge)
    inside = jnp.all((chains.s >= b_low) & (chains.s <= b_high), axis=1) if keep else jnp.zeros(chains.s.shape[0], bool)
    fresh = certified_draw(h, jax.random.fold_in(k, 2), b_low, b_high, cfg.box_samples, chains.s.shape[0])
    return b_low, b_high, mala.reinit_outside(chains, k, inside, b_low, b_high, fresh)


class _Streak:
    """Algorithm 1's acceptance test across chunks: iterations so far, their counterexample counts, the clean streak
    and the phase (confirming after `success_iters` clean iterations)."""

    def __init__(self):
        self.counts: list[int] = []
        self.clean, self.confirming, self.it = 0, False, 0

    def advance(self, counts: np.ndarray, cfg: BarrierConfig) -> str | None:
        """Take a chunk's per-iteration counts up to its first event: "confirm" (the first phase ended: re-draw the
        chains; the rest of the chunk ran on the old ones), "audit" (confirmed: audit h) or None (no event)."""
        for c in counts:
            self.it += 1
            self.counts.append(int(c))
            self.clean = self.clean + 1 if c == 0 else 0
            if not self.confirming and self.clean >= cfg.success_iters:
                self.confirming, self.clean = True, 0
                return "confirm"
            if self.confirming and c > 0:
                self.confirming = False
            if self.confirming and self.clean >= cfg.confirm_iters:
                return "audit"
        return None


def _check_finite(params, it: int, chunk: int) -> None:
    """Refuse NaN or infinite weights after the chunk of iterations `it`..`it + chunk`."""
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params)):
        raise BarraxError(f"certificate training diverged (NaN weights) within iterations {it}-{it + chunk}")


def _restart_at(found: jax.Array, chains: mala.MalaState, pool: _Pool, cfg: BarrierConfig) -> mala.MalaState:
    """The audit's counterexamples (the chains missed them) join the pool (if `audit_pool`) and become chain states."""
    if cfg.audit_pool:
        pool.add(np.asarray(found))
    n = min(found.shape[0], chains.s.shape[0])
    s = chains.s.at[:n].set(found[:n])
    return chains._replace(s=s, logp=chains.logp.at[:n].set(-jnp.inf))


def train_barrier(
    h: Barrier,
    h_ref: Barrier,
    model,
    policy,
    chains: mala.MalaState,
    key: jax.Array,
    cfg: BarrierConfig,
    mcfg: mala.MalaConfig,
    low,
    high,
) -> BarrierResult:
    """Algorithm 1 from `h` (with Reg towards `h_ref`) for `policy` under `model`; chains persist across calls.

    A certificate that passes the chains' confirmation phase is audited (`audit`, from h's s0) before it is accepted;
    counterexamples the audit finds become chain states and join the pool (`audit_pool`) that every later iteration
    checks, and training goes on."""
    cfg.validate()
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    k_burn, k_loop, k_box = jax.random.split(key, 3)
    b_low, b_high, chains = _search_box(h, k_box, True, chains, low, high, cfg)
    if cfg.burn_in:
        params = (h, model, policy, jnp.float32(cfg.eps))
        chains, _ = mala.run(chains, k_burn, adversarial.chain_objective, params, b_low, b_high, mcfg, cfg.burn_in)
    params, static = _split(h)
    opt_state = optimizer(cfg.lr, cfg.weight_decay).init(params)
    hyper, streak, pool = _hyper(cfg), _Streak(), _Pool(max(cfg.audit_pool, 1), h.s0)
    for k in jax.random.split(k_loop, -(-cfg.max_iters // cfg.chunk)):
        args = (params, static, opt_state, h_ref, model, policy, chains, pool.arrays(), k, b_low, b_high, hyper)
        params, opt_state, chains, counts = _chunk(*args, cfg.max_counterexamples, mcfg, cfg.chunk)
        counts = np.asarray(counts)
        _check_finite(params, streak.it, cfg.chunk)
        event, h_now = streak.advance(counts, cfg), eqx.combine(params, static)
        if event == "confirm":
            b_low, b_high, chains = _search_box(h_now, jax.random.fold_in(k, streak.it), False, chains, low, high, cfg)
        elif event == "audit":
            found = _audit(h_now, model, policy, jax.random.fold_in(k, 1_000_000 + streak.it), low, high, cfg)
            if found is None:
                return BarrierResult(h_now, chains, True, streak.it, np.asarray(streak.counts))
            chains = _restart_at(found, chains, pool, cfg)  # restart them there, keep them in the loss, keep training
            streak.confirming, streak.clean = False, 0
    return BarrierResult(h_ref, chains, False, streak.it, np.asarray(streak.counts))


def _audit(h, model, policy, key, low, high, cfg: BarrierConfig) -> jax.Array | None:
    if not cfg.audit_box and not cfg.audit_rollouts:
        return None
    states, mask = audit(
        h, model, policy, key, low, high, h.s0, jnp.float32(cfg.eps), cfg.audit_box, cfg.audit_rollouts, cfg.audit_horizon
    )
    mask = np.asarray(mask)
    return jnp.asarray(np.asarray(states)[mask]) if mask.any() else None


__all__ = ["BarrierConfig", "BarrierResult", "audit", "certified_draw", "optimizer", "state_box", "train_barrier"]
