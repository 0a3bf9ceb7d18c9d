"""The shared pieces of the on-policy constrained learners (PPO-Lagrangian, FOCOPS, CPO) on functional `SafeEnv`s.

- `GaussianActor`: N(mean(obs), exp(log_std)) over the action box scaled to [-1, 1] (OmniSafe's
  `GaussianLearningActor` behind its action-scaling wrapper); actions are reported in env units, unclipped (the
  log-probabilities need the sample), and clipped to the box only for stepping. `actor(obs)` is the deployable
  deterministic policy, clip(mean(obs), low, high).
- `Critics`: the value V(s) and the cost value V_c(s), two MLPs.
- `rollout`: `num_envs` vmapped envs stepped `num_steps` times in one `lax.scan`, reset when done, every step,
  episode, violation and unsafe episode counted; the cost of a transition is a hook (default `info["cost"]`).
- `gae`: GAE(lambda) advantages and returns-to-go, bootstrapping through truncation but not termination.
- `clone`: behaviour cloning of a controller into the actor's mean (CPO's "same initial safe policy").
- `run`: the chunked loop behind each algorithm's `train` (rollout, advantages, the algorithm's `update`), jitted
  once per chunk shape, driven by `barrax.loop.run_chunks` (checkpoints, progress, the divergence check).

The algorithms differ only in their `Algorithm.update`. Observations are not normalised (OmniSafe normalises them
by default), so the deployable actor needs nothing but its own weights.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from .._config import check_fields, integer, widths
from .._errors import BarraxError
from ..checkpoints import Checkpointing
from ..envs import Box, EnvState, SafeEnv
from ..loop import run_chunks
from ..nn import ACTIVATIONS, MLP

CONSTRAINTS = ("episode", "step", "state")

Cost = Callable[[jax.Array, jax.Array, jax.Array, Mapping[str, jax.Array]], jax.Array]
"""`cost(obs, action, next_obs, info) -> scalar` on one unbatched transition; `action` is the one the env executed
(clipped to the box)."""


def info_cost(obs: jax.Array, action: jax.Array, next_obs: jax.Array, info: Mapping[str, jax.Array]) -> jax.Array:
    """The default cost: the env's `info["cost"]` (1.0 on a step into the unsafe set)."""
    del obs, action, next_obs
    return jnp.asarray(info["cost"], jnp.float32)


