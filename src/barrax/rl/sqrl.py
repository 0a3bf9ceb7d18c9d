"""SQRL (Srinivasan et al. 2020, "Learning to be Safe: Deep RL with a Safety Critic") as pure functions and a jitted
`lax.scan` loop.

Pretraining: the safety critic Q_safe (`barrax.rl.safety_critic`, binary cross-entropy on the logits as SQRL's code)
is fitted on the free offline data (SQRL pretrains it in "an easier environment"; CRABS gives these baselines the
offline data instead), a' from the initial policy.

Fine-tuning, online: the policy pi (SAC, `barrax.rl.sac`) draws up to K candidate actions and the first with
Q_safe(s, a) <= eps_safe is executed; if none passes, the least risky (SQRL's rejection-sampled safe policy; an
intervention is a step whose first candidate was rejected). Each update step fits the SAC critics, then the actor on
SQRL's Lagrangian

    E_s,a~pi [alpha log pi(a | s) - Q(s, a) + lambda (Q_safe(s, a) - eps_safe)],

then alpha, then lambda by dual ascent on log lambda towards E[Q_safe(s, a ~ pi)] = eps_safe (lambda grows while the
policy's risk exceeds the target), then Q_safe on the executed transitions (a' ~ pi(s')). The deployable policy is
the actor's mean action behind the same rejection filter (`rejection_filter`).

The loop, counts, evaluation and driver are RecoveryRL's (`barrax.rl.recovery_rl`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields, integer
from .._errors import BarraxError
from ..checkpoints import Checkpointing
from ..data import replay
from ..data.offline_mixed import MixedData, MixedDataConfig
from ..envs import Box, EnvState, SafeEnv
from ..filters import fail_closed
from ..policies import Deterministic
from . import sac
from . import safety_critic as sc
from .recovery_rl import Counts, Result, check_env, check_key, compiled, drive, evaluate, offline_data, step_envs, summarize

SQRL_SAC = sac.SACConfig(
    actor_hidden=(256, 256), critic_hidden=(256, 256), learning_starts=100, total_steps=100_000, chunk_steps=5_000
)
"""SQRL's SAC (`krishpop/sqrl` `configs/sqrl.gin`: lr 3e-4, gamma 0.99, tau 0.005, alpha learned), with RecoveryRL's
widths and random start steps, as the CRABS comparison runs both baselines alike."""

SQRL_CRITIC = sc.SafetyCriticConfig(gamma_risk=0.7, tau=0.005, loss="bce")
"""Q_safe as SQRL's `configs/sqrl.gin` (SAFETY_GAMMA 0.7, binary cross-entropy, lr 3e-4)."""


@dataclass(frozen=True)
class SQRLConfig:
    """SQRL hyperparameters (source: Srinivasan et al. 2020 and `krishpop/sqrl` `configs/sqrl.gin`: TARGET_SAFETY
    0.1, SAFETY_GAMMA 0.7, lambda_initial 1, lambda Adam 3e-4; K = 100 candidates as RecoveryRL's SQRL comparison
    `safe_samples`)."""

    sac: sac.SACConfig = SQRL_SAC
    """The policy, its loop budget (total_steps, num_envs, chunk_steps, learning_starts) and its replay."""
    critic: sc.SafetyCriticConfig = SQRL_CRITIC
    """Q_safe."""
    eps_safe: float = 0.1
    """The risk target: candidates with Q_safe > eps_safe are rejected, and the Lagrangian's constraint level."""
    candidates: int = 100
    """K, the actions drawn from pi per step before the least risky is taken."""
    lambda_init: float = 1.0
    """Initial Lagrange multiplier."""
    lambda_lr: float = 3e-4
    """Adam step size of log lambda."""
    pretrain_steps: int = 10_000
    """Offline updates of Q_safe before fine-tuning (as RecoveryRL's critic pretraining)."""
    offline: MixedDataConfig = MixedDataConfig()
    """The free offline data made when `train` is given none (CRABS: 40K steps)."""
    eval_every: int = 1
    """Evaluate the deployable policy after every `eval_every` chunks (and after the last)."""
    eval_episodes: int = 5
    """Evaluation episodes each time (real steps, counted)."""

    def validate(self) -> None:
        self.sac.validate()
        self.critic.validate()
        self.offline.validate()
        checks = {
            "eps_safe": 0 <= self.eps_safe <= 1,
            "candidates": integer(self.candidates),
            "lambda_init": self.lambda_init > 0,
            "lambda_lr": self.lambda_lr > 0,
            "pretrain_steps": integer(self.pretrain_steps, 0),
            "eval_every": integer(self.eval_every),
            "eval_episodes": integer(self.eval_episodes),
        }
        allowed = {
            "eps_safe": "in [0, 1]",
            "candidates": "an integer >= 1",
            "pretrain_steps": "an integer >= 0",
            "eval_every": "an integer >= 1",
            "eval_episodes": "an integer >= 1",
        }
        check_fields(self, "SQRL", checks, allowed)


