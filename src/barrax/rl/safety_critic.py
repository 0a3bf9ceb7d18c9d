"""The safety critic of RecoveryRL and SQRL: Q_risk(s, a), the discounted probability of a future constraint violation.

Q_risk(s, a) = E[sum_t gamma_risk^t c_t prod_{i<t} (1 - c_i)] under a policy pi: the probability (discounted by
gamma_risk per step) that taking `a` in `s`, then following pi, enters the unsafe set. It is fitted by TD on the
target (Thananjeyan et al. 2021, RecoveryRL Eq. 2; Srinivasan et al. 2020, SQRL's Q_safe)

    y = c + (1 - c) (1 - done) gamma_risk max_j Qbar_risk,j(s', a'),   a' ~ pi(s'),

with c the violation indicator of the transition, `done` termination (a violation on a `SafeEnv`; a time limit is
bootstrapped through) and Qbar the Polyak-averaged target critic. The critic is a twin of MLPs on [obs, normalised
action] with sigmoid outputs in [0, 1]; the risk is the maximum of the two (the pessimistic side, as RecoveryRL's
`get_value`). The loss is the squared error (RecoveryRL) or the binary cross-entropy on the logits (SQRL).

Every function is pure and jittable: `init`, `update` (one gradient step on a batch, a' given by the caller so any
policy can be evaluated), `value` (the risk of one unbatched (obs, action)), `pretrain` (a jitted `lax.scan` of
updates on an offline batch source).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields, integer, widths
from .._errors import BarraxError
from ..nn import ACTIVATIONS, MLP

BATCH_KEYS = ("obs", "action", "cost", "next_obs", "done")
"""What a safety-critic batch holds (leading axis B): `cost` is 1.0 on the transition that enters the unsafe set."""

NextAction = Callable[[jax.Array, jax.Array], jax.Array]
"""`next_action(key, obs) -> action` on one unbatched observation: the policy whose risk the critic estimates."""

LOSSES = ("mse", "bce")


@dataclass(frozen=True)
class SafetyCriticConfig:
    """Safety-critic hyperparameters (source: RecoveryRL's `recovery-rl` code defaults, `rrl_main` `get_args`, and its
    model-free recovery runs `scripts/navigation2.sh`: gamma_safe 0.65; SQRL's `krishpop/sqrl` `configs/sqrl.gin`
    for the `bce` loss)."""

    gamma_risk: float = 0.65
    """Discount of the violation probability (RecoveryRL's gamma_risk; their model-free navigation runs: 0.65)."""
    tau: float = 0.0002
    """Polyak rate of the target critic after every update (RecoveryRL's tau_safe)."""
    lr: float = 3e-4
    """Adam step size (RecoveryRL and SQRL: 3e-4)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each of the two MLPs (RecoveryRL's hidden_size 256)."""
    activation: str = "relu"
    """Hidden activation: elu, relu, tanh or silu."""
    batch_size: int = 256
    """Transitions per update (RecoveryRL: 256)."""
    loss: str = "mse"
    """`mse`: squared error of the sigmoid outputs (RecoveryRL); `bce`: binary cross-entropy on the logits (SQRL)."""

    def validate(self) -> None:
        checks = {
            "gamma_risk": 0 <= self.gamma_risk < 1,
            "tau": 0 < self.tau <= 1,
            "lr": self.lr > 0,
            "hidden": widths(self.hidden),
            "activation": self.activation in ACTIVATIONS,
            "batch_size": integer(self.batch_size),
            "loss": self.loss in LOSSES,
        }
        allowed = {
            "gamma_risk": "in [0, 1)",
            "tau": "in (0, 1]",
            "hidden": "a non-empty tuple of widths >= 1",
            "activation": ", ".join(sorted(ACTIVATIONS)),
            "batch_size": "an integer >= 1",
            "loss": ", ".join(LOSSES),
        }
        check_fields(self, "safety critic", checks, allowed)


class SafetyCritic(eqx.Module):
    """Two MLPs on [obs, action normalised to [-1, 1]] with one logit each; `critic(obs, action) -> (2,)` in [0, 1]."""

    q1: MLP
    q2: MLP
    low: tuple[float, ...] = eqx.field(static=True)
    high: tuple[float, ...] = eqx.field(static=True)

    def __init__(self, obs_dim: int, low, high, config: SafetyCriticConfig, *, key: jax.Array):
        k1, k2 = jax.random.split(key)
        self.low, self.high = tuple(map(float, low)), tuple(map(float, high))
        size = obs_dim + len(self.low)
        self.q1 = MLP(size, 1, config.hidden, config.activation, key=k1)
        self.q2 = MLP(size, 1, config.hidden, config.activation, key=k2)

    @property
    def obs_dim(self) -> int:
        n = self.q1.layers[0].in_features
        assert isinstance(n, int)
        return n - len(self.low)

    def logits(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """The twin logits, shape (2,), of one unbatched (obs, action in env units)."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        x = jnp.concatenate([obs, 2.0 * (action - low) / (high - low) - 1.0])
        return jnp.stack([self.q1(x)[0], self.q2(x)[0]])

    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return jax.nn.sigmoid(self.logits(obs, action))

    def risk(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """max_j Q_risk,j(obs, action) in [0, 1]: the pessimistic estimate both methods act on."""
        return jnp.max(self(obs, action))


class CriticState(NamedTuple):
    """The safety critic, its Polyak target, the Adam state and the update count."""

    critic: SafetyCritic
    target: SafetyCritic
    opt: optax.OptState
    step: jax.Array


def _params(module):
    return eqx.filter(module, eqx.is_array)


def init(key: jax.Array, obs_dim: int, action_low, action_high, cfg: SafetyCriticConfig) -> CriticState:
    """A fresh safety critic (target = critic) for observations of size `obs_dim` and actions in the box.

    Raises:
        BarraxError: an invalid config, obs_dim < 1, or an action box without finite low < high.
    """
    cfg.validate()
    if int(obs_dim) != obs_dim or obs_dim < 1:
        raise BarraxError(f"obs_dim must be a positive integer, got {obs_dim!r}")
    low, high = np.atleast_1d(np.asarray(action_low, np.float64)), np.atleast_1d(np.asarray(action_high, np.float64))
    if low.shape != high.shape or low.ndim != 1 or not np.all(np.isfinite(low) & np.isfinite(high) & (low < high)):
        raise BarraxError(f"the action box needs finite low < high of the same 1-D shape; got {action_low} and {action_high}")
    critic = SafetyCritic(int(obs_dim), low.tolist(), high.tolist(), cfg, key=key)
    return CriticState(critic, critic, optax.adam(cfg.lr).init(_params(critic)), jnp.zeros((), jnp.int32))


def _critic_of(state_or_critic: CriticState | SafetyCritic) -> SafetyCritic:
    return state_or_critic.critic if isinstance(state_or_critic, CriticState) else state_or_critic


def value(state_or_critic: CriticState | SafetyCritic, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Q_risk(obs, action) = the maximum of the twins, in [0, 1], for one unbatched (obs, action in env units)."""
    return _critic_of(state_or_critic).risk(obs, action)


def td_target(state: CriticState, batch: Mapping[str, jax.Array], next_action: jax.Array, cfg: SafetyCriticConfig):
    """y = c + (1 - c)(1 - done) gamma_risk max_j Qbar_j(s', a'), shape (B,), with a' = `next_action` (B, |A|)."""
    c = batch["cost"].astype(jnp.float32)
    not_done = 1.0 - batch["done"].astype(jnp.float32)
    nxt = jax.vmap(state.target.risk)(batch["next_obs"], next_action)
    return jax.lax.stop_gradient(c + (1.0 - c) * not_done * cfg.gamma_risk * nxt)


def loss(critic: SafetyCritic, batch: Mapping[str, jax.Array], y: jax.Array, cfg: SafetyCriticConfig) -> jax.Array:
    """The fit of both twins to the targets `y`: mean squared error of the sigmoids, or binary cross-entropy."""
    logits = jax.vmap(critic.logits)(batch["obs"], batch["action"])  # (B, 2)
    if cfg.loss == "bce":
        return jnp.mean(jnp.sum(optax.sigmoid_binary_cross_entropy(logits, y[:, None]), axis=1))
    return jnp.mean(jnp.sum((jax.nn.sigmoid(logits) - y[:, None]) ** 2, axis=1))


def check_batch(batch: Mapping[str, jax.Array], obs_dim: int, action_dim: int) -> int:
    """Raise `BarraxError` unless `batch` holds `BATCH_KEYS` with consistent shapes; returns the batch size B."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise BarraxError(f"safety-critic batch lacks {', '.join(missing)}; it needs {', '.join(BATCH_KEYS)}")
    b = jnp.shape(batch["obs"])[0]
    expected = {"obs": (b, obs_dim), "action": (b, action_dim), "cost": (b,), "next_obs": (b, obs_dim), "done": (b,)}
    for k, shape in expected.items():
        if jnp.shape(batch[k]) != shape:
            raise BarraxError(f"safety-critic batch['{k}'] must have shape {shape}, got {jnp.shape(batch[k])}")
    return b


def update(
    state: CriticState, batch: Mapping[str, jax.Array], next_action: jax.Array, cfg: SafetyCriticConfig
) -> tuple[CriticState, dict[str, jax.Array]]:
    """One Adam step of the safety critic on `batch` towards `td_target`, then the Polyak step of the target.

    Args:
        state: the critic.
        batch: `BATCH_KEYS`, leading axis B.
        next_action: a' for each next_obs, (B, |A|), from the policy whose risk is estimated.
        cfg: the config (static).

    Returns:
        The new state and metrics `risk_loss`, `risk` (mean Q_risk of the batch) and `risk_target` (mean y).

    Raises:
        BarraxError: a batch of the wrong keys or shapes (at trace time).
    """
    check_batch(batch, state.critic.obs_dim, len(state.critic.low))
    y = td_target(state, batch, next_action, cfg)
    value_, grads = eqx.filter_value_and_grad(loss)(state.critic, batch, y, cfg)
    updates, opt = optax.adam(cfg.lr).update(grads, state.opt, _params(state.critic))
    critic = eqx.apply_updates(state.critic, updates)
    target = jax.tree.map(lambda t, o: (1.0 - cfg.tau) * t + cfg.tau * o if eqx.is_array(t) else t, state.target, critic)
    risk = jnp.mean(jax.vmap(state.critic.risk)(batch["obs"], batch["action"]))
    return CriticState(critic, target, opt, state.step + 1), {"risk_loss": value_, "risk": risk, "risk_target": jnp.mean(y)}


def sample(data: Mapping[str, jax.Array], key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
    """`batch_size` rows drawn uniformly with replacement from `data` (a dict of arrays with one leading axis N)."""
    n = jnp.shape(next(iter(data.values())))[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return {k: jnp.asarray(v)[idx] for k, v in data.items()}


@eqx.filter_jit
def _pretrain(state, data, keys, cfg, next_action):
    def one(s, k):
        k_batch, k_next = jax.random.split(k)
        batch = sample(data, k_batch, cfg.batch_size)
        if next_action is None:
            a_next = batch["next_action"]
        else:
            a_next = jax.vmap(next_action)(jax.random.split(k_next, cfg.batch_size), batch["next_obs"])
        return update(s, batch, a_next, cfg)

    state, m = jax.lax.scan(one, state, keys)
    return state, jax.tree.map(lambda x: x[-1], m)


def pretrain(
    critic: CriticState,
    data: Mapping[str, jax.Array],
    steps: int,
    key: jax.Array,
    cfg: SafetyCriticConfig,
    next_action: NextAction | None = None,
) -> tuple[CriticState, dict[str, jax.Array]]:
    """`steps` updates of the safety critic on minibatches drawn from the offline `data`, in one jitted scan.

    Args:
        critic: the critic to start from.
        data: transitions with `BATCH_KEYS` (leading axis N), and `next_action` (N, |A|) if `next_action` is None.
        steps: gradient steps (0 returns `critic` unchanged).
        key: the minibatch (and a') randomness.
        cfg: the config.
        next_action: the policy a' ~ pi(s') whose risk is fitted; None uses the data's own `next_action` (the risk of
            the policy that collected the data: SARSA-style evaluation).

    Returns:
        The critic and the last update's metrics.

    Raises:
        BarraxError: steps < 0, empty data, data without `next_action` when `next_action` is None, or a bad batch.
    """
    if steps < 0:
        raise BarraxError(f"pretrain steps must be >= 0, got {steps}")
    if not data or jnp.shape(next(iter(data.values())))[0] == 0:
        raise BarraxError("pretrain needs at least one transition")
    if next_action is None and "next_action" not in data:
        raise BarraxError("pretrain without a next_action policy needs data['next_action'] (the data policy's a')")
    if steps == 0:
        return critic, {}
    data = {k: jnp.asarray(v) for k, v in data.items()}
    return _pretrain(critic, data, jax.random.split(key, steps), cfg, next_action)


__all__ = [
    "BATCH_KEYS",
    "CriticState",
    "NextAction",
    "SafetyCritic",
    "SafetyCriticConfig",
    "check_batch",
    "init",
    "loss",
    "pretrain",
    "sample",
    "td_target",
    "update",
    "value",
]