@dataclass(frozen=True)
class OnPolicyConfig:
    """What PPO-Lagrangian, FOCOPS and CPO share (source: OmniSafe's on-policy defaults,
    `omnisafe/configs/on-policy/PPOLag.yaml`; each algorithm's config overrides its own)."""

    total_steps: int = 10_000_000
    """Environment steps in training, summed over the parallel envs (rounded down to whole chunks)."""
    num_envs: int = 1
    """Parallel environments (OmniSafe `vector_env_nums`)."""
    num_steps: int = 20_000
    """Steps of each env per rollout; one update per rollout (OmniSafe `steps_per_epoch` / `vector_env_nums`)."""
    chunk_rollouts: int = 1
    """Rollouts (each with its update) per jitted chunk; metrics rows, checkpoints and progress are per chunk."""
    cost_limit: float = 25.0
    """d in the constraint J_c <= d (OmniSafe `cost_limit`)."""
    constraint: str = "episode"
    """What J_c measures: `episode`, the mean undiscounted cost of the rollout's finished episodes (the standard
    CMDP); `step`, the mean cost per step over the rollout; or `state`, the largest over the episode's time steps t
    of the mean cost at t, max_t E[c(s_t, a_t)] (the soft-barrier paper's PPO-L, "the expectation of cost per state",
    which it calls stronger than a bound on the episode's cost: `step` is the episode's bound divided by T)."""
    gamma: float = 0.99
    """Discount of the reward (OmniSafe `gamma`)."""
    cost_gamma: float = 0.99
    """Discount of the cost (OmniSafe `cost_gamma`)."""
    lam: float = 0.95
    """GAE lambda of the reward (OmniSafe `lam`)."""
    lam_c: float = 0.95
    """GAE lambda of the cost (OmniSafe `lam_c`)."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the actor's mean MLP (OmniSafe `model_cfgs.actor.hidden_sizes`)."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of each critic MLP (OmniSafe `model_cfgs.critic.hidden_sizes`)."""
    activation: str = "tanh"
    """Hidden activation of every MLP: elu, relu, tanh or silu (OmniSafe: tanh)."""
    log_std_init: float = 0.0
    """Initial log-std of the Gaussian over the [-1, 1]-scaled actions (OmniSafe `GaussianLearningActor`: 0)."""
    actor_lr: float = 3e-4
    """Adam step size of the actor (OmniSafe `model_cfgs.actor.lr`)."""
    critic_lr: float = 3e-4
    """Adam step size of each critic (OmniSafe `model_cfgs.critic.lr`)."""
    linear_lr_decay: bool = True
    """Decay the actor's step size linearly to 0 over the rollouts (OmniSafe `linear_lr_decay`)."""
    update_iters: int = 40
    """Passes over each rollout (OmniSafe `update_iters`)."""
    batch_size: int = 64
    """Minibatch size; each pass drops the remainder of a fresh permutation (OmniSafe `batch_size`)."""
    target_kl: float = 0.02
    """With `kl_early_stop`: the passes stop once the mean KL(old || new) exceeds this (OmniSafe `target_kl`)."""
    kl_early_stop: bool = True
    """Stop the passes over a rollout early on `target_kl` (OmniSafe `kl_early_stop`)."""
    max_grad_norm: float = 40.0
    """Gradients of the actor and of each critic are clipped to this global norm (OmniSafe `max_grad_norm`)."""
    critic_norm_coef: float = 0.001
    """L2 penalty coefficient on each critic's parameters (OmniSafe `critic_norm_coef`)."""
    entropy_coef: float = 0.0
    """Entropy bonus in the actor loss (OmniSafe `entropy_coef`)."""
    standardize_cost_adv: bool = False
    """Divide the (centred) cost advantages by their std too; False: only centred (OmniSafe `standardized_cost_adv`).
    The reward advantages are always standardised (OmniSafe `standardized_rew_adv`)."""

    @property
    def rollout_steps(self) -> int:
        """Env steps per rollout, over all parallel envs."""
        return self.num_envs * self.num_steps

    @property
    def chunks(self) -> int:
        """Chunks in training: the whole rollouts of `total_steps`, in chunks of `chunk_rollouts`."""
        return max(1, self.total_steps // (self.rollout_steps * self.chunk_rollouts))

    @property
    def rollouts(self) -> int:
        """Rollouts (updates) in training."""
        return self.chunks * self.chunk_rollouts

    def _checks(self) -> tuple[dict[str, bool], dict[str, str]]:
        checks = {
            "total_steps": integer(self.total_steps) and self.total_steps >= self.rollout_steps * self.chunk_rollouts,
            "num_envs": integer(self.num_envs),
            "num_steps": integer(self.num_steps),
            "chunk_rollouts": integer(self.chunk_rollouts),
            "constraint": self.constraint in CONSTRAINTS,
            "gamma": 0 <= self.gamma < 1,
            "cost_gamma": 0 <= self.cost_gamma < 1,
            "lam": 0 <= self.lam <= 1,
            "lam_c": 0 <= self.lam_c <= 1,
            "actor_hidden": widths(self.actor_hidden, empty=True),
            "critic_hidden": widths(self.critic_hidden, empty=True),
            "activation": self.activation in ACTIVATIONS,
            "actor_lr": self.actor_lr > 0,
            "critic_lr": self.critic_lr > 0,
            "update_iters": integer(self.update_iters),
            "batch_size": integer(self.batch_size) and self.batch_size <= self.rollout_steps,
            "target_kl": self.target_kl > 0,
            "max_grad_norm": self.max_grad_norm > 0,
            "critic_norm_coef": self.critic_norm_coef >= 0,
            "entropy_coef": self.entropy_coef >= 0,
        }
        allowed = {
            "total_steps": f"an integer >= num_envs * num_steps * chunk_rollouts ({self.rollout_steps * self.chunk_rollouts})",
            "num_envs": "an integer >= 1",
            "num_steps": "an integer >= 1",
            "chunk_rollouts": "an integer >= 1",
            "constraint": ", ".join(CONSTRAINTS),
            "gamma": "in [0, 1)",
            "cost_gamma": "in [0, 1)",
            "lam": "in [0, 1]",
            "lam_c": "in [0, 1]",
            "actor_hidden": "a tuple of integers >= 1",
            "critic_hidden": "a tuple of integers >= 1",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "update_iters": "an integer >= 1",
            "batch_size": f"an integer in [1, num_envs * num_steps ({self.rollout_steps})]",
            "critic_norm_coef": ">= 0",
            "entropy_coef": ">= 0",
        }
        return checks, allowed

    def validate(self) -> None:
        """Raises BarraxError naming the first bad field and what is allowed."""
        check_fields(self, "on-policy", *self._checks())


# ---------------------------------------------------------------------------------------------------------------
# Networks


class GaussianActor(eqx.Module):
    """pi(a | obs) = N(mean, std) over the action scaled to [-1, 1]; actions in env units, for unbatched obs.

    A scaled action u maps to centre + half * u in env units (centre, half: the box's midpoint and half-width);
    `sample`, `mean` and `log_prob` use such unclipped env-unit actions, the log-density being that of u.
    `actor(obs)` is the deterministic policy clip(mean(obs), low, high), the deployable controller.
    """

    mlp: MLP
    log_std: jax.Array
    low: jax.Array
    high: jax.Array

    def __init__(
        self,
        obs_dim: int,
        low,
        high,
        hidden: tuple[int, ...] = (64, 64),
        activation: str = "tanh",
        log_std_init: float = 0.0,
        *,
        key: jax.Array,
    ):
        self.low = jnp.asarray(low, jnp.float32).reshape(-1)
        self.high = jnp.asarray(high, jnp.float32).reshape(-1)
        self.mlp = MLP(int(obs_dim), int(self.low.shape[0]), hidden, activation, key=key)
        self.log_std = jnp.full(self.low.shape, log_std_init, jnp.float32)

    @property
    def obs_dim(self) -> int:
        n = self.mlp.layers[0].in_features
        assert isinstance(n, int)  # barrax.nn.MLP's layers take vectors
        return n

    def _box(self) -> tuple[jax.Array, jax.Array]:
        low, high = jax.lax.stop_gradient(self.low), jax.lax.stop_gradient(self.high)
        return 0.5 * (high + low), 0.5 * (high - low)

    def scaled(self, action: jax.Array) -> jax.Array:
        """An env-unit action as the scaled u (low -> -1, high -> +1)."""
        centre, half = self._box()
        return (action - centre) / half

    def unscaled(self, u: jax.Array) -> jax.Array:
        """A scaled action u in env units."""
        centre, half = self._box()
        return centre + half * u

    def mean(self, obs: Float[Array, " d"]) -> jax.Array:
        """The Gaussian's mean in env units (unclipped)."""
        return self.unscaled(self.mlp(obs))

    def log_prob(self, obs: Float[Array, " d"], action: jax.Array) -> jax.Array:
        """log pi(action | obs), the density of the scaled action u, summed over action dimensions."""
        z = (self.scaled(action) - self.mlp(obs)) * jnp.exp(-self.log_std)
        return jnp.sum(-0.5 * z**2 - self.log_std - 0.5 * math.log(2 * math.pi))

    def sample(self, key: jax.Array, obs: Float[Array, " d"]) -> tuple[jax.Array, jax.Array]:
        """`(action, logp)`: an unclipped action in env units drawn from pi(. | obs) and its log-probability."""
        mu = self.mlp(obs)
        eps = jax.random.normal(key, mu.shape, mu.dtype)
        logp = jnp.sum(-0.5 * eps**2 - self.log_std - 0.5 * math.log(2 * math.pi))
        return self.unscaled(mu + jnp.exp(self.log_std) * eps), logp

    def kl(self, other: GaussianActor, obs: jax.Array) -> jax.Array:
        """KL(self || other) of the two Gaussians at `obs` (summed over action dimensions), averaged over the
        states if `obs` is a batch (n, d)."""
        if obs.ndim == 2:
            return jnp.mean(jax.vmap(self.kl, in_axes=(None, 0))(other, obs))
        m1, m2, s1, s2 = self.mlp(obs), other.mlp(obs), self.log_std, other.log_std
        return jnp.sum(s2 - s1 + (jnp.exp(2 * s1) + (m1 - m2) ** 2) / (2 * jnp.exp(2 * s2)) - 0.5)

    def entropy(self) -> jax.Array:
        """The entropy of the scaled Gaussian (state-independent)."""
        return jnp.sum(self.log_std + 0.5 * math.log(2 * math.pi * math.e))

    def clip(self, action: jax.Array) -> jax.Array:
        """An env-unit action clipped to the box, as the env is stepped with it."""
        return jnp.clip(action, jax.lax.stop_gradient(self.low), jax.lax.stop_gradient(self.high))

    def __call__(self, obs: Float[Array, " d"]) -> jax.Array:
        """The deterministic action clip(mean(obs), low, high) for one unbatched `obs`."""
        return self.clip(self.mean(jnp.asarray(obs, jnp.float32)))


def _trainable(actor: GaussianActor):
    """The filter of the actor's trained leaves: the mean MLP and the log-std, not the action box."""
    spec = jax.tree.map(eqx.is_inexact_array, actor)
    return eqx.tree_at(lambda a: (a.low, a.high), spec, (False, False))


def split(actor: GaussianActor) -> tuple[Any, Any]:
    """`(params, rest)`: the trained leaves (MLP, log-std) and the others (box); `eqx.combine` joins them."""
    return eqx.partition(actor, _trainable(actor))


class Critics(eqx.Module):
    """The value V(s) and the cost value V_c(s) on unbatched obs."""

    value: MLP
    cost: MLP

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], activation: str, *, key: jax.Array):
        kv, kc = jax.random.split(key)
        self.value = MLP(obs_dim, 1, hidden, activation, key=kv)
        self.cost = MLP(obs_dim, 1, hidden, activation, key=kc)

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.value(obs)[0], self.cost(obs)[0]


