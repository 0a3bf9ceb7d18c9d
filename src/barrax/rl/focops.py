"""FOCOPS, First Order Constrained Optimization in Policy Space (Zhang, Vuong and Ross 2020; OmniSafe's `FOCOPS`).

Each rollout's update has the paper's two steps. (i) The optimal update policy in the non-parametric space,
pi*(a|s) proportional to pi_k(a|s) exp((A_r - nu A_c) / lam), solves the trust-region problem in closed form given
the cost multiplier nu; nu moves once per rollout by nu <- clip(nu - alpha_nu (d - J_c), 0, nu_max) (a `lagrange`
gradient step bounded by nu_max). (ii) The projection of pi* back onto the parametric policies: `update_iters`
passes of minibatches, each fitting the critics and stepping the actor on

    L(theta) = E_s[ (KL(pi_theta || pi_k)[s] - (1/lam) E_a[(pi_theta / pi_k) (A_r - nu A_c)]) 1{KL(pi_theta || pi_k)[s] <= eta} ],

the passes stopping once the mean KL(pi_theta || pi_k) exceeds delta (`target_kl`). Both advantages are
standardised, as in the paper's code. The loop, rollouts and advantages are `barrax.rl.onpolicy`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .._config import check_fields
from ..checkpoints import Checkpointing
from ..envs import SafeEnv
from . import lagrange
from .onpolicy import Algorithm, Batch, Cost, GaussianActor, Learner, OnPolicyConfig, Result, actor_step, fit_critics, passes, run

__all__ = ["ALGORITHM", "FOCOPSConfig", "projection_loss", "train", "update"]


@dataclass(frozen=True)
class FOCOPSConfig(OnPolicyConfig):
    """FOCOPS hyperparameters (source: the paper's code, `ymzhang01/focops` `focops_main.py`: lam 1.5, eta = delta =
    0.02, nu from 0 with step 0.01 and cap nu_max 2, log-std -0.5, both advantages standardised, 10 passes of
    minibatches of 64 over rollouts of 2048, Adam 3e-4, L2 1e-3 on the critics, gradient norm 40; the rest OmniSafe's
    `configs/on-policy/FOCOPS.yaml`, whose `focops_lam` and `focops_eta` are the same)."""

    num_steps: int = 2048
    """Steps of each env per rollout (the paper's batch size)."""
    update_iters: int = 10
    """Passes over each rollout (the paper's `num_epochs`)."""
    log_std_init: float = -0.5
    """Initial log-std of the scaled Gaussian (the paper's `logstd`)."""
    standardize_cost_adv: bool = True
    """The paper's code standardises the cost advantages as well."""
    focops_lam: float = 1.5
    """lam, the temperature of the non-parametric optimal policy (the paper's lambda)."""
    focops_eta: float = 0.02
    """eta: states whose KL(pi_theta || pi_k) exceeds it drop out of the loss (the paper's indicator)."""
    nu: lagrange.LagrangeConfig = lagrange.LagrangeConfig(lr=0.01, upper=2.0)
    """The cost multiplier nu: projected ascent from 0, step 0.01, capped at nu_max = 2 (the paper's `nu_lr`,
    `nu_max`)."""

    def validate(self) -> None:
        """Raises BarraxError naming the first bad field and what is allowed."""
        checks, allowed = self._checks()
        checks = {**checks, "focops_lam": self.focops_lam > 0, "focops_eta": self.focops_eta > 0}
        check_fields(self, "FOCOPS", checks, allowed)
        self.nu.validate("FOCOPS nu")


def projection_loss(
    actor: GaussianActor, old: GaussianActor, obs, action, logp_old, adv, lam: float, eta: float, entropy_coef: float = 0.0
) -> jax.Array:
    """The FOCOPS projection loss on a minibatch: mean over states of (KL(actor || old)[s] - (1/lam) ratio adv) masked
    to the states with KL(actor || old)[s] <= eta (the mask is not differentiated), minus the entropy bonus."""
    kl = jax.vmap(actor.kl, in_axes=(None, 0))(old, obs)
    ratio = jnp.exp(jax.vmap(actor.log_prob)(obs, action) - logp_old)
    inside = (jax.lax.stop_gradient(kl) <= eta).astype(jnp.float32)
    return jnp.mean((kl - ratio * adv / lam) * inside) - entropy_coef * actor.entropy()


def update(cfg: FOCOPSConfig, learner: Learner, batch: Batch, key: jax.Array) -> tuple[Learner, dict[str, jax.Array]]:
    """One FOCOPS update on a prepared rollout: nu first (from `batch.jc`), then the projection passes.

    Metrics: actor_loss, value_loss, cost_value_loss (averaged over the minibatch steps), kl (mean
    KL(pi_theta || pi_k) after the last pass), passes (how many ran before the early stop)."""
    nu_state = lagrange.update(cfg.nu, learner.multiplier, batch.jc, cfg.cost_limit)
    nu = lagrange.value(nu_state)
    adv = batch.adv_r - nu * batch.adv_c
    old = learner.actor

    def minibatch(lr: Learner, idx):
        lr, critic_losses = fit_critics(lr, batch, idx, cfg)

        def loss(actor):
            o, a, lp = batch.obs[idx], batch.action[idx], batch.logp[idx]
            return projection_loss(actor, old, o, a, lp, adv[idx], cfg.focops_lam, cfg.focops_eta, cfg.entropy_coef)

        lr, actor_loss = actor_step(lr, loss, cfg, batch.lr_scale)
        return lr, {**critic_losses, "actor_loss": actor_loss}

    n = batch.obs.shape[0]
    return passes(cfg, learner._replace(multiplier=nu_state), n, key, minibatch, lambda lr: lr.actor.kl(old, batch.obs))


def init_multiplier(cfg: FOCOPSConfig):
    return lagrange.init(cfg.nu)


def report(multiplier) -> dict[str, jax.Array]:
    return {"nu": lagrange.value(multiplier)}


ALGORITHM = Algorithm("FOCOPS", init_multiplier, update, report)
"""FOCOPS for `barrax.rl.onpolicy.run`."""


def train(
    env: SafeEnv,
    config: FOCOPSConfig,
    key: jax.Array,
    *,
    cost: Cost | None = None,
    init_actor: GaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> Result:
    """Train FOCOPS on `env` under J_c <= `config.cost_limit`; see `barrax.rl.onpolicy.run` for the arguments, the
    result (rows add `nu`, the cost multiplier after each chunk) and the errors."""
    return run(ALGORITHM, env, config, key, cost=cost, init_actor=init_actor, progress=progress, checkpointing=checkpointing)
