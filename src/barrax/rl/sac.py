"""Soft Actor-Critic (Haarnoja et al. 2018, automatic temperature) as pure, jittable functions and a `lax.scan` loop.

Defaults are the SAC inside CRABS (`SafeSACTrainer2`, the `rlz` SAC): a TanhGaussian actor MLP (64, 64), twin Q
MLPs (256, 256) on [s, a], Adam 3e-4 for actor, critics and temperature, gamma 0.99, batch 256, Polyak tau 0.005,
log alpha learned towards the target entropy -|A| from log alpha = 0 (alpha = 1.0, the same start as CleanRL's
`sac_continuous_action.py`), log-std clamped to [-20, 2], ReLU.

Actions. The actor samples u ~ N(mean, std) and squashes tanh(u) in [-1, 1]; that is rescaled affinely to the
FULL action box `low..high` of the env (CRABS' code rescales to [-1, 1] then clips to the env's [-1, 1], which
leaves only a third of the cart-pole's range usable; that is not repeated here). Log-probabilities and entropies
are those of the squashed action in [-1, 1], so the target entropy -|A| means the same for any box. Critics and
the `violation` hook take actions in env units (what the env receives and the replay stores).

One gradient step (`update`) is, in order: the critics on the soft Bellman target (bootstrapping unless `done`,
which means terminated, so a time limit is bootstrapped through), the actor on the updated critics, the
temperature on the actor's fresh samples, then the Polyak average of the target critics. Two hooks give CRABS'
modified SAC: `weight` (per-transition weights of the critic loss: CRABS masks it to certified transitions) and
`violation` (u(obs, action) > 0 replaces Q in the actor objective by -penalty - u).

`train` runs `num_envs` vmapped envs in a jitted scan: one iteration steps every env once, stores the
transitions, and takes `updates_per_step * num_envs` gradient steps; actions are uniform in the box until
`learning_starts`. Every env step, finished episode and violation is counted.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields
from .._errors import BarraxError
from .._tree import where
from ..data import replay
from ..envs import Box, EnvState, SafeEnv
from ..loop import run_chunks
from ..nn import ACTIVATIONS, MLP

Violation = Callable[[jax.Array, jax.Array], jax.Array]
"""`u(obs, action) -> scalar` on one unbatched transition; u > 0 marks an action the actor must not take."""

BATCH_KEYS = ("obs", "action", "reward", "next_obs", "done")


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters (defaults: the SAC of CRABS, `roosephu/crabs` `safe/safe_sac2.py` and `rlz`)."""

    total_steps: int = 1_000_000
    """Environment steps in training, summed over the parallel environments."""
    num_envs: int = 1
    """Parallel environments stepped once per loop iteration."""
    learning_starts: int = 10_000
    """Environment steps of uniformly random actions before the first gradient update (CRABS' `min_pool`)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (a multiple of `num_envs`)."""
    updates_per_step: float = 1.0
    """Gradient updates per environment step; `updates_per_step * num_envs` must be a whole number >= 1."""
    batch_size: int = 256
    """Transitions per gradient update."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics, applied after every update."""
    actor_lr: float = 3e-4
    """Adam step size of the actor."""
    critic_lr: float = 3e-4
    """Adam step size of the twin critics."""
    alpha_lr: float = 3e-4
    """Adam step size of log alpha."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the TanhGaussian actor MLP (output: mean and log-std per action dimension)."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each of the two Q MLPs on the concatenation [obs, action]."""
    activation: str = "relu"
    """Hidden activation of every MLP: elu, relu, tanh or silu."""
    log_std_min: float = -20.0
    """Lower clamp of the actor's log standard deviation (before tanh)."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log standard deviation."""
    init_alpha: float = 1.0
    """Initial temperature (CRABS and CleanRL both start from log alpha = 0)."""
    autotune: bool = True
    """Learn alpha towards `target_entropy`; if False alpha stays at `init_alpha`."""
    target_entropy: float | None = None
    """Target entropy of the squashed action in [-1, 1]^|A|; None means -|A|."""
    reward_scale: float = 1.0
    """Multiplies the reward in the critics' target (Haarnoja et al. 2018's reward scale): the temperature and, with
    a `violation` hook, the penalty act against Q in the reward's units times this. Returns are reported unscaled."""
    penalty: float = 1000.0
    """With a `violation` hook: the actor objective uses -penalty - u instead of Q where u > 0 (CRABS: 1000)."""
    penalty_grad: bool = True
    """With a `violation` hook: the actor follows -u's action gradient where u > 0 (the original). False: those
    samples are constants in the objective, so only certified samples move the actor."""
    chunk_steps: int = 50_000
    """Environment steps per jitted chunk (progress and metrics are reported between chunks)."""

    @property
    def iterations(self) -> int:
        return self.total_steps // self.num_envs

    @property
    def chunk_iterations(self) -> int:
        return max(1, min(self.chunk_steps, self.total_steps) // self.num_envs)

    @property
    def updates_per_iteration(self) -> int:
        return int(round(self.updates_per_step * self.num_envs))

    def validate(self) -> None:
        per_iteration = self.updates_per_step * self.num_envs
        checks = {
            "total_steps": self.total_steps >= self.num_envs > 0,
            "num_envs": self.num_envs > 0,
            "learning_starts": self.learning_starts >= 0,
            "buffer_size": self.buffer_size > 0 and self.buffer_size % max(self.num_envs, 1) == 0,
            "updates_per_step": per_iteration >= 1 and abs(per_iteration - round(per_iteration)) < 1e-9,
            "batch_size": self.batch_size > 0,
            "gamma": 0 <= self.gamma < 1,
            "tau": 0 < self.tau <= 1,
            "actor_lr": self.actor_lr > 0,
            "critic_lr": self.critic_lr > 0,
            "alpha_lr": self.alpha_lr > 0,
            "activation": self.activation in ACTIVATIONS,
            "log_std_min": self.log_std_min < self.log_std_max,
            "init_alpha": self.init_alpha > 0,
            "penalty": self.penalty >= 0,
            "reward_scale": self.reward_scale > 0,
            "chunk_steps": self.chunk_steps >= self.num_envs,
        }
        allowed = {
            "total_steps": f">= num_envs ({self.num_envs})",
            "num_envs": ">= 1",
            "learning_starts": ">= 0",
            "buffer_size": f"a positive multiple of num_envs ({self.num_envs})",
            "updates_per_step": "updates_per_step * num_envs a whole number >= 1",
            "gamma": "in [0, 1)",
            "tau": "in (0, 1]",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "log_std_min": "< log_std_max",
            "chunk_steps": f">= num_envs ({self.num_envs})",
        }
        check_fields(self, "SAC", checks, allowed)


class TanhGaussianActor(eqx.Module):
    """pi(a | obs): u ~ N(mean(obs), std(obs)), a = low + (tanh(u) + 1) / 2 * (high - low), on unbatched obs."""

    mlp: MLP
    low: tuple[float, ...] = eqx.field(static=True)
    high: tuple[float, ...] = eqx.field(static=True)
    log_std_min: float = eqx.field(static=True)
    log_std_max: float = eqx.field(static=True)

    def __init__(self, obs_dim: int, low, high, config: SACConfig, *, key: jax.Array):
        self.low, self.high = tuple(map(float, low)), tuple(map(float, high))
        self.mlp = MLP(obs_dim, 2 * len(self.low), config.actor_hidden, config.activation, key=key)
        self.log_std_min, self.log_std_max = float(config.log_std_min), float(config.log_std_max)

    @property
    def action_dim(self) -> int:
        return len(self.low)

    @property
    def obs_dim(self) -> int:
        n = self.mlp.layers[0].in_features
        assert isinstance(n, int)  # barrax.nn.MLP's layers take vectors, never equinox's "scalar"
        return n

    def rescale(self, squashed: jax.Array) -> jax.Array:
        """A squashed action in [-1, 1] to env units: -1 -> low, +1 -> high."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return low + 0.5 * (squashed + 1.0) * (high - low)

    def normalize(self, action: jax.Array) -> jax.Array:
        """An action in env units to [-1, 1] (the inverse of `rescale`)."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return 2.0 * (action - low) / (high - low) - 1.0

    def gaussian(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Mean and clamped log-std of the pre-tanh Gaussian."""
        out = self.mlp(obs)
        mean, log_std = out[: self.action_dim], out[self.action_dim :]
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    def sample(self, key: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A reparametrised action in env units and the log-probability of its squashed value in [-1, 1]."""
        mean, log_std = self.gaussian(obs)
        eps = jax.random.normal(key, mean.shape, mean.dtype)
        u = mean + jnp.exp(log_std) * eps
        gauss = -0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)
        log_jacobian = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stably
        return self.rescale(jnp.tanh(u)), jnp.sum(gauss - log_jacobian)

    def mean_action(self, obs: jax.Array) -> jax.Array:
        """The deterministic action tanh(mean) in env units (CRABS' `MeanPolicy`)."""
        return self.rescale(jnp.tanh(self.gaussian(obs)[0]))

    def __call__(self, obs: jax.Array) -> jax.Array:
        return self.mean_action(obs)


class TwinCritic(eqx.Module):
    """Two Q MLPs on [obs, normalised action]; `critic(obs, action) -> (2,)`, the action in env units."""

    q1: MLP
    q2: MLP
    low: tuple[float, ...] = eqx.field(static=True)
    high: tuple[float, ...] = eqx.field(static=True)

    def __init__(self, obs_dim: int, low, high, config: SACConfig, *, key: jax.Array):
        k1, k2 = jax.random.split(key)
        self.low, self.high = tuple(map(float, low)), tuple(map(float, high))
        size = obs_dim + len(self.low)
        self.q1 = MLP(size, 1, config.critic_hidden, config.activation, key=k1)
        self.q2 = MLP(size, 1, config.critic_hidden, config.activation, key=k2)

    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        x = jnp.concatenate([obs, 2.0 * (action - low) / (high - low) - 1.0])
        return jnp.stack([self.q1(x)[0], self.q2(x)[0]])

    def min_q(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return jnp.min(self(obs, action))


class SACState(NamedTuple):
    """The learner: actor, twin critics and their Polyak targets, log alpha, the three Adam states, update count."""

    actor: TanhGaussianActor
    critics: TwinCritic
    target_critics: TwinCritic
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array

    @property
    def alpha(self) -> jax.Array:
        return jnp.exp(self.log_alpha)


def _params(module):
    return eqx.filter(module, eqx.is_array)


def _check_box(action_low, action_high) -> tuple[tuple[float, ...], tuple[float, ...]]:
    low = np.atleast_1d(np.asarray(action_low, np.float64))
    high = np.atleast_1d(np.asarray(action_high, np.float64))
    if low.ndim != 1 or low.shape != high.shape or low.size == 0:
        raise BarraxError(f"action_low and action_high must be 1-D of the same length; got shapes {low.shape} and {high.shape}")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
        raise BarraxError(f"the action box needs finite low < high in every dimension; got low={low}, high={high}")
    return tuple(low.tolist()), tuple(high.tolist())


def init(key: jax.Array, obs_dim: int, action_low, action_high, cfg: SACConfig) -> SACState:
    """A fresh learner for observations of size `obs_dim` and actions in the box `action_low..action_high`."""
    cfg.validate()
    if int(obs_dim) != obs_dim or obs_dim < 1:
        raise BarraxError(f"obs_dim must be a positive integer, got {obs_dim!r}")
    low, high = _check_box(action_low, action_high)
    k_actor, k_critic = jax.random.split(key)
    actor = TanhGaussianActor(int(obs_dim), low, high, cfg, key=k_actor)
    critics = TwinCritic(int(obs_dim), low, high, cfg, key=k_critic)
    log_alpha = jnp.asarray(math.log(cfg.init_alpha), jnp.float32)
    return SACState(
        actor=actor,
        critics=critics,
        target_critics=critics,
        log_alpha=log_alpha,
        actor_opt=optax.adam(cfg.actor_lr).init(_params(actor)),
        critic_opt=optax.adam(cfg.critic_lr).init(_params(critics)),
        alpha_opt=optax.adam(cfg.alpha_lr).init(log_alpha),
        step=jnp.zeros((), jnp.int32),
    )


def _actor_of(state_or_actor) -> TanhGaussianActor:
    return state_or_actor.actor if isinstance(state_or_actor, SACState) else state_or_actor


def act(state_or_actor: SACState | TanhGaussianActor, key: jax.Array, obs: jax.Array, deterministic: bool = False):
    """One action in env units for one unbatched `obs`: a sample of pi, or tanh(mean) if `deterministic`."""
    actor = _actor_of(state_or_actor)
    return actor.mean_action(obs) if deterministic else actor.sample(key, obs)[0]


def mean_action(state_or_actor: SACState | TanhGaussianActor, obs: jax.Array) -> jax.Array:
    """The deterministic action tanh(mean(obs)) in env units, for one unbatched `obs`."""
    return _actor_of(state_or_actor).mean_action(obs)


def check_batch(batch: Mapping[str, jax.Array], obs_dim: int, action_dim: int, weight=None) -> int:
    """Raise `BarraxError` unless `batch` holds `BATCH_KEYS` with consistent shapes; returns the batch size."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise BarraxError(f"SAC batch lacks {', '.join(missing)}; it needs {', '.join(BATCH_KEYS)}, got {sorted(batch)}")
    obs_shape = jnp.shape(batch["obs"])
    if len(obs_shape) != 2 or obs_shape[1] != obs_dim:
        raise BarraxError(f"SAC batch['obs'] must have shape (B, {obs_dim}), got {obs_shape}")
    b = obs_shape[0]
    expected = {"action": (b, action_dim), "reward": (b,), "next_obs": (b, obs_dim), "done": (b,)}
    if weight is not None:
        batch = {**batch, "weight": weight}
        expected["weight"] = (b,)
    for k, shape in expected.items():
        if jnp.shape(batch[k]) != shape:
            raise BarraxError(f"SAC batch['{k}'] must have shape {shape} (B = {b} from obs), got {jnp.shape(batch[k])}")
    return b


def critic_loss(
    critics: TwinCritic,
    state: SACState,
    batch: Mapping[str, jax.Array],
    key: jax.Array,
    cfg: SACConfig,
    weight: jax.Array | None = None,
):
    """The twin soft-Bellman losses (summed over both critics), weighted per transition; `(loss, td_target)`.

    y = scale r + gamma (1 - done) (min Q_target(s', a') - alpha log pi(a' | s')), a' ~ pi(s'). With `weight`,
    the loss is sum_i w_i (Q(s_i, a_i) - y_i)^2 / sum_i w_i (0 if every weight is 0).
    """
    b = batch["obs"].shape[0]
    next_a, next_logp = jax.vmap(state.actor.sample)(jax.random.split(key, b), batch["next_obs"])
    next_q = jax.vmap(state.target_critics.min_q)(batch["next_obs"], next_a)
    alpha = jnp.exp(state.log_alpha)
    not_done = 1.0 - batch["done"].astype(jnp.float32)
    y = jax.lax.stop_gradient(cfg.reward_scale * batch["reward"] + cfg.gamma * not_done * (next_q - alpha * next_logp))
    q = jax.vmap(critics)(batch["obs"], batch["action"])  # (B, 2)
    sq = jnp.sum((q - y[:, None]) ** 2, axis=1)
    if weight is None:
        return jnp.mean(sq), y
    w = jnp.asarray(weight, jnp.float32)
    total = jnp.sum(w)
    return jnp.where(total > 0, jnp.sum(w * sq) / jnp.where(total > 0, total, 1.0), 0.0), y


def actor_loss(
    actor: TanhGaussianActor,
    critics: TwinCritic,
    log_alpha: jax.Array,
    obs: jax.Array,
    key: jax.Array,
    cfg: SACConfig,
    violation: Violation | None = None,
):
    """mean(alpha log pi(a | s) - Q(s, a)), a ~ pi(s), Q the critics' minimum; `(loss, log_probs)`.

    With `violation`, Q(s, a) is replaced by -penalty - u(s, a) wherever u(s, a) > 0 (CRABS' 'L-mask').
    """
    b = obs.shape[0]
    a, logp = jax.vmap(actor.sample)(jax.random.split(key, b), obs)
    q = jax.vmap(critics.min_q)(obs, a)
    if violation is not None:
        u = jax.vmap(violation)(obs, a)
        penalised = -cfg.penalty - (u if cfg.penalty_grad else jax.lax.stop_gradient(u))
        q = jnp.where(u > 0, penalised, q)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
    return jnp.mean(alpha * logp - q), logp


def update(
    state: SACState,
    batch: Mapping[str, jax.Array],
    key: jax.Array,
    cfg: SACConfig,
    *,
    weight: jax.Array | None = None,
    violation: Violation | None = None,
    train_actor: bool | jax.Array = True,
) -> tuple[SACState, dict[str, jax.Array]]:
    """One SAC gradient step on `batch` (obs, action, reward, next_obs, done = terminated); pure and jittable.

    `train_actor=False` updates the critics (and their targets) only: a Q warm-up that leaves the policy as it is. It may
    be a traced bool.

    `weight` (B,) weights the critic loss per transition; `violation` is the actor-objective hook (see
    `actor_loss`). Metrics: critic_loss, actor_loss, alpha_loss, alpha (after the step), entropy, q (mean
    Q(s, a) of the batch), violating (the fraction of the actor's sampled actions with u > 0).
    """
    check_batch(batch, state.actor.obs_dim, state.actor.action_dim, weight)
    k_critic, k_actor = jax.random.split(key)

    (c_loss, _), c_grads = eqx.filter_value_and_grad(critic_loss, has_aux=True)(
        state.critics, state, batch, k_critic, cfg, weight
    )
    c_updates, critic_opt = optax.adam(cfg.critic_lr).update(c_grads, state.critic_opt, _params(state.critics))
    critics = eqx.apply_updates(state.critics, c_updates)

    (a_loss, logp), a_grads = eqx.filter_value_and_grad(actor_loss, has_aux=True)(
        state.actor, critics, state.log_alpha, batch["obs"], k_actor, cfg, violation
    )
    a_updates, actor_opt = optax.adam(cfg.actor_lr).update(a_grads, state.actor_opt, _params(state.actor))
    # train_actor may be traced (one compiled body for a critic warm-up and the training that follows)
    train = jnp.asarray(train_actor)
    actor, actor_opt = where(train, (eqx.apply_updates(state.actor, a_updates), actor_opt), (state.actor, state.actor_opt))

    gap = jax.lax.stop_gradient(jnp.mean(logp) + _target_entropy(cfg, state.actor.action_dim))

    def alpha_objective(log_alpha):
        return -log_alpha * gap

    al_loss, al_grad = jax.value_and_grad(alpha_objective)(state.log_alpha)
    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if cfg.autotune:
        al_update, new_alpha_opt = optax.adam(cfg.alpha_lr).update(al_grad, state.alpha_opt, state.log_alpha)
        new_log_alpha = optax.apply_updates(state.log_alpha, al_update)
        log_alpha, alpha_opt = where(train, (new_log_alpha, new_alpha_opt), (log_alpha, alpha_opt))

    target = jax.tree.map(lambda t, o: (1.0 - cfg.tau) * t + cfg.tau * o if eqx.is_array(t) else t, state.target_critics, critics)
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "alpha_loss": al_loss,
        "alpha": jnp.exp(log_alpha),
        "entropy": -jnp.mean(logp),
        "q": jnp.mean(jax.vmap(state.critics)(batch["obs"], batch["action"])),
    }
    if violation is not None:
        a, _ = jax.vmap(state.actor.sample)(jax.random.split(k_actor, batch["obs"].shape[0]), batch["obs"])
        metrics["violating"] = jnp.mean((jax.vmap(violation)(batch["obs"], a) > 0).astype(jnp.float32))
    new = SACState(actor, critics, target, log_alpha, actor_opt, critic_opt, alpha_opt, state.step + 1)
    return new, metrics


def make_update(cfg: SACConfig, violation: Violation | None = None):
    """`update` with `cfg` and `violation` bound, jitted: `fn(state, batch, key, weight=None)`."""
    cfg.validate()

    @eqx.filter_jit
    def fn(state, batch, key, weight=None):
        return update(state, batch, key, cfg, weight=weight, violation=violation)

    return fn


def _target_entropy(cfg: SACConfig, action_dim: int) -> float:
    return -float(action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)


# ---------------------------------------------------------------------------------------------------------------
# The training loop on a functional env


class TrainState(NamedTuple):
    """The loop state: the learner, the replay, the envs, the running episodes and the cumulative counts."""

    sac: SACState
    buffer: replay.Replay
    env_state: EnvState
    key: jax.Array
    env_steps: jax.Array
    ep_return: jax.Array  # (num_envs,) return so far of each running episode
    ep_unsafe: jax.Array  # (num_envs,) whether each running episode has had a violation
    episodes: jax.Array  # cumulative finished episodes
    violations: jax.Array  # cumulative steps that entered the unsafe set
    unsafe_episodes: jax.Array  # cumulative finished episodes with at least one violation


class SAC:
    """SAC on a functional env with a Box action space: `init(key)`, then `run_chunk(state)` repeatedly.

    Both are pure; `run_chunk` is jitted (and vmapped over a leading seed axis) by `train`. `traces` counts the
    traces of `run_chunk` (tests check it stays at 1 across chunks).
    """

    def __init__(self, env: SafeEnv, config: SACConfig, violation: Violation | None = None):
        if not isinstance(env.action_space, Box):
            raise BarraxError(
                f"SAC needs a Box (continuous) action space; {env.id} has {env.action_space.describe()}. "
                "Use barrax.rl.DQN for discrete actions."
            )
        config.validate()
        self.env, self.config, self.violation = env, config, violation
        self.action_box = env.action_space
        self.traces = 0

    def init(self, key: jax.Array, sac_state: SACState | None = None) -> TrainState:
        c, env, box = self.config, self.env, self.action_box
        k_net, k_env, k_run = jax.random.split(key, 3)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, c.num_envs))
        obs = env.observe(jax.tree.map(lambda x: x[0], env_state))
        if sac_state is None:
            sac_state = init(k_net, obs.shape[0], box.low, box.high, c)
        elif (sac_state.actor.obs_dim, sac_state.actor.low, sac_state.actor.high) != (
            obs.shape[0],
            *_check_box(box.low, box.high),
        ):
            raise BarraxError(
                f"init_state is for obs_dim {sac_state.actor.obs_dim} and actions {sac_state.actor.low}..."
                f"{sac_state.actor.high}; {env.id} has obs_dim {obs.shape[0]} and {env.action_space.describe()}"
            )
        a_dim = len(box.low)
        example = {
            "obs": obs,
            "action": jnp.zeros((a_dim,), jnp.float32),
            "reward": jnp.zeros((), jnp.float32),
            "next_obs": obs,
            "done": jnp.zeros((), bool),
        }
        n = c.num_envs
        zero_i, zero_f = jnp.zeros((), jnp.int32), jnp.zeros((n,), jnp.float32)
        return TrainState(
            sac_state,
            replay.empty(c.buffer_size, example),
            env_state,
            k_run,
            zero_i,
            zero_f,
            jnp.zeros((n,), bool),
            zero_i,
            zero_i,
            zero_i,
        )

    def _iteration(self, ts: TrainState, _):
        c, env = self.config, self.env
        n = c.num_envs
        key, k_act, k_rand, k_step, k_reset, k_upd = jax.random.split(ts.key, 6)
        obs = jax.vmap(env.observe)(ts.env_state)
        policy_a = jax.vmap(ts.sac.actor.sample)(jax.random.split(k_act, n), obs)[0]
        random_a = jax.vmap(env.action_space.sample)(jax.random.split(k_rand, n))
        action = jnp.where(ts.env_steps < c.learning_starts, random_a, policy_a)
        nxt, reward, done, info = jax.vmap(env.step)(jax.random.split(k_step, n), ts.env_state, action)
        next_obs = jax.vmap(env.observe)(nxt)
        buffer = replay.add_batch(
            ts.buffer,
            {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "done": info["terminated"]},
        )
        ep_return = ts.ep_return + reward
        ep_unsafe = ts.ep_unsafe | info["unsafe"]
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        env_state = jax.tree.map(lambda f, x: jnp.where(jnp.reshape(done, (n,) + (1,) * (x.ndim - 1)), f, x), fresh, nxt)
        env_steps = ts.env_steps + n
        finished = jnp.sum(done.astype(jnp.int32))
        unsafe_finished = jnp.sum((done & ep_unsafe).astype(jnp.int32))
        violations = jnp.sum(info["unsafe"].astype(jnp.int32))

        def learn(sac):
            def one(s, k):
                k_batch, k_step_ = jax.random.split(k)
                batch = replay.sample(buffer, k_batch, c.batch_size)
                return update(s, batch, k_step_, c, violation=self.violation)

            sac, m = jax.lax.scan(one, sac, jax.random.split(k_upd, c.updates_per_iteration))
            return sac, jax.tree.map(jnp.mean, m)

        def skip(sac):
            shapes = jax.eval_shape(learn, sac)[1]
            return sac, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

        learning = env_steps > c.learning_starts
        sac, losses = jax.lax.cond(learning, learn, skip, ts.sac)
        new = TrainState(
            sac,
            buffer,
            env_state,
            key,
            env_steps,
            jnp.where(done, 0.0, ep_return),
            jnp.where(done, False, ep_unsafe),
            ts.episodes + finished,
            ts.violations + violations,
            ts.unsafe_episodes + unsafe_finished,
        )
        metrics = {
            **losses,
            "episodes": finished,
            "return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)),
            "violations": violations,
            "unsafe_episodes": unsafe_finished,
        }
        return new, metrics

    def run_chunk(self, ts: TrainState, iterations: int | None = None):
        """`iterations` (default `chunk_iterations`) loop iterations; the new state and the chunk's metrics.

        Metrics: env_steps, episodes, violations, unsafe_episodes (cumulative since `init`); chunk_episodes,
        chunk_violations, chunk_unsafe_episodes, episode_return (mean over the episodes finished in the chunk,
        NaN if none); and the chunk means of the update metrics (NaN before `learning_starts`).
        """
        self.traces += 1
        iterations = self.config.chunk_iterations if iterations is None else iterations
        new, m = jax.lax.scan(self._iteration, ts, None, length=iterations)
        episodes = jnp.sum(m.pop("episodes"))
        return_sum = jnp.sum(m.pop("return_sum"))
        summary = {
            "env_steps": new.env_steps,
            "episodes": new.episodes,
            "violations": new.violations,
            "unsafe_episodes": new.unsafe_episodes,
            "chunk_episodes": episodes,
            "chunk_violations": jnp.sum(m.pop("violations")),
            "chunk_unsafe_episodes": jnp.sum(m.pop("unsafe_episodes")),
            "episode_return": jnp.where(episodes > 0, return_sum / jnp.maximum(episodes, 1), jnp.nan),
            **{k: jnp.nanmean(v) for k, v in m.items()},
        }
        return new, summary


@functools.lru_cache(maxsize=8)
def _compiled(env: SafeEnv, config: SACConfig, violation: Violation | None, seeds: bool, iterations: int):
    """One learner and its jitted chunk function per (env, config, hook, seed axis, chunk length)."""
    learner = SAC(env, config, violation)
    chunk = functools.partial(learner.run_chunk, iterations=iterations)
    return learner, eqx.filter_jit(jax.vmap(chunk) if seeds else chunk)


def train(
    env: SafeEnv,
    cfg: SACConfig,
    key: jax.Array,
    *,
    init_state: SACState | None = None,
    violation: Violation | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[SACState, dict[str, np.ndarray]]:
    """Train SAC on `env` for `cfg.total_steps` env steps; returns the learner and per-chunk metrics arrays.

    `key` is one typed key (`jax.random.key(seed)`), or a stack of them (shape (S,)) to train S seeds vmapped in
    one jitted scan; then the returned state and metrics have a leading seed axis, and `init_state` (optional: a
    learner to continue from, e.g. a pretrained policy) must have one too. The steps are split in equal chunks
    of about `chunk_steps` (rounded down to whole iterations); `progress(done, total)` is called between chunks.
    Metrics (see `SAC.run_chunk`), each of shape (chunks,) or (S, chunks), count every real env step.
    The chunk function compiles once per env, config, hook and seed count.
    """
    cfg.validate()
    if not isinstance(env.action_space, Box):
        SAC(env, cfg)  # raises the Box error
    # jax.dtypes.issubdtype is public; jax re-exports it without `as`, which pyright reads as private
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):  # pyright: ignore[reportPrivateImportUsage]
        raise BarraxError("train needs a typed key from jax.random.key(seed) (or a stack of them for seeds)")
    key = jnp.asarray(key)
    if key.ndim > 1:
        raise BarraxError(f"key must be one key or a 1-D stack of keys (one per seed), got shape {key.shape}")
    seeds = key.ndim == 1
    n_chunks = max(1, math.ceil(cfg.iterations / cfg.chunk_iterations))
    per_chunk = max(1, cfg.iterations // n_chunks)
    learner, run = _compiled(env, cfg, violation, seeds, per_chunk)
    ts = (jax.vmap(learner.init) if seeds else learner.init)(key, init_state)

    def check(_, m):
        learned = m["env_steps"] > cfg.learning_starts
        if not np.all(np.isfinite(m["critic_loss"][learned])):
            raise BarraxError(f"SAC diverged on {env.id}: critic loss {m['critic_loss']} at env step {m['env_steps']}")

    ts, rows = run_chunks(lambda ts, _: run(ts), ts, n_chunks, check=check, progress=progress)
    axis = 1 if seeds else 0
    metrics = {k: np.stack([r[k] for r in rows], axis=axis) for k in rows[0]}
    return ts.sac, metrics
