"""CPO, Constrained Policy Optimization (Achiam, Held, Tamar and Abbeel 2017; OmniSafe's `CPO`), in JAX.

Each rollout's update works on the actor's flattened parameters theta (`jax.flatten_util.ravel_pytree` of the mean
MLP and the log-std):

1. g, the gradient of the reward surrogate E[ratio A_r], and b, that of the cost surrogate (E[ratio A_c] in the
   constraint's units: times the mean episode length for `constraint="episode"`, by the performance-difference
   lemma); c = J_c - d, the measured constraint value minus the limit.
2. x = H^-1 g and p = H^-1 b by `conjugate_gradient` on the Fisher-vector product of the mean KL(pi_k || pi_theta)
   plus `cg_damping` * v.
3. The quadratic subproblem max_x g^T x s.t. b^T x + c <= 0, x^T H x / 2 <= target_kl through its dual
   (`step_direction`, the paper's Theorem 2 and appendix): the trust region wholly feasible (plain TRPO step),
   partly feasible (the dual's lambda*, nu*), or wholly infeasible (the recovery step -sqrt(2 delta / s) p, which
   purely decreases the cost).
4. A backtracking `line_search` along that direction accepts the first step with KL(pi_k || pi_theta) <= target_kl,
   a surrogate cost change <= max(-c, 0) (the linearised bound; when infeasible: no increase) and, in the feasible
   cases, no decrease of the reward surrogate; none accepted: the actor stays.
5. The value and cost critics are fitted by Adam regression (`update_iters` passes of minibatches).

The loop, rollouts and advantages are `barrax.rl.onpolicy`'s; the cost advantages are centred, not rescaled (the
linearised constraint needs them in cost units).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from .._config import check_fields, integer
from ..checkpoints import Checkpointing
from ..envs import SafeEnv
from .onpolicy import Algorithm, Batch, Cost, GaussianActor, Learner, OnPolicyConfig, Result, fit_critics, passes, run, split

__all__ = [
    "ALGORITHM",
    "CPOConfig",
    "Duals",
    "Search",
    "Step",
    "conjugate_gradient",
    "line_search",
    "step_direction",
    "train",
    "update",
]

CASES = {
    0: "infeasible recovery",
    1: "infeasible origin, feasible part",
    2: "feasible, constraint cuts",
    3: "all feasible",
    4: "no cost gradient",
}
"""The subproblem cases (OmniSafe's `optim_case` numbering): 0 and 1 start infeasible (c >= 0), 2-4 feasible."""


@dataclass(frozen=True)
class CPOConfig(OnPolicyConfig):
    """CPO hyperparameters (source: OmniSafe `omnisafe/configs/on-policy/CPO.yaml`: target KL 0.01, CG damping 0.1,
    critics by Adam 1e-3 in 10 passes of minibatches of 128, no KL early stop, and the line search of its
    `_cpo_search_step` call, 20 steps shrinking by 0.8; 10 CG iterations as in Achiam et al.'s code, OmniSafe 15)."""

    target_kl: float = 0.01
    """delta, the trust region: x^T H x / 2 <= delta, and the line search's KL bound (OmniSafe `target_kl`)."""
    kl_early_stop: bool = False
    """Unused by CPO (its KL bound is the line search's); kept False as in OmniSafe."""
    critic_lr: float = 1e-3
    """Adam step size of each critic (OmniSafe `model_cfgs.critic.lr`)."""
    update_iters: int = 10
    """Passes of the critics' regression over each rollout (OmniSafe `update_iters`)."""
    batch_size: int = 128
    """Minibatch size of the critics' regression (OmniSafe `batch_size`)."""
    cg_iters: int = 10
    """Conjugate-gradient iterations for H^-1 g and H^-1 b."""
    cg_damping: float = 0.1
    """The Fisher-vector product is (H + cg_damping I) v (OmniSafe `cg_damping`)."""
    line_search_steps: int = 20
    """Step sizes tried by the line search: 1, decay, decay^2, ... (OmniSafe: 20)."""
    line_search_decay: float = 0.8
    """The line search's shrink factor (OmniSafe: 0.8)."""

    def validate(self) -> None:
        """Raises BarraxError naming the first bad field and what is allowed."""
        checks, allowed = self._checks()
        checks = {
            **checks,
            "cg_iters": integer(self.cg_iters),
            "cg_damping": self.cg_damping >= 0,
            "line_search_steps": integer(self.line_search_steps),
            "line_search_decay": 0 < self.line_search_decay < 1,
            "standardize_cost_adv": not self.standardize_cost_adv,
        }
        allowed = {
            **allowed,
            "cg_iters": "an integer >= 1",
            "cg_damping": ">= 0",
            "line_search_steps": "an integer >= 1",
            "line_search_decay": "in (0, 1)",
            "standardize_cost_adv": "False (CPO's linearised constraint needs the cost advantages in cost units)",
        }
        check_fields(self, "CPO", checks, allowed)


def conjugate_gradient(fvp: Callable[[jax.Array], jax.Array], g: jax.Array, iters: int, tol: float = 1e-10) -> jax.Array:
    """x ~ A^-1 g by `iters` conjugate-gradient iterations from 0, `fvp(v) = A v` for a symmetric positive definite A;
    iterations after the residual norm falls below `tol` leave x as it is."""

    def body(_, st):
        x, r, p, rr, done = st
        z = fvp(p)
        pz = p @ z
        alpha = jnp.where(pz > 0, rr / jnp.where(pz > 0, pz, 1.0), 0.0)
        x_new, r_new = x + alpha * p, r - alpha * z
        rr_new = r_new @ r_new
        beta = jnp.where(rr > 0, rr_new / jnp.where(rr > 0, rr, 1.0), 0.0)
        new = (x_new, r_new, r_new + beta * p, rr_new, done | (jnp.sqrt(rr_new) < tol))
        return jax.tree.map(lambda a, b: jnp.where(done, a, b), st, new)

    g = jnp.asarray(g)
    init = (jnp.zeros_like(g), g, g, g @ g, jnp.sqrt(g @ g) < tol)
    return jax.lax.fori_loop(0, iters, body, init)[0]


class Step(NamedTuple):
    """The subproblem's solution: the step `direction`, the `case` (see `CASES`) and the dual variables."""

    direction: jax.Array
    case: jax.Array
    lam: jax.Array
    nu: jax.Array


def step_direction(
    g: jax.Array, b: jax.Array, c: jax.Array, x: jax.Array, p: jax.Array, xhx: jax.Array, target_kl: float
) -> Step:
    """The solution of max_d g^T d s.t. b^T d + c <= 0, d^T H d / 2 <= target_kl by its dual (Achiam et al. 2017).

    Args:
        g: the reward surrogate's gradient; b: the cost surrogate's gradient; c: J_c - d.
        x, p: H^-1 g and H^-1 b; xhx: x^T H x (q, the reward's quadratic form).
        target_kl: delta.

    Returns:
        `Step`: case 4 (b ~ 0, c < 0) and 3 (c < 0, the constraint plane outside the trust region): the TRPO step
        sqrt(2 delta / q) x; cases 2 (c < 0) and 1 (c >= 0) with the plane cutting the trust region: (x - nu* p) /
        lambda* with lambda* the better of the dual's two regions (nu* > 0 or nu* = 0, each projected onto its
        interval; a region whose interval is empty is dropped) and nu* = max(0, (r + lambda* c) / s); case 0 (c >= 0,
        the trust region wholly infeasible): the recovery step -sqrt(2 delta / s) p. Here q = x^T H x, r = g^T p,
        s = b^T p, with the signs of the maximisation (OmniSafe, following the paper's minimisation form, writes -r).
    """
    eps = 1e-8
    delta = target_kl
    q, r, s = xhx, g @ p, b @ p
    A = q - r**2 / (s + eps)
    B = 2 * delta - c**2 / (s + eps)
    feasible = c < 0
    no_cost = (b @ b <= 1e-6) & feasible
    case = jnp.where(no_cost, 4, jnp.where(feasible, jnp.where(B < 0, 3, 2), jnp.where(B >= 0, 1, 0)))

    # cases 3 and 4: TRPO
    alpha = jnp.sqrt(2 * delta / (q + eps))
    trpo = Step(alpha * x, case, 1.0 / (alpha + eps), jnp.zeros_like(alpha))

    # cases 1 and 2: the dual's two regions, nu* > 0 where r + lambda c > 0, nu* = 0 elsewhere
    edge = -r / jnp.where(c == 0, eps, c)  # where r + lambda c changes sign
    inf = jnp.inf
    lo_a, hi_a = jnp.where(feasible, 0.0, jnp.maximum(edge, 0.0)), jnp.where(feasible, edge, inf)
    lo_b, hi_b = jnp.where(feasible, jnp.maximum(edge, 0.0), 0.0), jnp.where(feasible, inf, edge)
    lam_a = jnp.clip(jnp.sqrt(jnp.maximum(A, 0.0) / jnp.where(B > 0, B, eps)), lo_a, hi_a)
    lam_b = jnp.clip(jnp.sqrt(q / (2 * delta)), lo_b, hi_b)
    dual_a = 0.5 * (A / (lam_a + eps) + B * lam_a) - r * c / (s + eps)  # the dual objective, minimised
    dual_b = 0.5 * (q / (lam_b + eps) + 2 * delta * lam_b)
    dual_a = jnp.where(hi_a >= lo_a, dual_a, inf)
    dual_b = jnp.where(hi_b >= lo_b, dual_b, inf)
    lam = jnp.where(dual_a <= dual_b, lam_a, lam_b)
    nu = jnp.maximum(r + lam * c, 0.0) / (s + eps)
    dual = Step((x - nu * p) / (lam + eps), case, lam, nu)

    # case 0: purely decrease the cost
    nu0 = jnp.sqrt(2 * delta / (s + eps))
    recovery = Step(-nu0 * p, case, jnp.zeros_like(nu0), nu0)

    pick = lambda a, b_, cc: jnp.where(case >= 3, a, jnp.where(case >= 1, b_, cc))
    return jax.tree.map(pick, trpo, dual, recovery)


class Search(NamedTuple):
    """The line search's outcome: the accepted step fraction (0: none), its 1-based index among the tries (0: none),
    and the accepted step's KL (0 if none)."""

    frac: jax.Array
    accepted: jax.Array
    kl: jax.Array


def line_search(check: Callable[[jax.Array], tuple[jax.Array, jax.Array]], steps: int, decay: float) -> Search:
    """Try the step fractions 1, decay, decay^2, ... (`steps` of them) and accept the first for which
    `check(frac) -> (ok, kl)` holds; jittable (a `lax.while_loop`)."""

    def cond(st):
        i, _, found, _ = st
        return (i < steps) & ~found

    def body(st):
        i, frac, _, _ = st
        ok, kl = check(frac)
        return i + 1, jnp.where(ok, frac, frac * decay), ok, kl

    f = jnp.float32
    i, frac, found, kl = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), jnp.ones((), f), jnp.zeros((), bool), jnp.zeros((), f))
    )
    return Search(jnp.where(found, frac, 0.0), jnp.where(found, i, 0), jnp.where(found, kl, 0.0))


