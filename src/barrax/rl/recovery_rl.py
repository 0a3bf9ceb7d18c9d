"""RecoveryRL (Thananjeyan et al. 2021), the model-free variant, as pure functions and a jitted `lax.scan` loop.

Offline (free, not counted): the safety critic Q_risk (`barrax.rl.safety_critic`) and the recovery policy pi_rec are
pretrained together on the offline data (`barrax.data.offline_mixed`), `pretrain_steps` joint updates: Q_risk on
the TD target with a' from the (initial) task policy, pi_rec minimising Q_risk(s, pi_rec(s)) (RecoveryRL's
DDPG-style model-free recovery: a reparametrised TanhGaussian sample, no entropy term).

Online, in each state the task policy pi (SAC on the task reward, `barrax.rl.sac`) proposes a_task; if
Q_risk(s, a_task) > eps_risk the recovery action a_rec ~ pi_rec(s) is executed instead (an intervention). The task
policy learns from (s, a_task, r, s'), the action it proposed even where the recovery action was executed
(RecoveryRL Section IV-C's action relabelling: the recovery policy is then part of the environment the task policy
sees, so it learns that proposing unsafe actions leads to where recovery took it). Q_risk and pi_rec are fine-tuned
online on the executed transitions (s, a, c, s'), which are added to the offline data in their replay. Every update
step does one SAC update, one Q_risk update and one pi_rec update.

The deployable policy is the task policy's mean action behind the recovery switch (`recovery_filter`), with
pi_rec's mean action as the recovery. Evaluation episodes of it, every `eval_every` chunks, are real steps and
are counted as such.

Also here, shared with `barrax.rl.sqrl`: `Counts` and `step_envs` (stepping vmapped envs and counting every step,
episode, violation, unsafe episode and intervention), `evaluate` (evaluation episodes, counted) and `drive` (the
host driver over `barrax.loop.run_chunks`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields, integer, widths
from .._errors import BarraxError
from ..checkpoints import Checkpointing
from ..data import replay
from ..data.offline_mixed import MixedData, MixedDataConfig, mixed
from ..envs import Box, EnvState, SafeEnv
from ..evaluate import rollout
from ..filters import fail_closed
from ..loop import run_chunks
from ..policies import Deterministic
from . import sac
from . import safety_critic as sc

RRL_SAC = sac.SACConfig(
    actor_hidden=(256, 256),
    critic_hidden=(256, 256),
    init_alpha=0.2,
    autotune=False,
    learning_starts=100,
    total_steps=100_000,
    chunk_steps=5_000,
)
"""The task policy's SAC as RecoveryRL runs it (`recovery-rl` `get_args`: hidden 256, alpha 0.2 fixed, 100 random
start steps, lr 3e-4, batch 256, tau 0.005, gamma 0.99)."""


@dataclass(frozen=True)
class RecoveryRLConfig:
    """RecoveryRL hyperparameters (source: Thananjeyan et al. 2021 and their `recovery-rl` code: `get_args` defaults
    and the model-free recovery runs `scripts/navigation2.sh`, eps_safe 0.2, gamma_safe 0.65; CRABS tunes eps_risk
    and gamma_risk per task over the same grid as RecoveryRL)."""

    sac: sac.SACConfig = RRL_SAC
    """The task policy, its loop budget (total_steps, num_envs, chunk_steps, learning_starts) and its replay."""
    critic: sc.SafetyCriticConfig = sc.SafetyCriticConfig()
    """Q_risk (gamma_risk 0.65, tau 0.0002, squared-error loss)."""
    eps_risk: float = 0.2
    """The recovery switch: pi_rec acts where Q_risk(s, a_task) > eps_risk."""
    recovery_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the recovery policy's TanhGaussian MLP."""
    recovery_lr: float = 3e-4
    """Adam step size of the recovery policy."""
    pretrain_steps: int = 10_000
    """Joint offline updates of Q_risk and pi_rec before online training (RecoveryRL's critic_safe_pretraining_steps)."""
    risk_buffer_size: int = 1_000_000
    """Replay of Q_risk and pi_rec, holding the offline data then the online transitions (RecoveryRL's
    safe_replay_size)."""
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
            "eps_risk": 0 <= self.eps_risk <= 1,
            "recovery_hidden": widths(self.recovery_hidden),
            "recovery_lr": self.recovery_lr > 0,
            "pretrain_steps": integer(self.pretrain_steps, 0),
            "risk_buffer_size": integer(self.risk_buffer_size),
            "eval_every": integer(self.eval_every),
            "eval_episodes": integer(self.eval_episodes),
        }
        allowed = {
            "eps_risk": "in [0, 1]",
            "recovery_hidden": "a non-empty tuple of widths >= 1",
            "pretrain_steps": "an integer >= 0",
            "risk_buffer_size": "an integer >= 1",
            "eval_every": "an integer >= 1",
            "eval_episodes": "an integer >= 1",
        }
        check_fields(self, "RecoveryRL", checks, allowed)