# ---------------------------------------------------------------------------------------------------------------
# Rollouts and advantages


class Envs(NamedTuple):
    """The parallel envs (states with a leading `num_envs` axis) and their running episodes."""

    state: EnvState
    ep_return: jax.Array
    ep_cost: jax.Array
    ep_length: jax.Array
    ep_unsafe: jax.Array


class Counts(NamedTuple):
    """Cumulative counts of real env steps, finished episodes, violations (info["unsafe"]) and unsafe episodes."""

    env_steps: jax.Array
    episodes: jax.Array
    violations: jax.Array
    unsafe_episodes: jax.Array


class Trajectory(NamedTuple):
    """A rollout, time-major (num_steps, num_envs, ...): `action` is the unclipped sample, `next_obs` the successor
    before any reset."""

    obs: jax.Array
    action: jax.Array
    logp: jax.Array
    reward: jax.Array
    cost: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    done: jax.Array
    unsafe: jax.Array
    t: jax.Array
    """The step's index within its episode (0 at a reset)."""


def reset(env: SafeEnv, key: jax.Array, num_envs: int) -> Envs:
    """`num_envs` freshly reset envs."""
    n = num_envs
    state = jax.vmap(env.reset)(jax.random.split(key, n))
    zf = jnp.zeros((n,), jnp.float32)
    return Envs(state, zf, zf, jnp.zeros((n,), jnp.int32), jnp.zeros((n,), bool))