class Duals(NamedTuple):
    """CPO's last dual variables (reported in the rows; nothing carries over between updates)."""

    lam: jax.Array
    nu: jax.Array


def update(cfg: CPOConfig, learner: Learner, batch: Batch, key: jax.Array) -> tuple[Learner, dict[str, jax.Array]]:
    """One CPO update on a prepared rollout (see the module docstring).

    Metrics: kl and kl_max (the accepted step's KL(pi_k || pi_theta), 0 if none), accepted (1 if a step was
    accepted), search_steps (its 1-based index, 0 if none), case, lambda_star, nu_star, reward_improvement and
    cost_change (the surrogates' changes by the step taken), value_loss and cost_value_loss."""
    params, rest = split(learner.actor)
    theta0, unravel = ravel_pytree(params)
    old = learner.actor
    actor_at = lambda theta: eqx.combine(unravel(theta), rest)

    def surrogates(theta):
        ratio = jnp.exp(jax.vmap(actor_at(theta).log_prob)(batch.obs, batch.action) - batch.logp)
        return jnp.mean(ratio * batch.adv_r), batch.cost_scale * jnp.mean(ratio * batch.adv_c)

    kl_at = lambda theta: old.kl(actor_at(theta), batch.obs)
    g = jax.grad(lambda t: surrogates(t)[0])(theta0)
    b = jax.grad(lambda t: surrogates(t)[1])(theta0)
    grad_kl = jax.grad(kl_at)

    def fvp(v):
        return jax.jvp(grad_kl, (theta0,), (v,))[1] + cfg.cg_damping * v

    x = conjugate_gradient(fvp, g, cfg.cg_iters)
    p = conjugate_gradient(fvp, b, cfg.cg_iters)
    c = batch.jc - cfg.cost_limit
    step = step_direction(g, b, c, x, p, x @ fvp(x), cfg.target_kl)
    r0, c0 = surrogates(theta0)
    bound = jnp.maximum(-c, 0.0)

    def check(frac):
        theta = theta0 + frac * step.direction
        r1, c1 = surrogates(theta)
        kl = kl_at(theta)
        finite = jnp.isfinite(r1) & jnp.isfinite(c1) & jnp.isfinite(kl)
        improves = (step.case < 2) | (r1 >= r0)
        return finite & (kl <= cfg.target_kl) & (c1 - c0 <= bound) & improves, kl

    search = line_search(check, cfg.line_search_steps, cfg.line_search_decay)
    theta = theta0 + search.frac * step.direction
    r1, c1 = surrogates(theta)
    learner = learner._replace(actor=actor_at(theta), multiplier=Duals(step.lam, step.nu))
    learner, critic = passes(cfg, learner, batch.obs.shape[0], key, lambda lr, idx: fit_critics(lr, batch, idx, cfg))
    f = jnp.float32
    metrics = {
        "value_loss": critic["value_loss"],
        "cost_value_loss": critic["cost_value_loss"],
        "kl": search.kl,
        "kl_max": search.kl,
        "accepted": (search.accepted > 0).astype(f),
        "search_steps": search.accepted.astype(f),
        "case": step.case.astype(f),
        "lambda_star": step.lam,
        "nu_star": step.nu,
        "reward_improvement": r1 - r0,
        "cost_change": c1 - c0,
    }
    return learner, metrics


def init_multiplier(cfg: CPOConfig) -> Duals:
    return Duals(jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))


def report(duals: Duals) -> dict[str, jax.Array]:
    return {"lambda": duals.lam, "nu": duals.nu}


ALGORITHM = Algorithm("CPO", init_multiplier, update, report)
"""CPO for `barrax.rl.onpolicy.run`."""


def train(
    env: SafeEnv,
    config: CPOConfig,
    key: jax.Array,
    *,
    cost: Cost | None = None,
    init_actor: GaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> Result:
    """Train CPO on `env` under J_c <= `config.cost_limit`, e.g. from a `barrax.rl.onpolicy.clone`d safe controller
    (`init_actor`); see `barrax.rl.onpolicy.run` for the arguments, the result (rows add `lambda`, `nu`, the last
    update's duals, and the line search's outcome, see `update`) and the errors."""
    return run(ALGORITHM, env, config, key, cost=cost, init_actor=init_actor, progress=progress, checkpointing=checkpointing)