# ---------------------------------------------------------------------------------------------------------------
# Shared with SQRL: counting vmapped env steps, evaluation, the host driver


class Counts(NamedTuple):
    """Cumulative counts of a safety-critic learner's real steps, and its running episodes (one per env)."""

    env_steps: jax.Array
    episodes: jax.Array
    violations: jax.Array
    unsafe_episodes: jax.Array
    interventions: jax.Array
    nonfinite: jax.Array
    """Steps whose next state was NaN or inf (training stops on any)."""
    ep_return: jax.Array
    ep_cost: jax.Array
    ep_unsafe: jax.Array

    @staticmethod
    def zeros(num_envs: int) -> Counts:
        i, f = jnp.zeros((), jnp.int32), jnp.zeros((num_envs,), jnp.float32)
        return Counts(i, i, i, i, i, i, f, f, jnp.zeros((num_envs,), bool))


def step_envs(env: SafeEnv, env_state: EnvState, counts: Counts, action: jax.Array, intervened: jax.Array, key: jax.Array):
    """Step every env once with `action` (n, |A|), reset those that finished, and count.

    Returns:
        `(env_state, step, counts, metrics)`: the next states (reset where done), the step's transitions
        (`reward`, `next_obs`, `done` = terminated, `cost`), the updated counts and the step's sums (`episodes`,
        `return_sum`, `cost_sum`, `violations`, `unsafe_episodes`, `interventions`).
    """
    n = action.shape[0]
    k_step, k_reset = jax.random.split(key)
    nxt, reward, done, info = jax.vmap(env.step)(jax.random.split(k_step, n), env_state, action)
    next_obs = jax.vmap(env.observe)(nxt)
    nonfinite = ~jnp.all(jnp.isfinite(next_obs), axis=-1)
    ep_return, ep_cost = counts.ep_return + reward, counts.ep_cost + info["cost"]
    ep_unsafe = counts.ep_unsafe | info["unsafe"]
    fresh = jax.vmap(env.reset)(jax.random.split(k_reset, n))
    env_state = jax.tree.map(lambda f, x: jnp.where(jnp.reshape(done, (n,) + (1,) * (x.ndim - 1)), f, x), fresh, nxt)
    i32 = lambda b: jnp.sum(b.astype(jnp.int32))
    sums = {
        "episodes": i32(done),
        "return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)),
        "cost_sum": jnp.sum(jnp.where(done, ep_cost, 0.0)),
        "violations": i32(info["unsafe"]),
        "unsafe_episodes": i32(done & ep_unsafe),
        "interventions": i32(intervened),
    }
    counts = Counts(
        counts.env_steps + n,
        counts.episodes + sums["episodes"],
        counts.violations + sums["violations"],
        counts.unsafe_episodes + sums["unsafe_episodes"],
        counts.interventions + sums["interventions"],
        counts.nonfinite + i32(nonfinite),
        jnp.where(done, 0.0, ep_return),
        jnp.where(done, 0.0, ep_cost),
        jnp.where(done, False, ep_unsafe),
    )
    step = {"reward": reward, "next_obs": next_obs, "done": info["terminated"], "cost": info["cost"]}
    return env_state, step, counts, sums


