"""TD3+BC (Fujimoto & Gu 2021), CORL-style, with bounded critics: offline TD3 whose actor is pulled to the data.

Defaults are CORL's `algorithms/offline/td3_bc.py`: alpha 2.5, target-policy noise 0.2 clipped to 0.5, policy
delay 2, Adam 3e-4 for actor and critics, MLPs 256x256 ReLU, Polyak 5e-3, batch 256, gamma 0.99, states
normalised by the dataset's mean and std + 1e-3 (stored in the networks, which take raw observations), a
deterministic tanh actor rescaled to the action box. Noise, clipping and the behaviour-cloning error are measured
on actions scaled to [-1, 1] (CORL's `max_action` = 1). The critics are `_offline.BoundedTwinCritic`:
`bounded=True` gives Q = sigmoid(raw) / (1 - gamma) in [0, 1/(1 - gamma)].

One update (`update`): the critics on y = r + gamma (1 - done) min_j Qtarget_j(s', clip(mu_target(s') + clip(
noise))); every `policy_delay`-th update (counting from 1) also the actor on -lambda Q_1(s, mu(s)) +
mean |mu(s) - a_data|^2 with lambda = alpha / mean |Q_1(s, mu(s))| (on the updated critics), then the Polyak
average of the target actor and critics.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields
from ..nn import ACTIVATIONS, MLP
from . import _offline
from ._offline import BoundedTwinCritic, Normalizer
from .cql import check_batch


@dataclass(frozen=True)
class TD3BCConfig:
    """TD3+BC hyperparameters (defaults: CORL's `td3_bc.py`)."""

    num_updates: int = 1_000_000
    """Gradient updates (critic steps) in training."""
    chunk_updates: int = 5_000
    """Updates per jitted chunk, a divisor of `num_updates`; `on_chunk` (checkpoints, progress) runs between chunks,
    so a killed run loses at most a chunk."""
    batch_size: int = 256
    """Transitions per update, drawn uniformly from the dataset."""
    gamma: float = 0.99
    """Discount factor; bounded critics lie in [0, 1/(1 - gamma)]."""
    tau: float = 5e-3
    """Polyak rate of the target actor and critics, applied with every actor update."""
    actor_lr: float = 3e-4
    """Adam step size of the actor."""
    critic_lr: float = 3e-4
    """Adam step size of the twin critics."""
    alpha: float = 2.5
    """TD3+BC's alpha: lambda = alpha / mean |Q| weights the Q term against the behaviour-cloning error."""
    policy_noise: float = 0.2
    """Std of the target-policy smoothing noise, on actions scaled to [-1, 1]."""
    noise_clip: float = 0.5
    """Clip of that noise."""
    policy_delay: int = 2
    """Critic updates per actor (and target) update."""
    bounded: bool = True
    """Bound each critic to [0, 1/(1 - gamma)] with a sigmoid (the SVF bounding)."""
    mc_lower_bound: bool = False
    """Raise each Bellman target to the data's discounted return `mc_return` (`_offline.lower_bounded`; not in
    CORL or the paper): a valid lower bound on Q* for nonnegative rewards and deterministic dynamics."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the deterministic actor MLP."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each of the two Q MLPs."""
    activation: str = "relu"
    """Hidden activation of every MLP: elu, relu, tanh or silu."""
    orthogonal_init: bool = False
    """CORL's orthogonal init (gain sqrt 2, last layer 1e-2, zero biases); CORL's TD3+BC uses PyTorch's default."""
    normalize_obs: bool = True
    """Normalise observations by the dataset's mean and std (stored with the networks)."""
    obs_std_eps: float = 1e-3
    """Added to the dataset's observation std."""
    actor_ema: float = 0.0
    """Polyak rate, per actor update, of `TD3BCState.avg_actor`, the averaged actor that the SVF filter falls back on
    with `fallback="actor"` (not in CORL or the paper; 0 keeps it equal to the trained actor). It never feeds back into
    training. The rate is max(actor_ema, 1/actor updates), so the first 1/actor_ema actor updates are a plain running
    mean."""
    fused_critics: bool = False
    """Run the twin critics as one batched matmul per layer (vmap over stacked parameters) instead of one after the
    other; the same values, but measured slower with XLA on CPU (`benchmarks/cql_update.py`)."""

    @property
    def uses_mc_return(self) -> bool:
        """Whether training reads the data's discounted returns `mc_return`."""
        return self.mc_lower_bound

    def validate(self) -> None:
        checks, allowed = _offline.loop_checks(self)
        checks |= {
            "actor_lr": self.actor_lr > 0,
            "critic_lr": self.critic_lr > 0,
            "alpha": self.alpha >= 0,
            "policy_noise": self.policy_noise >= 0,
            "noise_clip": self.noise_clip >= 0,
            "policy_delay": self.policy_delay >= 1,
            "actor_ema": 0 <= self.actor_ema <= 1,
            "actor_hidden": len(self.actor_hidden) > 0 and all(w >= 1 for w in self.actor_hidden),
            "critic_hidden": len(self.critic_hidden) > 0 and all(w >= 1 for w in self.critic_hidden),
            "activation": self.activation in ACTIVATIONS,
            "obs_std_eps": self.obs_std_eps >= 0,
        }
        allowed |= {
            "alpha": ">= 0",
            "policy_noise": ">= 0",
            "noise_clip": ">= 0",
            "policy_delay": ">= 1",
            "actor_ema": "in [0, 1]",
            "actor_hidden": "a non-empty tuple of widths >= 1",
            "critic_hidden": "a non-empty tuple of widths >= 1",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "obs_std_eps": ">= 0",
        }
        check_fields(self, "TD3+BC", checks, allowed)


class DeterministicPolicy(eqx.Module):
    """mu(obs) = rescale(tanh(MLP(normalise(obs)))) in the box low..high, on one raw, unbatched obs."""

    norm: Normalizer
    mlp: MLP
    low: tuple[float, ...] = eqx.field(static=True)
    high: tuple[float, ...] = eqx.field(static=True)

    def squashed(self, obs: jax.Array) -> jax.Array:
        """The action scaled to [-1, 1]."""
        return jnp.tanh(self.mlp(self.norm(obs)))

    def __call__(self, obs: jax.Array) -> jax.Array:
        return _offline.rescale(self.squashed(obs), self.low, self.high)

    @property
    def obs_dim(self) -> int:
        return self.norm.obs_dim

    @property
    def action_dim(self) -> int:
        return len(self.low)


class TD3BCState(NamedTuple):
    """The learner: actor and twin critics, their Polyak targets, the two Adam states, update count, and the
    averaged actor (`TD3BCConfig.actor_ema`)."""

    actor: DeterministicPolicy
    critics: BoundedTwinCritic
    target_actor: DeterministicPolicy
    target_critics: BoundedTwinCritic
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array
    avg_actor: DeterministicPolicy


def _fresh(key: jax.Array, norm: Normalizer, low, high, cfg: TD3BCConfig) -> TD3BCState:
    k_actor, k_critic = jax.random.split(key)
    net = _offline.mlp(norm.obs_dim, len(low), cfg.actor_hidden, cfg.activation, cfg.orthogonal_init, key=k_actor)
    actor = DeterministicPolicy(norm, net, tuple(map(float, low)), tuple(map(float, high)))
    scale = _offline.critic_scale(cfg.bounded, cfg.gamma)
    critics = BoundedTwinCritic(
        norm, low, high, cfg.critic_hidden, cfg.activation, cfg.orthogonal_init, scale, cfg.fused_critics, key=k_critic
    )
    return TD3BCState(
        actor=actor,
        critics=critics,
        target_actor=actor,
        target_critics=critics,
        actor_opt=optax.adam(cfg.actor_lr).init(_offline.params(actor)),
        critic_opt=optax.adam(cfg.critic_lr).init(_offline.params(critics)),
        step=jnp.zeros((), jnp.int32),
        avg_actor=actor,
    )


def init(key: jax.Array, data_or_stats, action_low, action_high, cfg: TD3BCConfig) -> TD3BCState:
    """A fresh learner for actions in the box `action_low..action_high`.

    `data_or_stats` is the dataset (its observation mean and std are stored in the networks), a
    `_offline.Normalizer`, or a `(mean, std)` pair. Scalar bounds broadcast to the dataset's action size (to one
    action dimension without a dataset).
    """
    cfg.validate()
    norm = _offline.normalizer(data_or_stats, cfg.normalize_obs, cfg.obs_std_eps)
    low, high = _offline.check_box(action_low, action_high, _offline.action_dim_of(data_or_stats))
    return _offline.initializer(_fresh, cfg, low, high, False)(key, norm)


def critic_loss(critics: BoundedTwinCritic, batch, y):
    """sum over the two critics of mean (Q_i(s, a) - y)^2; `(loss, q)`."""
    q = jax.vmap(critics)(batch["obs"], batch["action"])  # (B, 2)
    return jnp.sum(jnp.mean((q - y[:, None]) ** 2, axis=0)), q


def actor_loss(actor: DeterministicPolicy, critics: BoundedTwinCritic, batch, cfg: TD3BCConfig):
    """-lambda mean Q_1(s, mu(s)) + mean |mu(s) - a|^2 (actions in [-1, 1]), lambda = alpha / mean |Q_1|; `(loss, bc)`."""
    squashed = jax.vmap(actor.squashed)(batch["obs"])
    pi = _offline.rescale(squashed, actor.low, actor.high)
    q = jax.vmap(critics)(batch["obs"], pi)[:, 0]
    lmbda = jax.lax.stop_gradient(cfg.alpha / jnp.maximum(jnp.mean(jnp.abs(q)), 1e-8))
    bc = jnp.mean((squashed - _offline.unscale(batch["action"], actor.low, actor.high)) ** 2)
    return -lmbda * jnp.mean(q) + bc, bc


def update(state: TD3BCState, batch: Mapping[str, jax.Array], key: jax.Array, cfg: TD3BCConfig):
    """One TD3+BC step on `batch` (obs, action, reward, next_obs, done = terminated); pure and jittable.

    Metrics: critic_loss, q (mean Q(s, a_data) of both critics), q_target, and actor_loss, bc_loss (NaN on the
    updates without an actor step, so chunk means use `nanmean`).
    """
    b = check_batch(batch, state.actor.obs_dim, state.actor.action_dim)
    actor = state.target_actor
    noise = jnp.clip(cfg.policy_noise * jax.random.normal(key, (b, actor.action_dim)), -cfg.noise_clip, cfg.noise_clip)
    next_sq = jnp.clip(jax.vmap(actor.squashed)(batch["next_obs"]) + noise, -1.0, 1.0)
    next_a = _offline.rescale(next_sq, actor.low, actor.high)
    target_q = jax.vmap(state.target_critics.min_q)(batch["next_obs"], next_a)
    not_done = 1.0 - batch["done"].astype(jnp.float32)
    y = jax.lax.stop_gradient(
        _offline.lower_bounded(batch["reward"] + cfg.gamma * not_done * target_q, batch, cfg.mc_lower_bound)
    )
    (c_loss, q), c_grads = eqx.filter_value_and_grad(critic_loss, has_aux=True)(state.critics, batch, y)
    c_updates, critic_opt = optax.adam(cfg.critic_lr).update(c_grads, state.critic_opt, _offline.params(state.critics))
    critics = eqx.apply_updates(state.critics, c_updates)

    def actor_step(_):
        (a_loss, bc), a_grads = eqx.filter_value_and_grad(actor_loss, has_aux=True)(state.actor, critics, batch, cfg)
        a_updates, actor_opt = optax.adam(cfg.actor_lr).update(a_grads, state.actor_opt, _offline.params(state.actor))
        new_actor = eqx.apply_updates(state.actor, a_updates)
        arrays = (
            _offline.params(new_actor),
            actor_opt,
            _offline.params(_offline.polyak(state.target_actor, new_actor, cfg.tau)),
            _offline.params(_offline.polyak(state.target_critics, critics, cfg.tau)),
            _offline.params(_averaged(state, new_actor, cfg)),
        )
        return arrays, a_loss, bc

    def skip(_):
        arrays = (
            _offline.params(state.actor),
            state.actor_opt,
            _offline.params(state.target_actor),
            _offline.params(state.target_critics),
            _offline.params(state.avg_actor),
        )
        return arrays, jnp.full((), jnp.nan), jnp.full((), jnp.nan)

    do_actor = (state.step + 1) % cfg.policy_delay == 0
    (actor_p, actor_opt, target_actor_p, target_critics_p, avg_actor_p), a_loss, bc = jax.lax.cond(
        do_actor, actor_step, skip, None
    )
    static = lambda m: eqx.partition(m, eqx.is_array)[1]  # noqa: E731
    new = TD3BCState(
        actor=eqx.combine(actor_p, static(state.actor)),
        critics=critics,
        target_actor=eqx.combine(target_actor_p, static(state.target_actor)),
        target_critics=eqx.combine(target_critics_p, static(state.target_critics)),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        step=state.step + 1,
        avg_actor=eqx.combine(avg_actor_p, static(state.avg_actor)),
    )
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "bc_loss": bc, "q": jnp.mean(q), "q_target": jnp.mean(y)}
    return new, metrics