def reject(risk: jax.Array, cands: jax.Array, eps: jax.Array | float) -> tuple[jax.Array, jax.Array]:
    """The first of `cands` (K, |A|) with `risk` (K,) <= eps, else the least risky; and whether the first was rejected."""
    ok = risk <= eps
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmin(risk))
    return cands[pick], ~ok[0]


class RejectionFilter(eqx.Module):
    """SQRL's rejection as a fail-closed safety filter (`barrax.filters.fail_closed`): `flt(key, obs, nominal) ->
    (action, info)` keeps `nominal` only if Q_safe(obs, nominal) <= eps_safe (a finite observation, action and
    value); else the first of K - 1 actions drawn from the actor that passes, else the least risky of them
    (`barrax.evaluate.rollout`'s `safety_filter`; `info` as `barrax.filters` says)."""

    critic: sc.SafetyCritic
    actor: sac.TanhGaussianActor
    eps_safe: jax.Array
    candidates: int = eqx.field(static=True)

    def __call__(self, key: jax.Array, obs: jax.Array, nominal: jax.Array):
        drawn = jax.vmap(self.actor.sample, (0, None))(jax.random.split(key, max(self.candidates - 1, 1)), obs)[0]
        risk = jax.vmap(self.critic.risk, (None, 0))(obs, drawn)
        fallback = reject(jnp.where(jnp.isfinite(risk), risk, jnp.inf), drawn, self.eps_safe)[0]
        space = Box(self.actor.low, self.actor.high)
        return fail_closed(space, obs, nominal, lambda o, a: -self.critic.risk(o, a), -self.eps_safe, lambda o: fallback)


def deployable_skeleton(env: SafeEnv, config: SQRLConfig) -> tuple[sac.TanhGaussianActor, RejectionFilter]:
    """The structure of a trained run's deployable networks `(actor, rejection filter)`, to restore them into.

    Raises:
        BarraxError: `env` has no Box action space."""
    box = check_env(env, "SQRL")
    obs_dim = int(env.observe(env.reset(jax.random.key(0))).shape[0])
    k = jax.random.key(0)
    actor = sac.TanhGaussianActor(obs_dim, box.low, box.high, config.sac, key=k)
    critic = sc.SafetyCritic(obs_dim, box.low, box.high, config.critic, key=k)
    return actor, RejectionFilter(critic, actor, jnp.asarray(config.eps_safe, jnp.float32), config.candidates)


class SQRLState(NamedTuple):
    """The loop state: the SAC learner, Q_safe, log lambda and its Adam state, the replay, the envs, key, counts."""

    sac: sac.SACState
    critic: sc.CriticState
    log_lambda: jax.Array
    lambda_opt: optax.OptState
    buffer: replay.Replay
    env_state: EnvState
    key: jax.Array
    counts: Counts


def rejection_filter(state: SQRLState, config: SQRLConfig | None = None) -> RejectionFilter:
    """The deployable filter of an SQRL state (eps_safe and K from `config`, default `SQRLConfig()`)."""
    c = config or SQRLConfig()
    return RejectionFilter(state.critic.critic, state.sac.actor, jnp.asarray(c.eps_safe, jnp.float32), c.candidates)