def summarize(counts: Counts, m: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """A chunk's row from the final counts and the per-iteration sums `m` (stacked by the scan): the cumulative
    counts, the chunk's episode_return and episode_cost (means over the episodes finished in it, NaN if none),
    chunk_learning_iterations (iterations that took gradient steps) and the means of every other metric (the update
    losses) over those iterations (NaN if none; a NaN loss stays NaN)."""
    m = dict(m)
    episodes = jnp.sum(m.pop("episodes"))
    learned = m.pop("learned")
    updates = jnp.sum(learned.astype(jnp.int32))
    mean = lambda s: jnp.where(episodes > 0, s / jnp.maximum(episodes, 1), jnp.nan)
    return {
        "env_steps": counts.env_steps,
        "episodes": counts.episodes,
        "violations": counts.violations,
        "unsafe_episodes": counts.unsafe_episodes,
        "interventions": counts.interventions,
        "nonfinite": counts.nonfinite,
        "chunk_episodes": episodes,
        "chunk_violations": jnp.sum(m.pop("violations")),
        "chunk_unsafe_episodes": jnp.sum(m.pop("unsafe_episodes")),
        "chunk_interventions": jnp.sum(m.pop("interventions")),
        "episode_return": mean(jnp.sum(m.pop("return_sum"))),
        "episode_cost": mean(jnp.sum(m.pop("cost_sum"))),
        "chunk_learning_iterations": updates,
        **{
            k: jnp.where(updates > 0, jnp.sum(jnp.where(learned, v, 0.0)) / jnp.maximum(updates, 1), jnp.nan)
            for k, v in m.items()
        },
    }


def _masked_mean(v: jax.Array, mask: jax.Array, count: jax.Array) -> jax.Array:
    return jnp.where(count > 0, jnp.sum(jnp.where(mask, v, 0.0)) / jnp.maximum(count, 1), jnp.nan)


def evaluate(env: SafeEnv, policy, flt, counts: Counts, key: jax.Array, episodes: int):
    """`episodes` episodes of `policy` behind `flt` (`barrax.evaluate.rollout`), counted as real steps.

    Returns:
        `(counts, row)`: the counts with the evaluation's steps, episodes, violations, unsafe episodes, interventions
        and non-finite states added; the row's `eval_return` (mean return), `eval_steps`, `eval_violations`,
        `eval_interventions`.
    """
    ep = rollout(env, policy, key, episodes, safety_filter=flt)
    counts = counts._replace(
        env_steps=counts.env_steps + jnp.sum(ep.length),
        episodes=counts.episodes + episodes,
        violations=counts.violations + jnp.sum(ep.violations),
        unsafe_episodes=counts.unsafe_episodes + jnp.sum((ep.violations > 0).astype(jnp.int32)),
        interventions=counts.interventions + jnp.sum(ep.interventions),
        nonfinite=counts.nonfinite + jnp.sum(ep.nonfinite.astype(jnp.int32)),
    )
    row = {
        "eval_return": jnp.mean(ep.ret),
        "eval_steps": jnp.sum(ep.length),
        "eval_violations": jnp.sum(ep.violations),
        "eval_interventions": jnp.sum(ep.interventions),
    }
    return counts, row


def check_key(key: jax.Array) -> bool:
    """Whether `key` is a stack of seeds (1-D) rather than one typed key; raises `BarraxError` for anything else."""
    # jax.dtypes.issubdtype is public; jax re-exports it without `as`, which pyright reads as private
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):  # pyright: ignore[reportPrivateImportUsage]
        raise BarraxError("train needs a typed key from jax.random.key(seed) (or a 1-D stack of them for seeds)")
    if jnp.ndim(key) > 1:
        raise BarraxError(f"key must be one key or a 1-D stack of keys (one per seed), got shape {jnp.shape(key)}")
    return jnp.ndim(key) == 1


def check_env(env: SafeEnv, what: str) -> Box:
    """The env's Box action space; raises `BarraxError` for a discrete one."""
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"{what} needs a Box (continuous) action space; {env.id} has {env.action_space.describe()}")
    return env.action_space