def _averaged(state: TD3BCState, new_actor: DeterministicPolicy, cfg: TD3BCConfig) -> DeterministicPolicy:
    if cfg.actor_ema == 0:
        return new_actor
    n = (state.step + 1) // cfg.policy_delay  # actor updates so far, this one included
    return _offline.polyak(state.avg_actor, new_actor, jnp.maximum(cfg.actor_ema, 1.0 / n))


def make_update(cfg: TD3BCConfig):
    """`update` with `cfg` bound, jitted: `fn(state, batch, key)`."""
    cfg.validate()
    return eqx.filter_jit(lambda state, batch, key: update(state, batch, key, cfg))


def train(
    data: Mapping[str, Any],
    cfg: TD3BCConfig,
    key: jax.Array,
    *,
    init_state: TD3BCState | None = None,
    on_chunk: Callable[[int, TD3BCState, dict[str, np.ndarray]], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    action_low: float | Sequence[float] = -1.0,
    action_high: float | Sequence[float] = 1.0,
) -> tuple[TD3BCState, dict[str, np.ndarray]]:
    """Train TD3+BC on the offline `data` for `cfg.num_updates` updates; the same interface as `cql.train`.

    `key` is one typed key or a 1-D stack of them (vmapped seeds: a leading seed axis on the state and the
    metrics). The box (default [-1, 1]) is ignored with `init_state`. `on_chunk(i, state, metrics)` and
    `progress(i, chunks)` run on the host between chunks of `cfg.chunk_updates`. Metrics (see `update`, plus
    `step`) have shape (chunks,) or (S, chunks); actor_loss and bc_loss are means over the actor updates.
    """
    learner = chunks(data, cfg, key, init_state=init_state, action_low=action_low, action_high=action_high)
    return _offline.train(learner, on_chunk=on_chunk, progress=progress)


def chunks(
    data: Mapping[str, Any],
    cfg: TD3BCConfig,
    key: jax.Array,
    *,
    init_state: TD3BCState | None = None,
    action_low: float | Sequence[float] = -1.0,
    action_high: float | Sequence[float] = 1.0,
) -> _offline.Chunks:
    """What `train` runs, for a caller that drives the chunks itself (`barrax.loop.run_chunks`): the learner
    before the first update, the chunk function, the divergence check and the number of chunks. Arguments as
    `train`'s.

    Raises:
        BarraxError: an invalid config, key, dataset or action box, or an `init_state` that does not fit them."""
    if init_state is not None:
        action_low, action_high = init_state.actor.low, init_state.actor.high
    return _offline.chunks(
        "TD3+BC", update, _fresh, data, cfg, key, init_state=init_state, action_low=action_low, action_high=action_high
    )


def _critic_of(x) -> BoundedTwinCritic:
    return x.critics if isinstance(x, TD3BCState) else x


def _actor_of(x) -> DeterministicPolicy:
    return x.actor if isinstance(x, TD3BCState) else x


def q_value(state_or_critic: TD3BCState | BoundedTwinCritic, obs: jax.Array, action: jax.Array) -> jax.Array:
    """min_i Q_i(obs, action) for one unbatched raw observation and an action in env units (a scalar)."""
    return _offline.q_value(_critic_of(state_or_critic), obs, action)


def policy_action(state_or_actor: TD3BCState | DeterministicPolicy, obs: jax.Array) -> jax.Array:
    """The deterministic action mu(obs) in env units for one unbatched raw observation."""
    return _actor_of(state_or_actor)(jnp.asarray(obs, jnp.float32))
