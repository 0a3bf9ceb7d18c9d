"""Conservative Q-Learning for continuous actions (Kumar et al. 2020), CORL-style, with bounded critics.

Defaults are the rl-cbf-2 CQL (`rl_cbf_2/config/cql.py`, a fork of CORL's `algorithms/offline/cql.py`): batch 256,
gamma 0.99, Adam 3e-5 for the policy and the temperature, 3e-4 for the critics, Polyak 5e-3 every update, 10
sampled actions with importance sampling, a fixed CQL alpha of 10 (no Lagrange), temperature 1, no clipping of
the CQL difference, automatic entropy tuning towards -|A| without entropy in the backup, orthogonal init, twin Q
MLPs 3x256 ReLU, a 3x256 Tanh-Gaussian policy (`sac.TanhGaussianActor`), states normalised by the dataset's
mean and std + 1e-3 (stored in the networks, which take raw observations), rewards as they are.

Bounded critics (`bounded=True`): Q = sigmoid(raw) / (1 - gamma) in [0, 1/(1 - gamma)], the SVF bounding for a
zero-one (safe = 1) reward.

One update (`update`) computes, as CORL, every loss with the parameters at the start of the step:
- the temperature loss -log alpha (log pi(a|s) + target entropy), a ~ pi(s);
- the actor loss mean(alpha log pi(a|s) - min_i Q_i(s, a));
- per critic i: the Bellman error (Q_i(s, a) - y)^2 with y = r + gamma (1 - done) min_j Qtarget_j(s', a'),
  a' ~ pi(s') (raised to the data's discounted return with `mc_lower_bound`), plus
  alpha_cql * mean_s(temp * logsumexp_k(Q_i(s, a_k) / temp) - Q_i(s, a_data)), the a_k being `n_actions` uniform
  actions (minus their log density log 0.5^|A|), `n_actions` actions of pi(s) and `n_actions` of pi(s') (minus
  their log-probabilities), all evaluated at s;
then steps temperature, actor and critics, and Polyak-averages the target critics.
Log-probabilities and the uniform density are those of the squashed action in [-1, 1]^|A|; actions are in env
units everywhere else.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields
from .._errors import BarraxError
from ..nn import ACTIVATIONS
from . import _offline
from ._offline import BoundedTwinCritic, Normalizer
from .sac import SACConfig, TanhGaussianActor


@dataclass(frozen=True)
class CQLConfig:
    """CQL hyperparameters (defaults: rl-cbf-2's `config/cql.py`, CORL's continuous CQL)."""

    num_updates: int = 1_000_000
    """Gradient updates in training (CORL's `max_timesteps`)."""
    chunk_updates: int = 5_000
    """Updates per jitted chunk, a divisor of `num_updates`; `on_chunk` (checkpoints, progress) runs between chunks,
    so a killed run loses at most a chunk (about 15 minutes of the paper's CQL on 2 CPU cores)."""
    batch_size: int = 256
    """Transitions per update, drawn uniformly from the dataset."""
    gamma: float = 0.99
    """Discount factor; bounded critics lie in [0, 1/(1 - gamma)]."""
    tau: float = 5e-3
    """Polyak rate of the target critics, applied after every update."""
    policy_lr: float = 3e-5
    """Adam step size of the actor."""
    qf_lr: float = 3e-4
    """Adam step size of the twin critics."""
    alpha_lr: float = 3e-5
    """Adam step size of log alpha (CORL uses the policy's)."""
    n_actions: int = 10
    """Sampled actions per source (uniform, pi(s), pi(s')) in the CQL logsumexp (`cql_n_actions`)."""
    importance_sample: bool = True
    """Subtract the log densities of the sampled actions in the logsumexp; without it, also include Q(s, a_data)."""
    cql_alpha: float = 10.0
    """Weight of the CQL regulariser (fixed: no Lagrange)."""
    cql_temp: float = 1.0
    """Temperature of the CQL logsumexp."""
    clip_diff_min: float = -math.inf
    """Lower clip of the per-state CQL difference (logsumexp - Q(s, a_data))."""
    clip_diff_max: float = math.inf
    """Upper clip of that difference."""
    autotune: bool = True
    """Learn alpha towards `target_entropy`; if False alpha stays at `init_alpha`."""
    init_alpha: float = 1.0
    """Initial entropy temperature (CORL starts from log alpha = 0)."""
    target_entropy: float | None = None
    """Target entropy of the squashed action in [-1, 1]^|A|; None means -|A|."""
    backup_entropy: bool = False
    """Subtract alpha log pi(a'|s') in the Bellman target."""
    bounded: bool = True
    """Bound each critic to [0, 1/(1 - gamma)] with a sigmoid (the SVF bounding)."""
    mc_lower_bound: bool = False
    """Raise each Bellman target to the data's discounted return `mc_return` (`_offline.lower_bounded`; not in
    CORL or the paper): a valid lower bound on Q* for nonnegative rewards and deterministic dynamics. On in the
    offline SVF's `quick` and `standard` presets (docs/design-decisions.md)."""
    calibrated: bool = False
    """Cal-QL (Nakamoto et al. 2023): in the CQL term, Q of the policy's sampled actions counts as at least the
    data's discounted return `mc_return` of the state, so the penalty stops pushing Q below the behaviour policy's
    value (uniform actions are penalised as before). Needs `mc_return` in the data."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of the Tanh-Gaussian policy MLP."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of each of the two Q MLPs."""
    activation: str = "relu"
    """Hidden activation of every MLP: elu, relu, tanh or silu."""
    orthogonal_init: bool = True
    """CORL's orthogonal init (gain sqrt 2, last layer 1e-2, zero biases); else equinox's default."""
    log_std_min: float = -20.0
    """Lower clamp of the policy's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clamp of the policy's log standard deviation."""
    normalize_obs: bool = True
    """Normalise observations by the dataset's mean and std (stored with the networks)."""
    obs_std_eps: float = 1e-3
    """Added to the dataset's observation std."""
    actor_ema: float = 0.0
    """Polyak rate of `CQLState.avg_actor`, the averaged actor that the SVF filter falls back on (not in CORL or
    the paper; 0 keeps it equal to the trained actor). The rate is max(actor_ema, 1/step), so the first 1/actor_ema
    updates are a plain running mean rather than a pull towards the initial weights."""
    fused_critics: bool = False
    """Run the twin critics as one batched matmul per layer (vmap over stacked parameters) instead of one after the
    other; the same values, but measured slower with XLA on CPU (`benchmarks/cql_update.py`)."""

    def validate(self) -> None:
        checks, allowed = _offline.loop_checks(self)
        checks |= {
            "policy_lr": self.policy_lr > 0,
            "qf_lr": self.qf_lr > 0,
            "alpha_lr": self.alpha_lr > 0,
            "n_actions": self.n_actions >= 1,
            "cql_alpha": self.cql_alpha >= 0,
            "cql_temp": self.cql_temp > 0,
            "clip_diff_min": self.clip_diff_min < self.clip_diff_max,
            "init_alpha": self.init_alpha > 0,
            "actor_hidden": len(self.actor_hidden) > 0 and all(w >= 1 for w in self.actor_hidden),
            "critic_hidden": len(self.critic_hidden) > 0 and all(w >= 1 for w in self.critic_hidden),
            "activation": self.activation in ACTIVATIONS,
            "log_std_min": self.log_std_min < self.log_std_max,
            "obs_std_eps": self.obs_std_eps >= 0,
            "actor_ema": 0 <= self.actor_ema <= 1,
        }
        allowed |= {
            "n_actions": ">= 1",
            "cql_alpha": ">= 0",
            "clip_diff_min": "< clip_diff_max",
            "actor_hidden": "a non-empty tuple of widths >= 1",
            "critic_hidden": "a non-empty tuple of widths >= 1",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "log_std_min": "< log_std_max",
            "obs_std_eps": ">= 0",
            "actor_ema": "in [0, 1]",
        }
        check_fields(self, "CQL", checks, allowed, unbounded=("clip_diff_min", "clip_diff_max"))

    @property
    def uses_mc_return(self) -> bool:
        """Whether training reads the data's discounted returns `mc_return`."""
        return self.mc_lower_bound or self.calibrated

    def sac_config(self) -> SACConfig:
        """The `SACConfig` that builds the policy (`sac.TanhGaussianActor`) with these widths and clamps."""
        return SACConfig(
            actor_hidden=tuple(self.actor_hidden),
            activation=self.activation,
            log_std_min=self.log_std_min,
            log_std_max=self.log_std_max,
        )


class GaussianPolicy(eqx.Module):
    """`sac.TanhGaussianActor` behind the observation normaliser: every method takes a raw, unbatched obs."""

    norm: Normalizer
    pi: TanhGaussianActor

    def sample(self, key: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A reparametrised action in env units and the log-probability of its squashed value in [-1, 1]."""
        return self.pi.sample(key, self.norm(obs))

    def mean_action(self, obs: jax.Array) -> jax.Array:
        """The deterministic action tanh(mean) in env units."""
        return self.pi.mean_action(self.norm(obs))

    def __call__(self, obs: jax.Array) -> jax.Array:
        return self.mean_action(obs)

    @property
    def obs_dim(self) -> int:
        return self.norm.obs_dim

    @property
    def action_dim(self) -> int:
        return self.pi.action_dim


class CQLState(NamedTuple):
    """The learner: policy, twin critics and their Polyak targets, log alpha, the three Adam states, update count,
    and the averaged policy (`CQLConfig.actor_ema`)."""

    actor: GaussianPolicy
    critics: BoundedTwinCritic
    target_critics: BoundedTwinCritic
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array
    avg_actor: GaussianPolicy

    @property
    def alpha(self) -> jax.Array:
        return jnp.exp(self.log_alpha)


def _fresh(key: jax.Array, norm: Normalizer, low, high, cfg: CQLConfig) -> CQLState:
    k_actor, k_ortho, k_critic = jax.random.split(key, 3)
    pi = TanhGaussianActor(norm.obs_dim, low, high, cfg.sac_config(), key=k_actor)
    if cfg.orthogonal_init:
        pi = eqx.tree_at(lambda p: p.mlp, pi, _offline.orthogonal(pi.mlp, k_ortho))
    actor = GaussianPolicy(norm, pi)
    scale = _offline.critic_scale(cfg.bounded, cfg.gamma)
    critics = BoundedTwinCritic(
        norm, low, high, cfg.critic_hidden, cfg.activation, cfg.orthogonal_init, scale, cfg.fused_critics, key=k_critic
    )
    log_alpha = jnp.asarray(math.log(cfg.init_alpha), jnp.float32)
    return CQLState(
        actor=actor,
        critics=critics,
        target_critics=critics,
        log_alpha=log_alpha,
        actor_opt=optax.adam(cfg.policy_lr).init(_offline.params(actor)),
        critic_opt=optax.adam(cfg.qf_lr).init(_offline.params(critics)),
        alpha_opt=optax.adam(cfg.alpha_lr).init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        avg_actor=actor,
    )


def init(key: jax.Array, data_or_stats, action_low, action_high, cfg: CQLConfig) -> CQLState:
    """A fresh learner for actions in the box `action_low..action_high`.

    `data_or_stats` is the dataset (its observation mean and std are stored in the networks), a
    `_offline.Normalizer`, or a `(mean, std)` pair. Scalar bounds broadcast to the dataset's action size (to one
    action dimension without a dataset).
    """
    cfg.validate()
    norm = _offline.normalizer(data_or_stats, cfg.normalize_obs, cfg.obs_std_eps)
    low, high = _offline.check_box(action_low, action_high, _offline.action_dim_of(data_or_stats))
    return _offline.initializer(_fresh, cfg, low, high, False)(key, norm)


def _target_entropy(cfg: CQLConfig, action_dim: int) -> float:
    return -float(action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)


def check_batch(batch: Mapping[str, jax.Array], obs_dim: int, action_dim: int) -> int:
    """Raise `BarraxError` unless `batch` holds `BATCH_KEYS` with consistent shapes; returns the batch size."""
    missing = [k for k in ("obs", "action", "reward", "next_obs", "done") if k not in batch]
    if missing:
        raise BarraxError(f"batch lacks {', '.join(missing)}; got {sorted(batch)}")
    b = jnp.shape(batch["obs"])[0] if jnp.ndim(batch["obs"]) == 2 else -1
    expected = {"obs": (b, obs_dim), "action": (b, action_dim), "reward": (b,), "next_obs": (b, obs_dim), "done": (b,)}
    for k, shape in expected.items():
        if jnp.shape(batch[k]) != shape:
            raise BarraxError(f"batch['{k}'] must have shape {shape} (B from obs), got {jnp.shape(batch[k])}")
    return b


def critic_loss(critics: BoundedTwinCritic, state: CQLState, batch, samples, y, cfg: CQLConfig):
    """The twin Bellman errors plus the CQL regularisers; `(loss, (bellman, cql, q_data))`.

    `samples` = (random actions, pi(s) actions, their log-probs, pi(s') actions, their log-probs), each (B, n, ...).
    The critics run once on all 1 + 3n actions of each state (the data action first).
    """
    obs = batch["obs"]
    rand_a, cur_a, cur_logp, next_a, next_logp = samples
    n = rand_a.shape[1]
    actions = jnp.concatenate([batch["action"][:, None], rand_a, next_a, cur_a], axis=1)  # (B, 1 + 3n, A)
    q_all = jax.vmap(jax.vmap(critics, in_axes=(None, 0)))(obs, actions)  # (B, 1 + 3n, 2)
    q, q_rand, q_next, q_cur = q_all[:, 0], q_all[:, 1 : 1 + n], q_all[:, 1 + n : 1 + 2 * n], q_all[:, 1 + 2 * n :]
    if cfg.calibrated:
        floor = batch["mc_return"][:, None, None]
        q_next, q_cur = jnp.maximum(q_next, floor), jnp.maximum(q_cur, floor)
    bellman = jnp.sum(jnp.mean((q - y[:, None]) ** 2, axis=0))
    if cfg.importance_sample:
        random_density = critics.action_dim * math.log(0.5)
        cat = jnp.concatenate([q_rand - random_density, q_next - next_logp[..., None], q_cur - cur_logp[..., None]], axis=1)
    else:
        cat = jnp.concatenate([q[:, None], q_rand, q_next, q_cur], axis=1)
    ood = jax.nn.logsumexp(cat / cfg.cql_temp, axis=1) * cfg.cql_temp  # (B, 2)
    diff = jnp.mean(jnp.clip(ood - q, cfg.clip_diff_min, cfg.clip_diff_max), axis=0)  # (2,)
    cql = cfg.cql_alpha * jnp.sum(diff)
    return bellman + cql, (bellman, cql, q)


def update(state: CQLState, batch: Mapping[str, jax.Array], key: jax.Array, cfg: CQLConfig):
    """One CQL step on `batch` (obs, action, reward, next_obs, done = terminated); pure and jittable.

    Metrics: critic_loss (Bellman + CQL, both critics), bellman_loss, cql_loss, actor_loss, alpha_loss, alpha
    (after the step), entropy (-mean log pi of the policy's actions), q (mean Q(s, a_data) of both critics),
    q_target (mean Bellman target).
    """
    b = check_batch(batch, state.actor.obs_dim, state.actor.action_dim)
    n, a_dim = cfg.n_actions, state.actor.action_dim
    k_pi, k_next, k_rand, k_cur, k_cnext = jax.random.split(key, 5)
    obs, next_obs = batch["obs"], batch["next_obs"]
    alpha = jnp.exp(state.log_alpha)

    def actor_objective(actor):
        a, logp = jax.vmap(actor.sample)(jax.random.split(k_pi, b), obs)
        q = jax.vmap(state.critics.min_q)(obs, a)
        return jnp.mean(jax.lax.stop_gradient(alpha) * logp - q), logp

    (a_loss, logp), a_grads = eqx.filter_value_and_grad(actor_objective, has_aux=True)(state.actor)
    gap = jax.lax.stop_gradient(jnp.mean(logp) + _target_entropy(cfg, a_dim))
    al_loss, al_grad = jax.value_and_grad(lambda la: -la * gap)(state.log_alpha)

    actor = jax.lax.stop_gradient(state.actor)
    nxt_a, nxt_logp = jax.vmap(actor.sample)(jax.random.split(k_next, b), next_obs)
    target_q = jax.vmap(state.target_critics.min_q)(next_obs, nxt_a)
    if cfg.backup_entropy:
        target_q = target_q - alpha * nxt_logp
    not_done = 1.0 - batch["done"].astype(jnp.float32)
    y = jax.lax.stop_gradient(
        _offline.lower_bounded(batch["reward"] + cfg.gamma * not_done * target_q, batch, cfg.mc_lower_bound)
    )

    low, high = jnp.asarray(state.actor.pi.low), jnp.asarray(state.actor.pi.high)
    rand_a = jax.random.uniform(k_rand, (b, n, a_dim), minval=low, maxval=high)
    repeated = jax.vmap(jax.vmap(actor.sample, in_axes=(0, None)))
    cur_a, cur_logp = repeated(jax.random.split(k_cur, (b, n)), obs)
    cn_a, cn_logp = repeated(jax.random.split(k_cnext, (b, n)), next_obs)
    samples = jax.lax.stop_gradient((rand_a, cur_a, cur_logp, cn_a, cn_logp))
    (c_loss, (bellman, cql, q_data)), c_grads = eqx.filter_value_and_grad(critic_loss, has_aux=True)(
        state.critics, state, batch, samples, y, cfg
    )

    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if cfg.autotune:
        al_update, alpha_opt = optax.adam(cfg.alpha_lr).update(al_grad, state.alpha_opt, state.log_alpha)
        # apply_updates returns the params' own structure (here one array); optax types it as any pytree
        log_alpha = cast(jax.Array, optax.apply_updates(state.log_alpha, al_update))
    a_updates, actor_opt = optax.adam(cfg.policy_lr).update(a_grads, state.actor_opt, _offline.params(state.actor))
    new_actor = eqx.apply_updates(state.actor, a_updates)
    c_updates, critic_opt = optax.adam(cfg.qf_lr).update(c_grads, state.critic_opt, _offline.params(state.critics))
    critics = eqx.apply_updates(state.critics, c_updates)
    target = _offline.polyak(state.target_critics, critics, cfg.tau)

    metrics = {
        "critic_loss": c_loss,
        "bellman_loss": bellman,
        "cql_loss": cql,
        "actor_loss": a_loss,
        "alpha_loss": al_loss,
        "alpha": jnp.exp(log_alpha),
        "entropy": -jnp.mean(logp),
        "q": jnp.mean(q_data),
        "q_target": jnp.mean(y),
    }
    step = state.step + 1
    if cfg.actor_ema > 0:
        avg_actor = _offline.polyak(state.avg_actor, new_actor, jnp.maximum(cfg.actor_ema, 1.0 / step))
    else:
        avg_actor = new_actor
    new = CQLState(new_actor, critics, target, log_alpha, actor_opt, critic_opt, alpha_opt, step, avg_actor)
    return new, metrics


def make_update(cfg: CQLConfig):
    """`update` with `cfg` bound, jitted: `fn(state, batch, key)`."""
    cfg.validate()
    return eqx.filter_jit(lambda state, batch, key: update(state, batch, key, cfg))


def train(
    data: Mapping[str, Any],
    cfg: CQLConfig,
    key: jax.Array,
    *,
    init_state: CQLState | None = None,
    on_chunk: Callable[[int, CQLState, dict[str, np.ndarray]], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    action_low: float | Sequence[float] = -1.0,
    action_high: float | Sequence[float] = 1.0,
) -> tuple[CQLState, dict[str, np.ndarray]]:
    """Train CQL on the offline `data` (a dict with `sac.BATCH_KEYS`, on the device) for `cfg.num_updates` updates.

    `key` is one typed key (`jax.random.key(seed)`) or a 1-D stack of them to train S seeds vmapped in one
    jitted scan; then the state and metrics have a leading seed axis (and `init_state`, a learner to continue
    from, must have one too). The box `action_low..action_high` (scalars broadcast; default [-1, 1], D4RL's) is
    ignored with `init_state`. Updates run in chunks of `cfg.chunk_updates`; between chunks `on_chunk(i, state,
    metrics)` (i = 1..chunks; that chunk's mean metrics as numpy) and `progress(i, chunks)` run on the host.
    Returned metrics (see `update`, plus `step`) have shape (chunks,) or (S, chunks). The chunk function
    compiles once per config, data shapes and seed count.
    """
    learner = chunks(data, cfg, key, init_state=init_state, action_low=action_low, action_high=action_high)
    return _offline.train(learner, on_chunk=on_chunk, progress=progress)


def chunks(
    data: Mapping[str, Any],
    cfg: CQLConfig,
    key: jax.Array,
    *,
    init_state: CQLState | None = None,
    action_low: float | Sequence[float] = -1.0,
    action_high: float | Sequence[float] = 1.0,
) -> _offline.Chunks:
    """What `train` runs, for a caller that drives the chunks itself (`barrax.loop.run_chunks`): the learner
    before the first update, the chunk function, the divergence check and the number of chunks. Arguments as
    `train`'s.

    Raises:
        BarraxError: an invalid config, key, dataset or action box, or an `init_state` that does not fit them."""
    if init_state is not None:
        action_low, action_high = init_state.actor.pi.low, init_state.actor.pi.high
    return _offline.chunks(
        "CQL", update, _fresh, data, cfg, key, init_state=init_state, action_low=action_low, action_high=action_high
    )


def _critic_of(x) -> BoundedTwinCritic:
    return x.critics if isinstance(x, CQLState) else x


def _actor_of(x) -> GaussianPolicy:
    return x.actor if isinstance(x, CQLState) else x


def q_value(state_or_critic: CQLState | BoundedTwinCritic, obs: jax.Array, action: jax.Array) -> jax.Array:
    """min_i Q_i(obs, action) for one unbatched raw observation and an action in env units (a scalar)."""
    return _offline.q_value(_critic_of(state_or_critic), obs, action)


def policy_action(state_or_actor: CQLState | GaussianPolicy, obs: jax.Array) -> jax.Array:
    """The deterministic action tanh(mean) in env units for one unbatched raw observation."""
    return _actor_of(state_or_actor).mean_action(jnp.asarray(obs, jnp.float32))