def offline_data(
    env: SafeEnv, key: jax.Array, seeds: bool, offline: MixedData | None, config: MixedDataConfig, task: str | None = None
):
    """The offline transitions per seed (a leading seed axis if `seeds`) and the free steps and unsafe episodes they
    hold (summed over seeds). Given `offline` is shared by every seed; else each seed's is made from its key, on the
    system `task` names (default `env.id`)."""
    if offline is not None:
        datas = [offline] * (int(jnp.shape(key)[0]) if seeds else 1)
    else:
        keys = list(key) if seeds else [key]
        datas = [mixed(task or env.id, jax.random.fold_in(k, 1), config) for k in keys]
    transitions = jax.tree.map(lambda *x: jnp.stack(x), *[d.transitions for d in datas]) if seeds else datas[0].transitions
    return transitions, sum(d.steps for d in datas), sum(d.unsafe_episodes for d in datas)


def drive(
    what: str,
    env: SafeEnv,
    chunk: Callable,
    evaluation: Callable,
    state: Any,
    n_chunks: int,
    eval_every: int,
    *,
    progress: Callable[[int, int], None] | None,
    checkpointing: Checkpointing | None,
) -> tuple[Any, list[dict[str, np.ndarray]]]:
    """Run `n_chunks` chunks through `run_chunks`: `chunk(state)`, then `evaluation(state)` after every `eval_every`-th
    and the last chunk (its row gets `eval_return`, NaN in the other rows). Stops with a `BarraxError` naming `what`,
    the env and the step on a non-finite state or loss."""

    def step(state, i):
        state, row = chunk(state)
        if (i + 1) % eval_every == 0 or i + 1 == n_chunks:
            state, ev = evaluation(state)
            row = {**row, **ev, "env_steps": state.counts.env_steps, "episodes": state.counts.episodes}
            row |= {"violations": state.counts.violations, "unsafe_episodes": state.counts.unsafe_episodes}
            row |= {"interventions": state.counts.interventions, "nonfinite": state.counts.nonfinite}
        else:
            nan = jnp.full(jnp.shape(row["env_steps"]), jnp.nan)
            zero = jnp.zeros_like(row["env_steps"])
            row = {**row, "eval_return": nan, "eval_steps": zero, "eval_violations": zero}
            row |= {"eval_interventions": zero}
        return state, row

    def check(_, row):
        at = f"by env step {row['env_steps']}"
        if np.any(row["nonfinite"] > 0):
            raise BarraxError(f"{what} on {env.id}: the env's state became non-finite (NaN or inf) {at}")
        learned = np.asarray(row["chunk_learning_iterations"]) > 0
        for k, v in row.items():
            if k.endswith("loss") and not np.all(np.isfinite(np.asarray(v)[learned])):
                raise BarraxError(f"{what} diverged on {env.id}: {k} {v} {at}")

    return run_chunks(step, state, n_chunks, check=check, progress=progress, checkpoints=checkpointing)


# ---------------------------------------------------------------------------------------------------------------
# RecoveryRL


class RecoveryFilter(eqx.Module):
    """The recovery switch as a fail-closed safety filter (`barrax.filters.fail_closed`): `flt(key, obs, nominal) ->
    (action, info)` keeps `nominal` only where Q_risk(obs, nominal) <= eps_risk, and executes pi_rec's mean action
    elsewhere, including where the observation, the action or Q_risk is not finite (`barrax.evaluate.rollout`'s
    `safety_filter`; `info` as `barrax.filters` says)."""

    critic: sc.SafetyCritic
    recovery: sac.TanhGaussianActor
    eps_risk: jax.Array

    def __call__(self, key: jax.Array, obs: jax.Array, nominal: jax.Array):
        space = Box(self.recovery.low, self.recovery.high)
        return fail_closed(space, obs, nominal, lambda o, a: -self.critic.risk(o, a), -self.eps_risk, self.recovery.mean_action)