def lagrangian_actor_loss(actor, critics, log_alpha, log_lambda, safety, obs, key, cfg: SQRLConfig):
    """mean(alpha log pi(a | s) - min Q(s, a) + lambda (Q_safe(s, a) - eps_safe)), a ~ pi(s); `(loss, (logp, risk))`."""
    a, logp = jax.vmap(actor.sample)(jax.random.split(key, obs.shape[0]), obs)
    q = jax.vmap(critics.min_q)(obs, a)
    risk = jax.vmap(safety.risk)(obs, a)
    alpha, lam = jax.lax.stop_gradient(jnp.exp(log_alpha)), jax.lax.stop_gradient(jnp.exp(log_lambda))
    return jnp.mean(alpha * logp - q + lam * (risk - cfg.eps_safe)), (logp, risk)


def update(ts: SQRLState, batch: dict[str, jax.Array], key: jax.Array, cfg: SQRLConfig):
    """One SQRL update on `batch` (obs, action, reward, cost, next_obs, done): the SAC critics, the actor on the
    Lagrangian, alpha, lambda, then Q_safe. Returns `(sac, critic, log_lambda, lambda_opt, metrics)`."""
    c = cfg.sac
    k_sac, k_actor, k_next = jax.random.split(key, 3)
    task = {k: batch[k] for k in sac.BATCH_KEYS}
    agent, m = sac.update(ts.sac, task, k_sac, c, train_actor=False)  # the critics and their targets
    (a_loss, (logp, risk)), grads = eqx.filter_value_and_grad(lagrangian_actor_loss, has_aux=True)(
        agent.actor, agent.critics, agent.log_alpha, ts.log_lambda, ts.critic.critic, batch["obs"], k_actor, cfg
    )
    updates, actor_opt = optax.adam(c.actor_lr).update(grads, agent.actor_opt, eqx.filter(agent.actor, eqx.is_array))
    agent = agent._replace(actor=eqx.apply_updates(agent.actor, updates), actor_opt=actor_opt)
    if c.autotune:
        target = -float(agent.actor.action_dim) if c.target_entropy is None else float(c.target_entropy)
        gap = jax.lax.stop_gradient(jnp.mean(logp) + target)
        al_update, alpha_opt = optax.adam(c.alpha_lr).update(-gap, agent.alpha_opt, agent.log_alpha)
        new_log_alpha = jnp.asarray(optax.apply_updates(agent.log_alpha, al_update))
        agent = agent._replace(log_alpha=new_log_alpha, alpha_opt=alpha_opt)
    violation = jax.lax.stop_gradient(jnp.mean(risk) - cfg.eps_safe)
    l_update, lambda_opt = optax.adam(cfg.lambda_lr).update(-violation, ts.lambda_opt, ts.log_lambda)  # ascent
    log_lambda = jnp.asarray(optax.apply_updates(ts.log_lambda, l_update))
    a_next = jax.vmap(agent.actor.sample)(jax.random.split(k_next, batch["obs"].shape[0]), batch["next_obs"])[0]
    critic, m_risk = sc.update(ts.critic, {k: batch[k] for k in sc.BATCH_KEYS}, a_next, cfg.critic)
    metrics = {**m, **m_risk, "actor_loss": a_loss, "alpha": jnp.exp(agent.log_alpha), "lambda": jnp.exp(log_lambda)}
    return agent, critic, log_lambda, lambda_opt, {**metrics, "policy_risk": jnp.mean(risk)}


BUFFER_KEYS = ("obs", "action", "reward", "cost", "next_obs", "done")