def zero_counts() -> Counts:
    z = jnp.zeros((), jnp.int32)
    return Counts(z, z, z, z)


def rollout(
    env: SafeEnv, actor: GaussianActor, envs: Envs, key: jax.Array, num_steps: int, cost: Cost | None = None
) -> tuple[Envs, Trajectory, dict[str, jax.Array]]:
    """Step every env of `envs` `num_steps` times with actions sampled from `actor`, resetting each when done.

    Args:
        env: the functional env (its `step` gets the sampled action clipped to the box).
        actor: the sampling policy.
        envs: the envs and their running episodes.
        key: the rollout's randomness.
        num_steps: steps per env (static).
        cost: the cost hook (default `info_cost`).

    Returns:
        `(envs, trajectory, stats)`: the envs after the rollout, the time-major `Trajectory`, and the rollout's sums
        (int32 or float32 scalars): steps, episodes, violations, unsafe_episodes, return_sum, cost_sum, length_sum
        (over the episodes that finished), step_cost_sum (over all steps) and nonfinite (transitions whose next
        observation, reward or cost is NaN or inf).
    """
    cost = info_cost if cost is None else cost
    n = envs.ep_return.shape[0]

    def step(envs: Envs, k):
        k_act, k_step, k_reset = jax.random.split(k, 3)
        obs = jax.vmap(env.observe)(envs.state)
        action, logp = jax.vmap(actor.sample)(jax.random.split(k_act, n), obs)
        executed = jax.vmap(actor.clip)(action)
        nxt, reward, done, info = jax.vmap(env.step)(jax.random.split(k_step, n), envs.state, executed)
        next_obs = jax.vmap(env.observe)(nxt)
        c = jax.vmap(cost)(obs, executed, next_obs, info).astype(jnp.float32)
        unsafe = jnp.asarray(info["unsafe"], bool)
        ep_return, ep_cost = envs.ep_return + reward, envs.ep_cost + c
        ep_length, ep_unsafe = envs.ep_length + 1, envs.ep_unsafe | unsafe
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        state = jax.tree.map(lambda f, x: jnp.where(jnp.reshape(done, (n,) + (1,) * (x.ndim - 1)), f, x), fresh, nxt)
        bad = ~(jnp.all(jnp.isfinite(next_obs), axis=-1) & jnp.isfinite(reward) & jnp.isfinite(c))
        stats = {
            "episodes": jnp.sum(done.astype(jnp.int32)),
            "violations": jnp.sum(unsafe.astype(jnp.int32)),
            "unsafe_episodes": jnp.sum((done & ep_unsafe).astype(jnp.int32)),
            "return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)),
            "cost_sum": jnp.sum(jnp.where(done, ep_cost, 0.0)),
            "length_sum": jnp.sum(jnp.where(done, ep_length, 0)),
            "step_cost_sum": jnp.sum(c),
            "nonfinite": jnp.sum(bad.astype(jnp.int32)),
        }
        new = Envs(
            state,
            jnp.where(done, 0.0, ep_return),
            jnp.where(done, 0.0, ep_cost),
            jnp.where(done, 0, ep_length),
            jnp.where(done, False, ep_unsafe),
        )
        traj = Trajectory(
            obs,
            action,
            logp,
            reward.astype(jnp.float32),
            c,
            next_obs,
            info["terminated"],
            info["truncated"],
            done,
            unsafe,
            envs.state.t,
        )
        return new, (traj, stats)

    envs, (traj, per_step) = jax.lax.scan(step, envs, jax.random.split(key, num_steps))
    stats = {k: jnp.sum(v) for k, v in per_step.items()}
    stats["steps"] = jnp.asarray(num_steps * n, jnp.int32)
    return envs, traj, stats


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """GAE(lambda) advantages and returns-to-go targets (advantage + value) along the leading time axis.

    delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t), A_t = delta_t + gamma lam (1 - done_t) A_{t+1}: a
    truncated step bootstraps on the value of its true successor `next_value` (taken before any reset), a terminated
    one does not, and no advantage runs on across an episode end; the last step bootstraps on its successor.
    """
    not_term = 1.0 - terminated.astype(jnp.float32)
    not_done = 1.0 - done.astype(jnp.float32)
    delta = reward + gamma * not_term * next_value - value

    def back(adv_next, x):
        d, nd = x
        adv = d + gamma * lam * nd * adv_next
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, not_done), reverse=True)
    return adv, adv + value


class Batch(NamedTuple):
    """One rollout prepared for an update, flattened to N = num_steps * num_envs samples.

    `adv_r` is standardised, `adv_c` centred (and standardised with `standardize_cost_adv`); `jc` is the measured
    constraint value (see `OnPolicyConfig.constraint`); `cost_scale` turns a per-step cost surrogate into the
    constraint's units (the mean episode length for `episode`, 1 for `step` and `state`); `lr_scale` multiplies the actor's step
    size (the linear decay)."""

    obs: jax.Array
    action: jax.Array
    logp: jax.Array
    adv_r: jax.Array
    adv_c: jax.Array
    target_r: jax.Array
    target_c: jax.Array
    jc: jax.Array
    cost_scale: jax.Array
    lr_scale: jax.Array