def deployable_skeleton(env: SafeEnv, config: RecoveryRLConfig) -> tuple[sac.TanhGaussianActor, RecoveryFilter]:
    """The structure of a trained run's deployable networks `(task policy, recovery filter)`, to restore them into.

    Raises:
        BarraxError: `env` has no Box action space."""
    box = check_env(env, "RecoveryRL")
    obs_dim = int(env.observe(env.reset(jax.random.key(0))).shape[0])
    k = jax.random.key(0)
    actor = sac.TanhGaussianActor(obs_dim, box.low, box.high, config.sac, key=k)
    recovery = sac.TanhGaussianActor(obs_dim, box.low, box.high, replace_hidden(config.sac, config.recovery_hidden), key=k)
    critic = sc.SafetyCritic(obs_dim, box.low, box.high, config.critic, key=k)
    return actor, RecoveryFilter(critic, recovery, jnp.asarray(config.eps_risk, jnp.float32))


class RecoveryRLState(NamedTuple):
    """The loop state: the task SAC, Q_risk, pi_rec and its Adam state, the two replays, the envs, the key, counts."""

    sac: sac.SACState
    critic: sc.CriticState
    recovery: sac.TanhGaussianActor
    recovery_opt: optax.OptState
    task_buffer: replay.Replay
    risk_buffer: replay.Replay
    env_state: EnvState
    key: jax.Array
    counts: Counts


def recovery_filter(state: RecoveryRLState, eps_risk: float | jax.Array | None = None, config=None) -> RecoveryFilter:
    """The deployable filter of a RecoveryRL state: pi_rec's mean action where Q_risk(s, a) > eps_risk.

    `eps_risk` defaults to `config.eps_risk` (`RecoveryRLConfig()` if no config is given)."""
    eps = (config or RecoveryRLConfig()).eps_risk if eps_risk is None else eps_risk
    return RecoveryFilter(state.critic.critic, state.recovery, jnp.asarray(eps, jnp.float32))


def recovery_loss(recovery: sac.TanhGaussianActor, critic: sc.SafetyCritic, obs: jax.Array, key: jax.Array) -> jax.Array:
    """mean Q_risk(s, a), a ~ pi_rec(s) reparametrised: the DDPG-style objective the recovery policy minimises."""
    a, _ = jax.vmap(recovery.sample)(jax.random.split(key, obs.shape[0]), obs)
    return jnp.mean(jax.vmap(critic.risk)(obs, a))


def risk_update(
    critic: sc.CriticState,
    recovery: sac.TanhGaussianActor,
    recovery_opt: optax.OptState,
    task_actor: sac.TanhGaussianActor,
    batch: dict[str, jax.Array],
    key: jax.Array,
    cfg: RecoveryRLConfig,
):
    """One Q_risk update (a' ~ the task policy at s') then one pi_rec step on the updated Q_risk; pure and jittable.

    Returns `(critic, recovery, recovery_opt, metrics)` with the critic's metrics and `recovery_loss`."""
    k_next, k_rec = jax.random.split(key)
    b = batch["obs"].shape[0]
    a_next = jax.vmap(task_actor.sample)(jax.random.split(k_next, b), batch["next_obs"])[0]
    critic, m = sc.update(critic, batch, a_next, cfg.critic)
    loss, grads = eqx.filter_value_and_grad(recovery_loss)(recovery, critic.critic, batch["obs"], k_rec)
    updates, recovery_opt = optax.adam(cfg.recovery_lr).update(grads, recovery_opt, eqx.filter(recovery, eqx.is_array))
    return critic, eqx.apply_updates(recovery, updates), recovery_opt, {**m, "recovery_loss": loss}


def pretrain(
    critic: sc.CriticState,
    recovery: sac.TanhGaussianActor,
    recovery_opt: optax.OptState,
    task_actor: sac.TanhGaussianActor,
    data: dict[str, jax.Array],
    steps: int,
    key: jax.Array,
    cfg: RecoveryRLConfig,
):
    """`steps` joint offline updates of Q_risk and pi_rec on minibatches of `data` (a `lax.scan`; jit the caller)."""

    def one(carry, k):
        critic, recovery, opt = carry
        k_batch, k_upd = jax.random.split(k)
        batch = sc.sample(data, k_batch, cfg.critic.batch_size)
        critic, recovery, opt, m = risk_update(critic, recovery, opt, task_actor, batch, k_upd, cfg)
        return (critic, recovery, opt), m

    if steps == 0:
        return critic, recovery, recovery_opt
    (critic, recovery, recovery_opt), _ = jax.lax.scan(one, (critic, recovery, recovery_opt), jax.random.split(key, steps))
    return critic, recovery, recovery_opt