class SQRL:
    """SQRL on a functional env with a Box action space: `init(key, offline)`, then `run_chunk(state)` and
    `evaluate(state)`; pure (jitted and vmapped by `train`); `traces` counts `run_chunk`'s traces."""

    def __init__(self, env: SafeEnv, config: SQRLConfig):
        self.box = check_env(env, "SQRL")
        config.validate()
        self.env, self.config = env, config
        self.traces = 0

    def init(self, key: jax.Array, offline: dict[str, jax.Array], init_actor: sac.TanhGaussianActor | None = None):
        """A fresh state: the SAC learner (its actor `init_actor` if given), Q_safe pretrained on `offline` (a' from
        the initial actor), lambda = lambda_init, an empty replay, the envs reset, zero counts."""
        c, env, box = self.config, self.env, self.box
        k_sac, k_critic, k_pre, k_env, k_run = jax.random.split(key, 5)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, c.sac.num_envs))
        obs_dim = env.observe(jax.tree.map(lambda x: x[0], env_state)).shape[0]
        agent = sac.init(k_sac, obs_dim, box.low, box.high, c.sac)
        if init_actor is not None:
            agent = agent._replace(actor=init_actor)
        critic = sc.init(k_critic, obs_dim, box.low, box.high, c.critic)
        data = {k: offline[k] for k in sc.BATCH_KEYS}

        def one(critic, k):
            k_batch, k_next = jax.random.split(k)
            batch = sc.sample(data, k_batch, c.critic.batch_size)
            a_next = jax.vmap(agent.actor.sample)(jax.random.split(k_next, c.critic.batch_size), batch["next_obs"])[0]
            return sc.update(critic, batch, a_next, c.critic)[0], None

        if c.pretrain_steps:
            critic, _ = jax.lax.scan(one, critic, jax.random.split(k_pre, c.pretrain_steps))
        log_lambda = jnp.asarray(math.log(c.lambda_init), jnp.float32)
        example = {k: data[k][0] for k in ("obs", "action", "cost", "next_obs", "done")}
        buffer = replay.empty(c.sac.buffer_size, {**example, "reward": jnp.zeros((), jnp.float32)})
        counts = Counts.zeros(c.sac.num_envs)
        return SQRLState(agent, critic, log_lambda, optax.adam(c.lambda_lr).init(log_lambda), buffer, env_state, k_run, counts)

    def _iteration(self, ts: SQRLState, _):
        c, env = self.config, self.env
        n, k_count = c.sac.num_envs, c.candidates
        key, k_cand, k_rand, k_env, k_upd = jax.random.split(ts.key, 5)
        obs = jax.vmap(env.observe)(ts.env_state)
        keys = jax.random.split(k_cand, (n, k_count))
        policy = jax.vmap(jax.vmap(ts.sac.actor.sample, (0, None)))(keys, obs)[0]  # (n, K, |A|)
        uniform = jax.vmap(jax.vmap(self.box.sample))(jax.random.split(k_rand, (n, k_count)))
        cands = jnp.where(ts.counts.env_steps < c.sac.learning_starts, uniform, policy)
        risk = jax.vmap(jax.vmap(ts.critic.critic.risk, (None, 0)))(obs, cands)  # (n, K)
        action, intervened = jax.vmap(reject, (0, 0, None))(risk, cands, c.eps_safe)
        env_state, step, counts, sums = step_envs(env, ts.env_state, ts.counts, action, intervened, k_env)
        row = {"obs": obs, "action": action, **{k: step[k] for k in ("reward", "cost", "next_obs", "done")}}
        buffer = replay.add_batch(ts.buffer, row)
        learner = (ts.sac, ts.critic, ts.log_lambda, ts.lambda_opt)

        def learn(learner):
            def one(carry, k):
                k_batch, k_step = jax.random.split(k)
                agent, critic, log_lambda, lambda_opt = carry
                inner = ts._replace(sac=agent, critic=critic, log_lambda=log_lambda, lambda_opt=lambda_opt)
                *carry, m = update(inner, replay.sample(buffer, k_batch, c.sac.batch_size), k_step, c)
                return tuple(carry), m

            learner, m = jax.lax.scan(one, learner, jax.random.split(k_upd, c.sac.updates_per_iteration))
            return learner, jax.tree.map(jnp.mean, m)

        def skip(learner):
            shapes = jax.eval_shape(learn, learner)[1]
            return learner, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

        learning = counts.env_steps > c.sac.learning_starts
        (agent, critic, log_lambda, lambda_opt), losses = jax.lax.cond(learning, learn, skip, learner)
        new = SQRLState(agent, critic, log_lambda, lambda_opt, buffer, env_state, key, counts)
        return new, {**losses, **sums, "learned": learning}

    def run_chunk(self, ts: SQRLState, iterations: int | None = None):
        """`iterations` (default: the SAC config's `chunk_iterations`) iterations; the new state and the chunk's row
        (`barrax.rl.recovery_rl.summarize`)."""
        self.traces += 1
        iterations = self.config.sac.chunk_iterations if iterations is None else iterations
        new, m = jax.lax.scan(self._iteration, ts, None, length=iterations)
        return new, summarize(new.counts, m)

    def evaluate(self, ts: SQRLState):
        """`eval_episodes` episodes of the deployable policy (the actor's mean behind `rejection_filter`), counted."""
        key, k_eval = jax.random.split(ts.key)
        flt = rejection_filter(ts, self.config)
        counts, row = evaluate(self.env, Deterministic(ts.sac.actor), flt, ts.counts, k_eval, self.config.eval_episodes)
        return ts._replace(key=key, counts=counts), row