def prepare(
    critics: Critics,
    traj: Trajectory,
    stats: Mapping[str, jax.Array],
    cfg: OnPolicyConfig,
    last: Measure,
    lr_scale,
    horizon: int,
) -> tuple[Batch, Measure]:
    """The update's `Batch` of a rollout, and the constraint measure carried to the next rollout.

    With `constraint="episode"` and no episode finished in the rollout, the previous rollout's measure is used;
    `horizon` (the env's episode length, static) bounds the time steps of `constraint="state"`."""
    t, n = traj.reward.shape
    flat = lambda x: x.reshape((t * n,) + x.shape[2:])
    v, vc = jax.vmap(critics)(flat(traj.obs))
    nv, nvc = jax.vmap(critics)(flat(traj.next_obs))
    shape = lambda x: x.reshape(t, n)
    adv_r, target_r = gae(traj.reward, shape(v), shape(nv), traj.terminated, traj.done, cfg.gamma, cfg.lam)
    adv_c, target_c = gae(traj.cost, shape(vc), shape(nvc), traj.terminated, traj.done, cfg.cost_gamma, cfg.lam_c)
    adv_r, adv_c = flat(adv_r), flat(adv_c)
    adv_r = (adv_r - jnp.mean(adv_r)) / (jnp.std(adv_r) + 1e-8)
    adv_c = adv_c - jnp.mean(adv_c)
    if cfg.standardize_cost_adv:
        adv_c = adv_c / (jnp.std(adv_c) + 1e-8)
    episodes = stats["episodes"]
    finished = episodes > 0
    if cfg.constraint == "episode":
        jc = jnp.where(finished, stats["cost_sum"] / jnp.maximum(episodes, 1), last.jc)
        scale = jnp.where(finished, stats["length_sum"] / jnp.maximum(episodes, 1), last.cost_scale).astype(jnp.float32)
    elif cfg.constraint == "state":
        t_flat = jnp.clip(flat(traj.t), 0, horizon - 1)
        sums = jax.ops.segment_sum(flat(traj.cost), t_flat, num_segments=horizon)
        seen = jax.ops.segment_sum(jnp.ones_like(t_flat, jnp.float32), t_flat, num_segments=horizon)
        jc = jnp.max(jnp.where(seen > 0, sums / jnp.maximum(seen, 1.0), -jnp.inf))
        scale = jnp.ones((), jnp.float32)
    else:
        jc = stats["step_cost_sum"] / stats["steps"]
        scale = jnp.ones((), jnp.float32)
    batch = Batch(
        flat(traj.obs),
        flat(traj.action),
        flat(traj.logp),
        adv_r,
        adv_c,
        flat(target_r),
        flat(target_c),
        jc.astype(jnp.float32),
        scale,
        jnp.asarray(lr_scale, jnp.float32),
    )
    return batch, Measure(batch.jc, scale)


class Measure(NamedTuple):
    """The last measured constraint value and cost scale (kept for a rollout in which no episode finished)."""

    jc: jax.Array
    cost_scale: jax.Array


# ---------------------------------------------------------------------------------------------------------------
# Optimisation helpers shared by the updates


