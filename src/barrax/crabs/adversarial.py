"""CRABS adversarial training (paper Section 3, Algorithm 1; Section 4.4's adversarial policy step).

- `violation(h, model, s, a)`: U(s, a, h) = max over the confidence region of -h(s'), the region being the
  ensemble's means (Equation 1 with Section 4.3's region). R.3 asks U(s, pi(s), h) <= 0 on C_h = {h >= 0}.
- `chain_objective`: what the MALA chains sample, exp(obj / T) with obj = U + eps inside C_h and h - 1000 outside
  (the original code's "hard objective": outside C_h it pulls chains back in, the paper's lambda * indicator).
- `barrier_loss`: a surrogate whose gradient is Equation (4) averaged over the counterexamples among the chains
  (h(s) >= 0 and U(s, pi(s)) + eps > 0): grad U(s*) + ||grad U(s*)|| / ||grad h(s*)|| grad h(s*), the norms
  taken per counterexample with respect to the parameters of f, plus reg_coef * Reg(phi; h_ref) =
  mean relu(h_ref(s) - h(s)) over all chains (Section 4.2).
- `policy_loss`: mean(U(s, pi_theta(s)) + eps) over the counterexamples, whose gradient in theta is the paper's.

Everything is a pure function of pytrees (certificate, model, policy), so training steps jit once.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

LAGRANGE_CAP = 100.0
"""Upper bound of the per-counterexample Lagrange weight of Equation (4)."""
OUTSIDE_PENALTY = 1000.0
"""obj = h(s) - OUTSIDE_PENALTY outside C_h: far below any U + eps inside (U <= 1 + max B_safe), and rising towards
C_h. The original's `hard_obj` is -h - 1000 with its certificate's sign, certified where h < 0; ours is certified
where h >= 0, so the term is +h here (with -h, as before, an outside chain's drift pushed it away from C_h)."""


def violation(h: Callable, model, s: jax.Array, a: jax.Array) -> jax.Array:
    """U(s, a, h) = max_k -h(mu_k(s, a)) over the ensemble means `model.means(s, a)` (K, d)."""
    return jnp.max(-jax.vmap(h)(model.means(s, a)))


def objective(h: Callable, model, policy: Callable, s: jax.Array, eps: float) -> jax.Array:
    """The MALA chains' objective: U(s, pi(s), h) + eps inside C_h, h(s) - 1000 outside (pulled back in)."""
    inside = h(s) >= 0
    return jnp.where(inside, violation(h, model, s, policy(s)) + eps, h(s) - OUTSIDE_PENALTY)


def chain_objective(params, s: jax.Array) -> jax.Array:
    """`objective` as the MALA chains' log density (they divide it by their temperature); `params = (h, model,
    policy, eps)`, all traced, so new weights do not recompile the sampler."""
    h, model, policy, eps = params
    return objective(h, model, policy, s, eps)


def counterexamples(h: Callable, model, policy: Callable, states: jax.Array, eps: float) -> tuple[jax.Array, jax.Array]:
    """`(mask, U)` over `states` (m, d): certified states whose predicted successor is not (U + eps > 0)."""
    u = jax.vmap(lambda s: violation(h, model, s, policy(s)))(states)
    hs = jax.vmap(h)(states)
    return (hs >= 0) & (u + eps > 0), u


def _f_params(h):
    """The trainable part of a `Barrier`: its network f (s0 and the box scaling are constants)."""
    return eqx.filter(h.f, eqx.is_inexact_array)


def barrier_loss(
    h,
    h_ref,
    model,
    policy: Callable,
    states: jax.Array,
    eps: float,
    reg_coef: float,
    max_counterexamples: int = 256,
    lagrange: str = "states",
    active: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The surrogate loss of Algorithm 1 line 7 (see the module docstring); differentiate it in h.f only.

    The surrogate's gradient is the mean over counterexamples of [grad_phi U + lambda_i grad_phi h], with the
    Lagrange weight lambda_i held constant (stop_gradient). `lagrange="states"` (default): lambda = ||grad_s U|| /
    ||grad_s h||, the multiplier of the KKT condition grad_s U = -lambda grad_s h at a maximiser of U on the
    boundary of C_h, which the envelope theorem puts in front of grad_phi h; the original code uses this.
    `lagrange="params"`: ||grad_phi U|| / ||grad_phi h||, Equation (4) as printed. "states" is the default
    (docs/design-decisions.md).
    Per-state gradients cost memory, so only the `max_counterexamples` worst (largest U) enter this term.
    `active` (m,) bool, if given, leaves the inactive states out of both terms (padding of a fixed-size pool).
    """
    mask, u = counterexamples(h, model, policy, states, eps)
    on = jnp.ones(states.shape[0], bool) if active is None else active
    mask = mask & on
    k = min(max_counterexamples, states.shape[0])
    _, idx = jax.lax.top_k(jnp.where(mask, u, -jnp.inf), k)
    worst, valid = states[idx], mask[idx]
    f_static = eqx.filter(h.f, eqx.is_inexact_array, inverse=True)

    def with_f(fp):
        return eqx.tree_at(lambda b: b.f, h, eqx.combine(fp, f_static))

    fp = _f_params(h)
    u_fn = lambda fp, s: violation(with_f(fp), model, s, jax.lax.stop_gradient(policy(s)))
    h_fn = lambda fp, s: with_f(fp)(s)
    sq_norm = lambda g: sum(jnp.sum(x**2) for x in jax.tree.leaves(g))
    arg = 0 if lagrange == "params" else 1  # "states": the original code's ratio of gradients in s
    g_u = jax.vmap(jax.grad(u_fn, argnums=arg), in_axes=(None, 0))(jax.lax.stop_gradient(fp), worst)
    g_h = jax.vmap(jax.grad(h_fn, argnums=arg), in_axes=(None, 0))(jax.lax.stop_gradient(fp), worst)
    ratio = jnp.sqrt(jax.vmap(sq_norm)(g_u)) / jnp.maximum(jnp.sqrt(jax.vmap(sq_norm)(g_h)), 1e-12)
    # Where h is flat in s the ratio blows up; capped, and zero off the counterexamples (no inf * 0 in gradients).
    lam = jax.lax.stop_gradient(jnp.where(valid, jnp.minimum(ratio, LAGRANGE_CAP), 0.0))
    pi = jax.lax.stop_gradient(jax.vmap(policy)(worst))
    u_w = jax.vmap(lambda s, a: violation(h, model, s, a))(worst, pi)
    n = jnp.maximum(jnp.sum(valid), 1)
    adv = jnp.sum(jnp.where(valid, u_w + lam * jax.vmap(h)(worst), 0.0)) / n
    reg = jnp.sum(jnp.where(on, jax.nn.relu(jax.vmap(h_ref)(states) - jax.vmap(h)(states)), 0.0)) / jnp.maximum(jnp.sum(on), 1)
    stats = {"counterexamples": jnp.sum(mask), "max_u": jnp.max(jnp.where(mask, u, -jnp.inf)), "reg": reg}
    return adv + reg_coef * reg, stats


def policy_loss(policy, h, model, states: jax.Array, mask: jax.Array, eps: float) -> jax.Array:
    """mean(U(s, pi(s), h) + eps) over the counterexample states `mask` (Section 4.4, adversarial training)."""
    u = jax.vmap(lambda s: violation(h, model, s, policy(s)))(states)
    return jnp.sum(jnp.where(mask, u + eps, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


__all__ = ["OUTSIDE_PENALTY", "barrier_loss", "chain_objective", "counterexamples", "objective", "policy_loss", "violation"]
