"""SAC on a black-box gymnasium env: a Python step loop on the real system, jitted chunks of gradient updates.

The env is stepped on the host (gymnasium MuJoCo envs can't be traced); every `update_every` steps the new
transitions are written into the device replay and `update_every * updates_per_step` SAC updates run in one
jitted `lax.scan`, so the Python overhead is one dispatch per chunk, not per update. Everything else (the
learner, the losses, the replay) is `barrax.rl.sac`. Every real step is counted, exploration and evaluation
alike, and every violation (`info["unsafe"]`, e.g. a fall under `SafetyWrapper`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..data import replay
from ..envs import run_episodes
from . import sac


@dataclass(frozen=True)
class GymLoopConfig:
    """How the host loop interleaves real steps, updates and evaluations (the SAC itself is a `SACConfig`)."""

    update_every: int = 50
    """Real steps between two jitted update chunks (the replay capacity must be a multiple of it)."""
    eval_every: int = 10_000
    """Real steps between evaluations of the deterministic policy (each one is a `Snapshot`)."""
    eval_episodes: int = 5
    """Episodes per evaluation."""

    def validate(self, cfg: sac.SACConfig) -> None:
        if self.update_every < 1 or cfg.buffer_size % self.update_every:
            raise BarraxError(f"update_every={self.update_every} must be >= 1 and divide buffer_size={cfg.buffer_size}")
        if abs(self.update_every * cfg.updates_per_step - round(self.update_every * cfg.updates_per_step)) > 1e-9:
            raise BarraxError(f"update_every * updates_per_step must be whole, got {self.update_every} * {cfg.updates_per_step}")
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise BarraxError(f"eval_every and eval_episodes must be >= 1, got {self.eval_every}, {self.eval_episodes}")


@dataclass(frozen=True)
class Snapshot:
    """The deterministic actor after `steps` training steps, with its evaluation on the real system."""

    steps: int
    mean_return: float
    std_return: float
    mean_length: float
    actor: sac.TanhGaussianActor


@functools.lru_cache(maxsize=8)
def _jitted(cfg: sac.SACConfig, n_updates: int):
    @eqx.filter_jit
    def learn(state, buffer, batch, key):
        buffer = replay.add_batch(buffer, batch)

        def one(s, k):
            kb, ku = jax.random.split(k)
            return sac.update(s, replay.sample(buffer, kb, cfg.batch_size), ku, cfg)

        state, m = jax.lax.scan(one, state, jax.random.split(key, n_updates))
        return state, buffer, jax.tree.map(jnp.mean, m)

    @eqx.filter_jit
    def store(buffer, batch):
        return replay.add_batch(buffer, batch)

    return learn, store


_sample = eqx.filter_jit(lambda actor, key, obs: actor.sample(key, obs)[0])
_mean = eqx.filter_jit(lambda actor, obs: actor.mean_action(obs))


def evaluate_actor(env: gymnasium.Env, actor, episodes: int, seed: int) -> dict:
    """Deterministic episodes of `actor` on `env`: returns, lengths, real steps and violations."""
    steps = run_episodes(env, lambda obs, _: _mean(actor, jnp.asarray(obs, jnp.float32)), episodes, seed=seed)
    returns, lengths = steps.returns.tolist(), steps.lengths.tolist()
    return {"returns": returns, "lengths": lengths, "steps": int(sum(lengths)), "violations": int(steps.unsafe.sum())}


def train(
    make_env: Callable[[], gymnasium.Env],
    cfg: sac.SACConfig,
    loop: GymLoopConfig,
    seed: int = 0,
    *,
    on_snapshot: Callable[[Snapshot, dict], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[sac.SACState, list[Snapshot], dict]:
    """Train SAC for `cfg.total_steps` real steps on `make_env()`; returns the learner, the snapshots and counts.

    `on_snapshot(snapshot, counts)` runs after each evaluation (e.g. to save the actor). Counts: `train_steps`,
    `eval_steps`, `train_violations`, `eval_violations`, `episodes`, `wall_s`.
    """
    cfg.validate()
    loop.validate(cfg)
    if cfg.num_envs != 1:
        raise BarraxError(f"the gymnasium loop steps one env; num_envs must be 1, got {cfg.num_envs}")
    env, eval_env = make_env(), make_env()
    space = env.action_space
    if not isinstance(space, gymnasium.spaces.Box):
        raise BarraxError(f"SAC needs a Box action space; the env has {space}")
    assert env.observation_space.shape is not None  # a flat observation vector (np.prod(None) is None)
    obs_dim = int(np.prod(env.observation_space.shape))
    key = jax.random.key(seed)
    key, k_init = jax.random.split(key)
    state = sac.init(k_init, obs_dim, space.low, space.high, cfg)
    example = {
        "obs": jnp.zeros(obs_dim, jnp.float32),
        "action": jnp.zeros(space.shape, jnp.float32),
        "reward": jnp.zeros((), jnp.float32),
        "next_obs": jnp.zeros(obs_dim, jnp.float32),
        "done": jnp.zeros((), bool),
    }
    buffer = replay.empty(cfg.buffer_size, example)
    n_updates = int(round(loop.update_every * cfg.updates_per_step))
    learn, store = _jitted(cfg, n_updates)
    rng = np.random.default_rng(seed)
    stage = {k: [] for k in example}
    counts: dict[str, float] = {"train_steps": 0, "eval_steps": 0, "train_violations": 0, "eval_violations": 0, "episodes": 0}
    snapshots: list[Snapshot] = []
    start = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    episode = 0
    for step in range(1, cfg.total_steps + 1):
        if step <= cfg.learning_starts:
            action = rng.uniform(space.low, space.high).astype(np.float32)
        else:
            key, k = jax.random.split(key)
            action = np.asarray(_sample(state.actor, k, jnp.asarray(obs, jnp.float32)))
        nxt, reward, term, trunc, info = env.step(action)
        counts["train_violations"] += int(bool(info.get("unsafe", False)))
        for name, value in zip(stage, (obs, action, reward, nxt, term)):
            stage[name].append(value)
        obs = nxt
        if term or trunc:
            episode += 1
            counts["episodes"] += 1
            obs, _ = env.reset(seed=seed + episode)
        if step % loop.update_every == 0:
            batch = {k: jnp.asarray(np.asarray(v), example[k].dtype) for k, v in stage.items()}
            stage = {k: [] for k in example}
            if step > cfg.learning_starts:
                key, k = jax.random.split(key)
                state, buffer, m = learn(state, buffer, batch, k)
                if not math.isfinite(float(m["critic_loss"])):
                    raise BarraxError(f"SAC diverged at real step {step}: critic loss {float(m['critic_loss'])}")
            else:
                buffer = store(buffer, batch)
        if step % loop.eval_every == 0 or step == cfg.total_steps:
            ev = evaluate_actor(eval_env, state.actor, loop.eval_episodes, seed=10_000 * (seed + 1) + step)
            counts["eval_steps"] += ev["steps"]
            counts["eval_violations"] += ev["violations"]
            snap = Snapshot(
                step, float(np.mean(ev["returns"])), float(np.std(ev["returns"])), float(np.mean(ev["lengths"])), state.actor
            )
            snapshots.append(snap)
            counts["train_steps"] = step
            counts["wall_s"] = time.perf_counter() - start
            if on_snapshot is not None:
                on_snapshot(snap, dict(counts))
        if progress is not None and step % loop.update_every == 0:
            progress(step, cfg.total_steps)
    counts["train_steps"] = cfg.total_steps
    counts["wall_s"] = time.perf_counter() - start
    return state, snapshots, counts