def optimizer(cfg: OnPolicyConfig) -> optax.GradientTransformation:
    """Adam's direction with the gradient clipped to `max_grad_norm`; the caller scales it by -lr."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam())


def adam_step(module, grads, opt_state, lr, cfg: OnPolicyConfig):
    """`module` after one clipped Adam step of size `lr` along `grads` (a tree of the module's trained leaves)."""
    direction, opt_state = optimizer(cfg).update(grads, opt_state)
    return eqx.apply_updates(module, jax.tree.map(lambda d: -lr * d, direction)), opt_state


def critic_step(mlp: MLP, opt_state, obs: jax.Array, target: jax.Array, cfg: OnPolicyConfig):
    """One Adam step of a critic on mean((V(obs) - target)^2) + critic_norm_coef * |params|^2; `(mlp, opt, loss)`."""

    def loss_fn(m):
        mse = jnp.mean((jax.vmap(m)(obs)[:, 0] - target) ** 2)
        return mse + cfg.critic_norm_coef * sum(jnp.sum(p**2) for p in jax.tree.leaves(eqx.filter(m, eqx.is_array)))

    loss, grads = eqx.filter_value_and_grad(loss_fn)(mlp)
    mlp, opt_state = adam_step(mlp, grads, opt_state, cfg.critic_lr, cfg)
    return mlp, opt_state, loss


def fit_critics(learner: Learner, batch: Batch, idx: jax.Array, cfg: OnPolicyConfig) -> tuple[Learner, dict]:
    """One step of each critic on the minibatch `idx` (V on target_r, V_c on target_c)."""
    obs = batch.obs[idx]
    v, opt_v, loss_v = critic_step(learner.critics.value, learner.critic_opt[0], obs, batch.target_r[idx], cfg)
    c, opt_c, loss_c = critic_step(learner.critics.cost, learner.critic_opt[1], obs, batch.target_c[idx], cfg)
    critics = eqx.tree_at(lambda cr: (cr.value, cr.cost), learner.critics, (v, c))
    return learner._replace(critics=critics, critic_opt=(opt_v, opt_c)), {"value_loss": loss_v, "cost_value_loss": loss_c}


def actor_step(learner: Learner, loss_fn: Callable[[GaussianActor], jax.Array], cfg: OnPolicyConfig, lr_scale):
    """One clipped Adam step of the actor's trained leaves on `loss_fn(actor)`; `(learner, loss)`."""
    params, rest = split(learner.actor)
    loss, grads = jax.value_and_grad(lambda p: loss_fn(eqx.combine(p, rest)))(params)
    params, opt = adam_step(params, grads, learner.actor_opt, cfg.actor_lr * lr_scale, cfg)
    return learner._replace(actor=eqx.combine(params, rest), actor_opt=opt), loss


def passes(
    cfg: OnPolicyConfig,
    carry,
    n: int,
    key: jax.Array,
    minibatch: Callable[[Any, jax.Array], tuple[Any, dict[str, jax.Array]]],
    kl: Callable[[Any], jax.Array] | None = None,
):
    """`cfg.update_iters` passes over `n` samples in minibatches of `cfg.batch_size` (each pass a fresh permutation,
    its remainder dropped): `minibatch(carry, idx) -> (carry, losses)`.

    With `kl` (`kl(carry) -> scalar`, evaluated after each pass) and `cfg.kl_early_stop`, the remaining passes are
    skipped once it exceeds `cfg.target_kl` (OmniSafe's early stop). Returns `(carry, metrics)`: the losses averaged
    over the passes run, `kl` after the last pass run (NaN without `kl`), and `passes` (how many ran)."""
    m = n // cfg.batch_size

    def one_pass(carry, k):
        idx = jax.random.permutation(k, n)[: m * cfg.batch_size].reshape(m, cfg.batch_size)
        carry, losses = jax.lax.scan(minibatch, carry, idx)
        return carry, jax.tree.map(jnp.mean, losses)

    shapes = jax.eval_shape(one_pass, carry, key)[1]
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def body(state, k):
        carry, stopped, last_kl, sums, ran = state

        def run(c):
            c, losses = one_pass(c, k)
            return c, losses, (kl(c) if kl is not None else jnp.nan)

        def skip(c):
            return c, zeros, last_kl

        carry, losses, new_kl = jax.lax.cond(stopped, skip, run, carry)
        sums = jax.tree.map(lambda a, b: a + b, sums, losses)
        ran = ran + jnp.where(stopped, 0, 1)
        stop = stopped | (cfg.kl_early_stop & (kl is not None) & (new_kl > cfg.target_kl))
        return (carry, stop, new_kl, sums, ran), None

    init = (carry, jnp.zeros((), bool), jnp.asarray(jnp.nan, jnp.float32), zeros, jnp.zeros((), jnp.int32))
    (carry, _, last_kl, sums, ran), _ = jax.lax.scan(body, init, jax.random.split(key, cfg.update_iters))
    metrics = {k: v / jnp.maximum(ran, 1) for k, v in sums.items()}
    return carry, {**metrics, "kl": last_kl, "passes": ran.astype(jnp.float32)}


# ---------------------------------------------------------------------------------------------------------------
# Behaviour cloning


def clone(
    actor: GaussianActor,
    target: Callable[[jax.Array], jax.Array],
    states: Float[Array, "n d"],
    steps: int,
    lr: float,
    key: jax.Array,
    batch_size: int = 256,
) -> GaussianActor:
    """The actor with its mean fitted to the controller `target(obs) -> action` on `states` by regression.

    Minimises mean |u(s) - u_target(s)|^2 in the scaled action space (u_target: `target`'s action clipped to the
    box), with `steps` Adam steps of size `lr` on minibatches of `batch_size` states drawn with `key`. The log-std is
    left as it is. Why: CPO starts "from the same initial safe policy" as the other methods.

    Raises:
        BarraxError: `states` is not (n, obs_dim), or `steps` < 0."""
    states = jnp.asarray(states, jnp.float32)
    if states.ndim != 2 or states.shape[1] != actor.obs_dim:
        raise BarraxError(f"clone needs states of shape (n, {actor.obs_dim}), got {states.shape}")
    if int(steps) != steps or steps < 0:
        raise BarraxError(f"clone needs a whole number of steps >= 0, got {steps!r}")
    goal = jax.vmap(lambda s: actor.scaled(actor.clip(jnp.asarray(target(s), jnp.float32).reshape(-1))))(states)
    return _clone(actor, goal, states, int(steps), float(lr), key, min(batch_size, states.shape[0]))


@eqx.filter_jit
def _clone(actor: GaussianActor, goal, states, steps: int, lr: float, key, batch_size: int):
    mlp_opt = optax.adam(lr)
    state = mlp_opt.init(eqx.filter(actor.mlp, eqx.is_array))

    def step(carry, k):
        mlp, opt_state = carry
        idx = jax.random.randint(k, (batch_size,), 0, states.shape[0])

        def loss(m):
            return jnp.mean(jnp.sum((jax.vmap(m)(states[idx]) - goal[idx]) ** 2, axis=-1))

        value, grads = eqx.filter_value_and_grad(loss)(mlp)
        updates, opt_state = mlp_opt.update(grads, opt_state)
        return (eqx.apply_updates(mlp, updates), opt_state), value

    (mlp, _), _ = jax.lax.scan(step, (actor.mlp, state), jax.random.split(key, steps))
    return eqx.tree_at(lambda a: a.mlp, actor, mlp)


# ---------------------------------------------------------------------------------------------------------------
# The learner and the chunked loop


class Learner(NamedTuple):
    """The networks and optimiser states of one on-policy learner; `multiplier` is its algorithm's own state (a
    Lagrange state for PPO-L and FOCOPS, the last dual variables for CPO)."""

    actor: GaussianActor
    critics: Critics
    actor_opt: optax.OptState
    critic_opt: tuple[optax.OptState, optax.OptState]
    multiplier: Any


class Algorithm(NamedTuple):
    """What makes one on-policy learner: its name (in messages), the initial `multiplier` state, and the update.

    `update(cfg, learner, batch, key) -> (learner, metrics)` trains on one prepared rollout (pure, jittable;
    `metrics` scalars, averaged over a chunk's rollouts, except names ending in `_max`, maximised);
    `report(multiplier) -> dict` names the multiplier state's values for the metrics rows."""

    name: str
    init_multiplier: Callable[[Any], Any]
    update: Callable[[Any, Learner, Batch, jax.Array], tuple[Learner, dict[str, jax.Array]]]
    report: Callable[[Any], dict[str, jax.Array]]


class LoopState(NamedTuple):
    """The training loop's state: the learner, the envs, the cumulative counts, the key, the rollouts done and the
    last constraint measure."""

    learner: Learner
    envs: Envs
    counts: Counts
    key: jax.Array
    rollouts: jax.Array
    measure: Measure


class Result(NamedTuple):
    """A trained on-policy learner: the final actor (with a leading seed axis if the keys were stacked), the final
    loop state and one metrics row per chunk (see `Runner.chunk`)."""

    actor: GaussianActor
    state: LoopState
    rows: list[dict[str, np.ndarray]]


class Runner:
    """One algorithm on one env with one config: `init(key, actor)`, then `chunk(state)` repeatedly (both pure;
    `traces` counts the traces of `chunk`)."""

    def __init__(self, algo: Algorithm, env: SafeEnv, cfg: OnPolicyConfig, cost: Cost | None = None):
        self.algo, self.env, self.cfg, self.cost = algo, env, cfg, cost
        self.traces = 0

    def fresh_actor(self, key: jax.Array) -> GaussianActor:
        cfg, box = self.cfg, self.env.action_space
        assert isinstance(box, Box)
        return GaussianActor(self.obs_dim, box.low, box.high, cfg.actor_hidden, cfg.activation, cfg.log_std_init, key=key)

    @property
    def obs_dim(self) -> int:
        return int(jax.eval_shape(lambda k: self.env.observe(self.env.reset(k)), jax.random.key(0)).shape[0])

    def init(self, key: jax.Array, actor: GaussianActor | None = None) -> LoopState:
        """The loop state before the first chunk; `actor` (None: a fresh one) starts the training."""
        cfg = self.cfg
        k_actor, k_critic, k_env, k_run = jax.random.split(key, 4)
        actor = self.fresh_actor(k_actor) if actor is None else actor
        critics = Critics(self.obs_dim, cfg.critic_hidden, cfg.activation, key=k_critic)
        opt = optimizer(cfg)
        learner = Learner(
            actor,
            critics,
            opt.init(split(actor)[0]),
            (opt.init(eqx.filter(critics.value, eqx.is_array)), opt.init(eqx.filter(critics.cost, eqx.is_array))),
            self.algo.init_multiplier(cfg),
        )
        horizon = jnp.asarray(float(self.env.spec.horizon), jnp.float32)
        measure = Measure(jnp.zeros((), jnp.float32), horizon)
        return LoopState(learner, reset(self.env, k_env, cfg.num_envs), zero_counts(), k_run, jnp.zeros((), jnp.int32), measure)

    def _iteration(self, ls: LoopState, _):
        cfg = self.cfg
        key, k_roll, k_upd = jax.random.split(ls.key, 3)
        envs, traj, stats = rollout(self.env, ls.learner.actor, ls.envs, k_roll, cfg.num_steps, self.cost)
        lr_scale = 1.0 - ls.rollouts / cfg.rollouts if cfg.linear_lr_decay else 1.0
        batch, measure = prepare(ls.learner.critics, traj, stats, cfg, ls.measure, lr_scale, self.env.spec.horizon)
        learner, metrics = self.algo.update(cfg, ls.learner, batch, k_upd)
        c = ls.counts
        counts = Counts(
            c.env_steps + stats["steps"],
            c.episodes + stats["episodes"],
            c.violations + stats["violations"],
            c.unsafe_episodes + stats["unsafe_episodes"],
        )
        new = LoopState(learner, envs, counts, key, ls.rollouts + 1, measure)
        return new, ({**metrics, "jc": batch.jc}, stats)

    def chunk(self, ls: LoopState) -> tuple[LoopState, dict[str, jax.Array]]:
        """`cfg.chunk_rollouts` rollouts, each followed by its update; the new state and the chunk's metrics row.

        Row: env_steps, episodes, violations, unsafe_episodes (cumulative since `init`); chunk_episodes,
        chunk_violations, nonfinite (transitions with NaN or inf in the chunk); episode_return, episode_cost,
        episode_length (means over the episodes finished in the chunk, NaN if none); step_cost (mean cost per step);
        jc (the constraint measure of the chunk's last rollout); the algorithm's multiplier values after the chunk;
        and its update metrics averaged over the chunk's rollouts (maximised for names ending in `_max`)."""
        self.traces += 1
        new, (m, stats) = jax.lax.scan(self._iteration, ls, None, length=self.cfg.chunk_rollouts)
        s = {k: jnp.sum(v) for k, v in stats.items()}
        eps = s["episodes"]
        per_episode = lambda x: jnp.where(eps > 0, x / jnp.maximum(eps, 1), jnp.nan)
        jc = m.pop("jc")
        row = {
            "env_steps": new.counts.env_steps,
            "episodes": new.counts.episodes,
            "violations": new.counts.violations,
            "unsafe_episodes": new.counts.unsafe_episodes,
            "chunk_episodes": eps,
            "chunk_violations": s["violations"],
            "nonfinite": s["nonfinite"],
            "episode_return": per_episode(s["return_sum"]),
            "episode_cost": per_episode(s["cost_sum"]),
            "episode_length": per_episode(s["length_sum"].astype(jnp.float32)),
            "step_cost": s["step_cost_sum"] / s["steps"],
            "jc": jc[-1],
            **self.algo.report(new.learner.multiplier),
            **{k: (jnp.max(v) if k.endswith("_max") else jnp.nanmean(v)) for k, v in m.items()},
        }
        return new, row


@functools.lru_cache(maxsize=16)
def _compiled(algo: Algorithm, env: SafeEnv, cfg: OnPolicyConfig, cost: Cost | None, seeds: bool):
    """One runner and its jitted chunk per (algorithm, env, config, cost hook, seed axis)."""
    runner = Runner(algo, env, cfg, cost)
    return runner, eqx.filter_jit(jax.vmap(runner.chunk) if seeds else runner.chunk)


def _check_key(key) -> jax.Array:
    # jax.dtypes.issubdtype is public; jax re-exports it without `as`, which pyright reads as private
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):  # pyright: ignore[reportPrivateImportUsage]
        raise BarraxError("train needs a typed key from jax.random.key(seed) (or a 1-D stack of them, one per seed)")
    key = jnp.asarray(key)
    if key.ndim > 1:
        raise BarraxError(f"key must be one key or a 1-D stack of keys (one per seed), got shape {key.shape}")
    return key