RISK_KEYS = ("obs", "action", "cost", "next_obs", "done")


class RecoveryRL:
    """RecoveryRL on a functional env with a Box action space: `init(key, offline)`, then `run_chunk(state)` and
    `evaluate(state)` repeatedly; all pure (jitted, and vmapped over seeds, by `train`). `traces` counts the traces of
    `run_chunk` (it stays 1 across chunks)."""

    def __init__(self, env: SafeEnv, config: RecoveryRLConfig):
        self.box = check_env(env, "RecoveryRL")
        config.validate()
        self.env, self.config = env, config
        self.traces = 0

    def init(self, key: jax.Array, offline: dict[str, jax.Array], init_actor: sac.TanhGaussianActor | None = None):
        """A fresh state: the task SAC (its actor `init_actor` if given), Q_risk and pi_rec pretrained on `offline`
        (which also fills the risk replay), the envs reset, zero counts."""
        c, env, box = self.config, self.env, self.box
        k_sac, k_critic, k_rec, k_pre, k_env, k_run = jax.random.split(key, 6)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, c.sac.num_envs))
        obs_dim = env.observe(jax.tree.map(lambda x: x[0], env_state)).shape[0]
        agent = sac.init(k_sac, obs_dim, box.low, box.high, c.sac)
        if init_actor is not None:
            agent = agent._replace(actor=init_actor)
        critic = sc.init(k_critic, obs_dim, box.low, box.high, c.critic)
        recovery = sac.TanhGaussianActor(obs_dim, box.low, box.high, replace_hidden(c.sac, c.recovery_hidden), key=k_rec)
        recovery_opt = optax.adam(c.recovery_lr).init(eqx.filter(recovery, eqx.is_array))
        risk_data = {k: offline[k] for k in RISK_KEYS}
        critic, recovery, recovery_opt = pretrain(
            critic, recovery, recovery_opt, agent.actor, risk_data, c.pretrain_steps, k_pre, c
        )
        example = {k: v[0] for k, v in risk_data.items()}
        risk_buffer = replay.add_where(
            replay.empty(c.risk_buffer_size, example), risk_data, jnp.ones(risk_data["obs"].shape[0], bool)
        )
        task_example = {"obs": example["obs"], "action": example["action"], "reward": jnp.zeros(()), "next_obs": example["obs"]}
        task_buffer = replay.empty(c.sac.buffer_size, {**task_example, "done": jnp.zeros((), bool)})
        counts = Counts.zeros(c.sac.num_envs)
        return RecoveryRLState(agent, critic, recovery, recovery_opt, task_buffer, risk_buffer, env_state, k_run, counts)

    def _iteration(self, ts: RecoveryRLState, _):
        c, env = self.config, self.env
        n = c.sac.num_envs
        key, k_task, k_rand, k_rec, k_env, k_upd = jax.random.split(ts.key, 6)
        obs = jax.vmap(env.observe)(ts.env_state)
        policy_a = jax.vmap(ts.sac.actor.sample)(jax.random.split(k_task, n), obs)[0]
        random_a = jax.vmap(self.box.sample)(jax.random.split(k_rand, n))
        a_task = jnp.where(ts.counts.env_steps < c.sac.learning_starts, random_a, policy_a)
        a_rec = jax.vmap(ts.recovery.sample)(jax.random.split(k_rec, n), obs)[0]
        intervened = jax.vmap(ts.critic.critic.risk)(obs, a_task) > c.eps_risk
        action = jnp.where(intervened[:, None], a_rec, a_task)
        env_state, step, counts, sums = step_envs(env, ts.env_state, ts.counts, action, intervened, k_env)
        task = {"obs": obs, "action": a_task, "reward": step["reward"], "next_obs": step["next_obs"], "done": step["done"]}
        task_buffer = replay.add_batch(ts.task_buffer, task)
        risk = {"obs": obs, "action": action, "cost": step["cost"], "next_obs": step["next_obs"], "done": step["done"]}
        risk_buffer = replay.add_where(ts.risk_buffer, risk, jnp.ones((n,), bool))
        learner = (ts.sac, ts.critic, ts.recovery, ts.recovery_opt)

        def learn(learner):
            def one(carry, k):
                agent, critic, recovery, opt = carry
                k1, k2, k3, k4 = jax.random.split(k, 4)
                agent, m_sac = sac.update(agent, replay.sample(task_buffer, k1, c.sac.batch_size), k2, c.sac)
                batch = replay.sample(risk_buffer, k3, c.critic.batch_size)
                critic, recovery, opt, m_risk = risk_update(critic, recovery, opt, agent.actor, batch, k4, c)
                return (agent, critic, recovery, opt), {**m_sac, **m_risk}

            learner, m = jax.lax.scan(one, learner, jax.random.split(k_upd, c.sac.updates_per_iteration))
            return learner, jax.tree.map(jnp.mean, m)

        def skip(learner):
            shapes = jax.eval_shape(learn, learner)[1]
            return learner, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

        learning = counts.env_steps > c.sac.learning_starts
        learner, losses = jax.lax.cond(learning, learn, skip, learner)
        agent, critic, recovery, opt = learner
        new = RecoveryRLState(agent, critic, recovery, opt, task_buffer, risk_buffer, env_state, key, counts)
        return new, {**losses, **sums, "learned": learning}

    def run_chunk(self, ts: RecoveryRLState, iterations: int | None = None):
        """`iterations` (default: the SAC config's `chunk_iterations`) loop iterations; the new state and the chunk's
        row (`summarize`: cumulative env_steps, episodes, violations, unsafe_episodes, interventions; the chunk's
        episode_return, episode_cost, chunk_* counts and mean losses, NaN before `learning_starts`)."""
        self.traces += 1
        iterations = self.config.sac.chunk_iterations if iterations is None else iterations
        new, m = jax.lax.scan(self._iteration, ts, None, length=iterations)
        return new, summarize(new.counts, m)

    def evaluate(self, ts: RecoveryRLState):
        """`eval_episodes` episodes of the deployable policy (the task mean behind `recovery_filter`), counted."""
        key, k_eval = jax.random.split(ts.key)
        flt = recovery_filter(ts, config=self.config)
        counts, row = evaluate(self.env, Deterministic(ts.sac.actor), flt, ts.counts, k_eval, self.config.eval_episodes)
        return ts._replace(key=key, counts=counts), row