def _compiled(env: SafeEnv, config: SQRLConfig, seeds: bool, iterations: int):
    """SQRL's learner and its jitted init, chunk and evaluation (`barrax.rl.recovery_rl.compiled`)."""
    return compiled(SQRL, env, config, seeds, iterations)


def train(
    env: SafeEnv,
    config: SQRLConfig,
    key: jax.Array,
    *,
    offline: MixedData | None = None,
    init_actor: sac.TanhGaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
    task: str | None = None,
) -> Result:
    """Train SQRL on `env` for `config.sac.total_steps` exploration steps (plus the evaluations' steps).

    Args:
        env: a `SafeEnv` with a Box action space (a shipped task if `offline` is None).
        config: the hyperparameters.
        key: `jax.random.key(seed)`, or a 1-D stack of them to train the seeds vmapped.
        offline: the free offline data (shared by every seed); None makes each seed's with `config.offline`.
        init_actor: a policy to start from (unbatched, the same for every seed).
        progress: `progress(done, total)` between chunks.
        checkpointing: checkpoint (and resume) the loop state through `barrax.loop.run_chunks`.
        task: how `barrax.make_jax` names the system, for the offline data's safe controller (default `env.id`;
            give the import path of a user's system that is not registered).

    Returns:
        `barrax.rl.recovery_rl.Result`: the state, the deployable policy (the actor) and `rejection_filter`, the
        rows, and the free offline steps and unsafe episodes.

    Raises:
        BarraxError: an invalid config or key, a discrete action space, a non-finite env state or a diverged loss
            (naming SQRL, the env and the step).
    """
    config.validate()
    check_env(env, "SQRL")
    seeds = check_key(key)
    data, offline_steps, offline_unsafe = offline_data(env, key, seeds, offline, config.offline, task)
    missing = [k for k in sc.BATCH_KEYS if k not in data]
    if missing:
        raise BarraxError(f"SQRL offline data lacks {', '.join(missing)}")
    n_chunks = max(1, math.ceil(config.sac.iterations / config.sac.chunk_iterations))
    per_chunk = max(1, config.sac.iterations // n_chunks)
    _, init, chunk, evaluation = _compiled(env, config, seeds, per_chunk)
    state = init(key, data, init_actor)
    state, rows = drive(
        "SQRL", env, chunk, evaluation, state, n_chunks, config.eval_every, progress=progress, checkpointing=checkpointing
    )
    return Result(
        state=state,
        policy=state.sac.actor,
        filter=rejection_filter(state, config),
        rows=rows,
        offline_steps=offline_steps,
        offline_unsafe_episodes=offline_unsafe,
        metrics={k: np.stack([r[k] for r in rows], axis=-1) for k in rows[0]},
    )


__all__ = [
    "SQRL",
    "SQRLConfig",
    "SQRLState",
    "SQRL_CRITIC",
    "SQRL_SAC",
    "RejectionFilter",
    "lagrangian_actor_loss",
    "reject",
    "rejection_filter",
    "train",
    "update",
]
