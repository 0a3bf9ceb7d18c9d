"""PPO-Lagrangian (Ray, Achiam and Amodei 2019; OmniSafe's `PPOLag`) on a functional `SafeEnv`, in JAX.

Once per rollout the multiplier lambda is updated from the rollout's measured J_c (`barrax.rl.lagrange`: plain
projected ascent, or the PID Lagrangian), then `update_iters` passes of minibatches each fit the two critics and take
one PPO-clip step on the combined advantage (A_r - lambda A_c) / (1 + lambda), the passes stopping early once
KL(old || new) > target_kl. The loop, rollouts and advantages are `barrax.rl.onpolicy`'s.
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

__all__ = ["ALGORITHM", "PPOLagConfig", "clip_loss", "train", "update"]


@dataclass(frozen=True)
class PPOLagConfig(OnPolicyConfig):
    """PPO-Lagrangian hyperparameters (source: OmniSafe `omnisafe/configs/on-policy/PPOLag.yaml`: rollouts of 20,000
    steps, 40 passes of minibatches of 64, clip 0.2, target KL 0.02, Adam 3e-4 for actor and critics, 64x64 tanh nets,
    GAE(0.99, 0.95) for reward and cost, cost limit 25; the multiplier by `lagrange`, lr 0.035)."""

    clip: float = 0.2
    """Clipping of the probability ratio (OmniSafe `clip`)."""
    lagrange: lagrange.LagrangeConfig = lagrange.LagrangeConfig()
    """How the multiplier moves (gradient ascent from 0, or PID)."""

    def validate(self) -> None:
        """Raises BarraxError naming the first bad field and what is allowed."""
        checks, allowed = self._checks()
        check_fields(self, "PPO-Lag", {**checks, "clip": self.clip > 0}, allowed)
        self.lagrange.validate("PPO-Lag lagrange")


def clip_loss(actor: GaussianActor, obs, action, logp_old, adv, clip: float, entropy_coef: float = 0.0) -> jax.Array:
    """-mean(min(ratio A, clip(ratio, 1 - clip, 1 + clip) A)) - entropy_coef * entropy (PPO's clipped surrogate)."""
    ratio = jnp.exp(jax.vmap(actor.log_prob)(obs, action) - logp_old)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv)
    return -jnp.mean(surrogate) - entropy_coef * actor.entropy()


def update(cfg: PPOLagConfig, learner: Learner, batch: Batch, key: jax.Array) -> tuple[Learner, dict[str, jax.Array]]:
    """One PPO-Lagrangian update on a prepared rollout: the multiplier first (from `batch.jc`), then the passes.

    Metrics: actor_loss, value_loss, cost_value_loss (averaged over the minibatch steps), kl (mean KL(old || new)
    after the last pass), passes (how many ran before the early stop)."""
    multiplier = lagrange.update(cfg.lagrange, learner.multiplier, batch.jc, cfg.cost_limit)
    lam = lagrange.value(multiplier)
    adv = (batch.adv_r - lam * batch.adv_c) / (1.0 + lam)
    old = learner.actor

    def minibatch(lr: Learner, idx):
        lr, critic_losses = fit_critics(lr, batch, idx, cfg)

        def loss(actor):
            return clip_loss(actor, batch.obs[idx], batch.action[idx], batch.logp[idx], adv[idx], cfg.clip, cfg.entropy_coef)

        lr, actor_loss = actor_step(lr, loss, cfg, batch.lr_scale)
        return lr, {**critic_losses, "actor_loss": actor_loss}

    learner, metrics = passes(
        cfg, learner._replace(multiplier=multiplier), batch.obs.shape[0], key, minibatch, lambda lr: old.kl(lr.actor, batch.obs)
    )
    return learner, metrics


def init_multiplier(cfg: PPOLagConfig):
    return lagrange.init(cfg.lagrange)


def report(multiplier) -> dict[str, jax.Array]:
    return {"lagrange_multiplier": lagrange.value(multiplier)}


ALGORITHM = Algorithm("PPO-Lag", init_multiplier, update, report)
"""PPO-Lagrangian for `barrax.rl.onpolicy.run`."""


def train(
    env: SafeEnv,
    config: PPOLagConfig,
    key: jax.Array,
    *,
    cost: Cost | None = None,
    init_actor: GaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> Result:
    """Train PPO-Lagrangian on `env` under J_c <= `config.cost_limit`; see `barrax.rl.onpolicy.run` for the
    arguments, the result (rows add `lagrange_multiplier`, the multiplier after each chunk) and the errors."""
    return run(ALGORITHM, env, config, key, cost=cost, init_actor=init_actor, progress=progress, checkpointing=checkpointing)