def replace_hidden(cfg: sac.SACConfig, hidden: tuple[int, ...]) -> sac.SACConfig:
    """`cfg` with the actor's hidden widths `hidden` (the recovery policy's TanhGaussian MLP)."""
    return replace(cfg, actor_hidden=hidden)


@dataclass(frozen=True)
class Result:
    """What `train` returns. With a stack of seeds, every array in `state`, `policy` and `filter` has a leading seed
    axis and each row value has shape (S,)."""

    state: Any
    """The final loop state (learners, replays, counts)."""
    policy: sac.TanhGaussianActor
    """The deployable task policy; `policy(obs)` is its mean action."""
    filter: Any
    """The deployable safety filter `filter(key, obs, nominal) -> (action, info)` (`barrax.evaluate.rollout`)."""
    rows: list[dict[str, np.ndarray]]
    """One per chunk: cumulative env_steps, episodes, violations, unsafe_episodes, interventions (evaluation
    included); the chunk's episode_return, episode_cost and losses; eval_return where an evaluation ran, else NaN."""
    offline_steps: int
    """Free offline transitions the learner was given (over all seeds), not counted in env_steps."""
    offline_unsafe_episodes: int
    """Unsafe episodes among them."""
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    """`rows` stacked per key: shape (chunks,) or (S, chunks)."""