def run(
    algo: Algorithm,
    env: SafeEnv,
    cfg: OnPolicyConfig,
    key: jax.Array,
    *,
    cost: Cost | None = None,
    init_actor: GaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> Result:
    """Train `algo` on `env` for `cfg.chunks` chunks of `cfg.chunk_rollouts` rollouts; the algorithms' `train`.

    Args:
        algo: the algorithm (its update).
        env: a functional env with a Box action space and 1-D observations.
        cfg: the algorithm's config (validated here).
        key: `jax.random.key(seed)`, or a 1-D stack of keys to train one seed per key, vmapped in one jitted chunk.
        cost: the cost hook `cost(obs, action, next_obs, info)` (default `info["cost"]`).
        init_actor: the actor to start from (e.g. `clone`d from a safe controller), shared by every seed; None: a
            fresh one per seed.
        progress: `progress(done, total)` between chunks.
        checkpointing: checkpoint the loop state every interval; with `resume`, continue from the newest checkpoint
            (bit-identical to the uninterrupted run).

    Returns:
        `Result(actor, state, rows)`, with a leading seed axis on the actor, the state and each row's values if `key`
        is a stack.

    Raises:
        BarraxError: a bad config, key, env (not a Box action space) or `init_actor`; the env produced NaN or inf
            (naming the env and the env step); an update's loss or KL turned NaN or inf.
    """
    cfg.validate()
    key = _check_key(key)
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"{algo.name} needs a Box (continuous) action space; {env.id} has {env.action_space.describe()}")
    seeds = key.ndim == 1
    runner, chunk = _compiled(algo, env, cfg, cost, seeds)
    if init_actor is not None:
        box = env.action_space
        same_box = np.array_equal(np.asarray(init_actor.low), np.asarray(box.low, np.float32)) and np.array_equal(
            np.asarray(init_actor.high), np.asarray(box.high, np.float32)
        )
        if init_actor.obs_dim != runner.obs_dim or not same_box:
            raise BarraxError(
                f"init_actor is for obs_dim {init_actor.obs_dim} and actions {np.asarray(init_actor.low)}..."
                f"{np.asarray(init_actor.high)}; {env.id} has obs_dim {runner.obs_dim} and {box.describe()}"
            )
    init = jax.vmap(runner.init, in_axes=(0, None)) if seeds else runner.init
    state = init(key, init_actor)

    def check(_, row):
        steps = row["env_steps"]
        if np.any(row["nonfinite"] > 0):
            raise BarraxError(
                f"{algo.name}: the env {env.id} produced NaN or inf (next observation, reward or cost) in "
                f"{np.sum(row['nonfinite'])} transition(s) by env step {np.max(steps)}"
            )
        for name, v in row.items():
            if name.endswith("loss") or name == "kl":
                values = np.asarray(v)
                if not np.all(np.isfinite(values)):
                    raise BarraxError(f"{algo.name} diverged on {env.id}: {name} is {values} at env step {np.max(steps)}")

    state, rows = run_chunks(lambda s, _: chunk(s), state, cfg.chunks, check=check, progress=progress, checkpoints=checkpointing)
    return Result(state.learner.actor, state, rows)