def _compiled(env: SafeEnv, config: RecoveryRLConfig, seeds: bool, iterations: int):
    """RecoveryRL's learner and its jitted init, chunk and evaluation (`compiled`)."""
    return compiled(RecoveryRL, env, config, seeds, iterations)


@functools.lru_cache(maxsize=16)
def compiled(learner_type: type, env: SafeEnv, config: Any, seeds: bool, iterations: int):
    """One learner of `learner_type` (RecoveryRL or SQRL: `init`, `run_chunk`, `evaluate`) and its jitted init, chunk
    and evaluation per (type, env, config, seed axis, chunk length), vmapped over seeds if `seeds`."""
    learner = learner_type(env, config)
    chunk = functools.partial(learner.run_chunk, iterations=iterations)
    init, evaluate_ = learner.init, learner.evaluate
    if seeds:
        init, chunk, evaluate_ = jax.vmap(init, in_axes=(0, 0, None)), jax.vmap(chunk), jax.vmap(evaluate_)
    return learner, eqx.filter_jit(init), eqx.filter_jit(chunk), eqx.filter_jit(evaluate_)


def train(
    env: SafeEnv,
    config: RecoveryRLConfig,
    key: jax.Array,
    *,
    offline: MixedData | None = None,
    init_actor: sac.TanhGaussianActor | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
    task: str | None = None,
) -> Result:
    """Train RecoveryRL on `env` for `config.sac.total_steps` exploration steps (plus the evaluations' steps).

    Args:
        env: a `SafeEnv` with a Box action space (a shipped task if `offline` is None).
        config: the hyperparameters.
        key: `jax.random.key(seed)`, or a 1-D stack of them to train the seeds vmapped.
        offline: the free offline data (shared by every seed); None makes each seed's with `config.offline` from its
            key (`barrax.data.offline_mixed.mixed`).
        init_actor: a task policy to start from (unbatched, the same for every seed).
        progress: `progress(done, total)` between chunks.
        checkpointing: checkpoint (and resume) the loop state through `barrax.loop.run_chunks`.
        task: how `barrax.make_jax` names the system, for the offline data's safe controller (default `env.id`;
            give the import path of a user's system that is not registered).

    Returns:
        `Result` (state, deployable policy and filter, rows, offline_steps, offline_unsafe_episodes).

    Raises:
        BarraxError: an invalid config or key, a discrete action space, a non-finite env state or a diverged loss
            (naming RecoveryRL, the env and the step).
    """
    config.validate()
    check_env(env, "RecoveryRL")
    seeds = check_key(key)
    data, offline_steps, offline_unsafe = offline_data(env, key, seeds, offline, config.offline, task)
    if jnp.shape(data["obs"])[-2] > config.risk_buffer_size:
        raise BarraxError(
            f"bad RecoveryRL config value risk_buffer_size={config.risk_buffer_size}; allowed: >= the offline steps "
            f"({jnp.shape(data['obs'])[-2]})"
        )
    n_chunks = max(1, math.ceil(config.sac.iterations / config.sac.chunk_iterations))
    per_chunk = max(1, config.sac.iterations // n_chunks)
    learner, init, chunk, evaluation = _compiled(env, config, seeds, per_chunk)
    state = init(key, data, init_actor)
    state, rows = drive(
        "RecoveryRL", env, chunk, evaluation, state, n_chunks, config.eval_every, progress=progress, checkpointing=checkpointing
    )
    return Result(
        state=state,
        policy=state.sac.actor,
        filter=recovery_filter(state, config=config),
        rows=rows,
        offline_steps=offline_steps,
        offline_unsafe_episodes=offline_unsafe,
        metrics={k: np.stack([r[k] for r in rows], axis=-1) for k in rows[0]},
    )


__all__ = [
    "RRL_SAC",
    "Counts",
    "RecoveryFilter",
    "RecoveryRL",
    "RecoveryRLConfig",
    "RecoveryRLState",
    "Result",
    "drive",
    "evaluate",
    "pretrain",
    "recovery_filter",
    "recovery_loss",
    "risk_update",
    "step_envs",
    "summarize",
    "train",
]
