"""PPO (Schulman et al. 2017) for continuous actions on a black-box gymnasium env, CleanRL's MuJoCo defaults.

`ppo_continuous_action.py` settings: one env, rollouts of 2048 steps, GAE(0.99, 0.95), 10 epochs of 32 minibatches,
clip 0.2, value coefficient 0.5, no entropy bonus, Adam 3e-4 annealed linearly to 0, gradient norm clipped at 0.5,
64x64 tanh actor and critic, a state-independent log-std, running observation normalisation (clipped at 10) and
reward scaling by the running std of the discounted return (clipped at 10), actions clipped to the box.

The env is stepped on the host (one jitted policy call per step); GAE and the whole update (epochs x minibatches)
are one jitted function per rollout. Episode returns are those of the env's own reward, before any scaling.
Every real step and violation (`info["unsafe"]`) is counted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields
from .._errors import BarraxError
from ..loop import run_chunks
from ..nn import MLP


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: CleanRL's `ppo_continuous_action.py`)."""

    total_steps: int = 1_000_000
    """Real environment steps."""
    num_steps: int = 2048
    """Steps per rollout (one update per rollout)."""
    epochs: int = 10
    """Passes over each rollout."""
    minibatches: int = 32
    """Minibatches per pass (num_steps must be a multiple)."""
    lr: float = 3e-4
    """Adam step size (annealed linearly to 0 over training if `anneal_lr`)."""
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    """Clipping of the probability ratio (and of the value update)."""
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the actor and the critic (tanh)."""
    clip_obs: float = 10.0
    """Normalised observations are clipped to +-clip_obs."""
    clip_reward: float = 10.0
    """Scaled rewards are clipped to +-clip_reward."""

    def validate(self) -> None:
        ok = {
            "total_steps": self.total_steps >= self.num_steps,
            "num_steps": self.num_steps >= 1,
            "minibatches": self.minibatches >= 1 and self.num_steps % self.minibatches == 0,
            "epochs": self.epochs >= 1,
            "lr": self.lr > 0,
            "gamma": 0 <= self.gamma < 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "clip": self.clip > 0,
        }
        allowed = {
            "total_steps": f"an integer >= num_steps ({self.num_steps})",
            "num_steps": "an integer >= 1",
            "minibatches": f"an integer >= 1 dividing num_steps ({self.num_steps})",
            "epochs": "an integer >= 1",
            "gamma": "in [0, 1)",
            "gae_lambda": "in [0, 1]",
        }
        check_fields(self, "PPO", ok, allowed)


class ActorCritic(eqx.Module):
    """Gaussian policy N(mean(o), exp(log_std)) and value v(o), both on normalised observations."""

    actor: MLP
    critic: MLP
    log_std: jax.Array

    def __init__(self, obs_dim: int, action_dim: int, hidden, *, key):
        ka, kc = jax.random.split(key)
        self.actor = MLP(obs_dim, action_dim, hidden, "tanh", key=ka)
        self.critic = MLP(obs_dim, 1, hidden, "tanh", key=kc)
        self.log_std = jnp.zeros(action_dim)

    def log_prob(self, obs, action):
        mean = self.actor(obs)
        z = (action - mean) / jnp.exp(self.log_std)
        return jnp.sum(-0.5 * z**2 - self.log_std - 0.5 * math.log(2 * math.pi))

    def value(self, obs):
        return self.critic(obs)[0]


class Normaliser(NamedTuple):
    """Running mean and variance of observations (frozen into the policy after training)."""

    mean: np.ndarray
    var: np.ndarray
    count: float

    def update(self, x: np.ndarray) -> Normaliser:
        n = self.count + 1
        delta = x - self.mean
        mean = self.mean + delta / n
        var = self.var + (delta * (x - mean) - self.var) / n
        return Normaliser(mean, var, n)

    def __call__(self, x: np.ndarray, clip: float) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip).astype(np.float32)


class PPOPolicy(eqx.Module):
    """The trained deterministic policy on raw observations: clip(mean(normalise(obs))) in the action box."""

    net: ActorCritic
    obs_mean: jax.Array
    obs_std: jax.Array
    clip_obs: float = eqx.field(static=True)
    low: jax.Array
    high: jax.Array

    def __call__(self, obs):
        o = jnp.clip((obs - self.obs_mean) / self.obs_std, -self.clip_obs, self.clip_obs)
        return jnp.clip(self.net.actor(o), self.low, self.high)


def _update_fn(cfg: PPOConfig):
    opt = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm), optax.inject_hyperparams(optax.adam)(learning_rate=cfg.lr, eps=1e-5)
    )
    mb = cfg.num_steps // cfg.minibatches

    def loss_fn(net, b):
        logp = jax.vmap(net.log_prob)(b["obs"], b["action"])
        ratio = jnp.exp(logp - b["logp"])
        adv = (b["adv"] - b["adv"].mean()) / (b["adv"].std() + 1e-8)
        pg = jnp.mean(jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip)))
        v = jax.vmap(net.value)(b["obs"])
        v_clipped = b["value"] + jnp.clip(v - b["value"], -cfg.clip, cfg.clip)
        v_loss = 0.5 * jnp.mean(jnp.maximum((v - b["ret"]) ** 2, (v_clipped - b["ret"]) ** 2))
        entropy = jnp.sum(net.log_std + 0.5 * math.log(2 * math.pi * math.e))
        return pg - cfg.ent_coef * entropy + cfg.vf_coef * v_loss, (pg, v_loss)

    @eqx.filter_jit
    def update(net, opt_state, roll, last_value, lr, key):
        # GAE: `term` = termination (no bootstrap), `end` = any episode end (the advantage does not run on)
        next_values = jnp.append(roll["value"][1:], last_value)
        # at an episode end the next value is that of the (terminal or truncated) successor, stored in `next_value`
        next_values = jnp.where(roll["end"] > 0, roll["next_value"], next_values)

        def gae_step(adv_next, x):
            r, v, v_next, term, end = x
            delta = r + cfg.gamma * v_next * (1.0 - term) - v
            adv = delta + cfg.gamma * cfg.gae_lambda * (1.0 - end) * adv_next
            return adv, adv

        _, adv = jax.lax.scan(
            gae_step, 0.0, (roll["reward"], roll["value"], next_values, roll["term"], roll["end"]), reverse=True
        )
        batch = {**roll, "adv": adv, "ret": adv + roll["value"]}

        def epoch(carry, k):
            def minibatch(carry, idx):
                net, st = carry
                b = jax.tree.map(lambda x: x[idx], batch)
                (loss, aux), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(net, b)
                updates, st = opt.update(grads, st, eqx.filter(net, eqx.is_array))
                return (eqx.apply_updates(net, updates), st), jnp.stack([loss, *aux])

            perm = jax.random.permutation(k, cfg.num_steps).reshape(cfg.minibatches, mb)
            return jax.lax.scan(minibatch, carry, perm)

        opt_state = _set_lr(opt_state, lr)
        (net, opt_state), losses = jax.lax.scan(epoch, (net, opt_state), jax.random.split(key, cfg.epochs))
        return net, opt_state, jnp.mean(losses.reshape(-1, 3), axis=0)

    return opt, update


def _set_lr(opt_state, lr):
    inner = opt_state[1]
    inner.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return opt_state


@eqx.filter_jit
def _score(net, obs, action, succ):
    """(log-probs of `action`, values of `obs`, values of `succ`) under `net`, batched."""
    return jax.vmap(net.log_prob)(obs, action), jax.vmap(net.value)(obs), jax.vmap(net.value)(succ)


class _Rollouts:
    """The real env's host-side state across rollouts (the current observation, the running normalisers, the
    episode's returns, the counts) and the rollouts themselves."""

    def __init__(self, env: gymnasium.Env, space: gymnasium.spaces.Box, cfg: PPOConfig, seed: int, obs_dim: int):
        self.env, self.space, self.cfg, self.seed = env, space, cfg, seed
        self.rng = np.random.default_rng(seed)
        self.norm = Normaliser(np.zeros(obs_dim), np.ones(obs_dim), 1e-4)
        self.ret_norm, self.disc_return = Normaliser(np.zeros(()), np.ones(()), 1e-4), 0.0
        self.raw, _ = env.reset(seed=seed)
        self.norm = self.norm.update(self.raw)
        self.counts: dict[str, Any] = {"steps": 0, "episodes": 0, "violations": 0}
        self.ep_return, self.episode = 0.0, 0

    def collect(self, net: ActorCritic) -> tuple[dict[str, np.ndarray], list[float]]:
        """`cfg.num_steps` real steps of `net`'s Gaussian policy: the (num_steps, .) arrays obs, action, scaled
        reward, term, end and succ (the normalised successor at an episode end), and the finished episodes' returns.

        Acting is a numpy forward pass of the small actor: no device dispatch per real step."""
        cfg, obs_dim, act_dim = self.cfg, self.norm.mean.shape[0], net.log_std.shape[0]
        weights = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in net.actor.layers]
        std = np.exp(np.asarray(net.log_std))
        names = ("obs", "action", "reward", "term", "end", "succ")
        roll = {
            n: np.zeros((cfg.num_steps, obs_dim if n in ("obs", "succ") else act_dim if n == "action" else 1), np.float32)
            for n in names
        }
        finished = []
        for t in range(cfg.num_steps):
            o = self.norm(self.raw, cfg.clip_obs)
            x = o
            for w, b in weights[:-1]:
                x = np.tanh(w @ x + b)
            a = (weights[-1][0] @ x + weights[-1][1] + std * self.rng.standard_normal(act_dim)).astype(np.float32)
            self.raw, r, term, trunc, info = self.env.step(np.clip(a, self.space.low, self.space.high))
            roll["obs"][t], roll["action"][t], roll["reward"][t] = o, a, self._record(r, info)
            roll["term"][t], roll["end"][t] = float(term), float(term or trunc)
            if term or trunc:
                roll["succ"][t] = self.norm(self.raw, cfg.clip_obs)  # bootstrapped through a truncation, not a termination
                finished.append(self.ep_return)
                self._next_episode()
        return roll, finished

    def _record(self, r, info) -> float:
        """Count a real step (and its violation), update the returns and the normalisers; the scaled reward."""
        cfg = self.cfg
        self.counts["steps"] += 1
        self.counts["violations"] += int(bool(info.get("unsafe", False)))
        self.ep_return += float(r)
        self.disc_return = self.disc_return * cfg.gamma + float(r)
        self.ret_norm = self.ret_norm.update(np.asarray(self.disc_return))
        scaled = float(np.clip(np.asarray(r) / math.sqrt(float(self.ret_norm.var) + 1e-8), -cfg.clip_reward, cfg.clip_reward))
        self.norm = self.norm.update(self.raw)
        return scaled

    def _next_episode(self) -> None:
        """Count the finished episode and reset the env (seeded by the episode's index)."""
        self.counts["episodes"] += 1
        self.episode += 1
        self.ep_return, self.disc_return = 0.0, 0.0
        self.raw, _ = self.env.reset(seed=self.seed + self.episode)
        self.norm = self.norm.update(self.raw)


def _device_batch(net: ActorCritic, roll: dict[str, np.ndarray], last_obs: np.ndarray) -> tuple[dict, jax.Array]:
    """The update's batch of a host rollout (with its log-probs and values under `net`) and the value of `last_obs`,
    the normalised observation after it."""
    obs_dim, act_dim = roll["obs"].shape[1], roll["action"].shape[1]
    logp, values, succ_values = _score(net, jnp.asarray(roll["obs"]), jnp.asarray(roll["action"]), jnp.asarray(roll["succ"]))
    last = _score(net, jnp.asarray(last_obs)[None], jnp.zeros((1, act_dim)), jnp.zeros((1, obs_dim)))[1][0]
    batch = {
        "obs": jnp.asarray(roll["obs"]),
        "action": jnp.asarray(roll["action"]),
        "logp": logp,
        "value": values,
        "next_value": succ_values,
        "reward": jnp.asarray(roll["reward"][:, 0]),
        "term": jnp.asarray(roll["term"][:, 0]),
        "end": jnp.asarray(roll["end"][:, 0]),
    }
    return batch, last


def _check_finite(_, m) -> None:
    """`run_chunks`' check: the update's losses are finite."""
    if not np.all(np.isfinite(m["losses"])):
        raise BarraxError(f"PPO diverged at real step {m['steps']}: losses {m['losses']}")


def _frozen_policy(net: ActorCritic, norm: Normaliser, cfg: PPOConfig, space: gymnasium.spaces.Box) -> PPOPolicy:
    """The deterministic policy of `net` with the observation normaliser frozen at its final statistics."""
    return PPOPolicy(
        net,
        jnp.asarray(norm.mean, jnp.float32),
        jnp.asarray(np.sqrt(norm.var + 1e-8), jnp.float32),
        float(cfg.clip_obs),
        jnp.asarray(space.low, jnp.float32),
        jnp.asarray(space.high, jnp.float32),
    )


def train(
    make_env: Callable[[], gymnasium.Env],
    cfg: PPOConfig,
    seed: int = 0,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[PPOPolicy, dict]:
    """Train PPO for `cfg.total_steps` real steps; returns the deterministic policy and the counts and curve.

    Counts: `steps`, `episodes`, `violations`, `wall_s`, `curve` (env step, mean return of the episodes finished
    in each rollout, on the env's own reward).
    """
    cfg.validate()
    env = make_env()
    space = env.action_space
    if not isinstance(space, gymnasium.spaces.Box):
        raise BarraxError(f"PPO here needs a Box action space; the env has {space}")
    assert env.observation_space.shape is not None  # a flat observation vector (np.prod(None) is None)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(space.shape))
    key = jax.random.key(seed)
    key, k = jax.random.split(key)
    net = ActorCritic(obs_dim, act_dim, cfg.hidden, key=k)
    opt, update = _update_fn(cfg)
    opt_state = opt.init(eqx.filter(net, eqx.is_array))
    host = _Rollouts(env, space, cfg, seed, obs_dim)
    curve, updates = [], cfg.total_steps // cfg.num_steps
    start = time.perf_counter()

    def rollout_and_update(learner, u):
        """Rollout `u` on the real system (its host-side state is `host`'s), then one jitted update."""
        net, opt_state, key = learner
        lr = cfg.lr * (1.0 - u / updates) if cfg.anneal_lr else cfg.lr
        roll, finished = host.collect(net)
        batch, last = _device_batch(net, roll, host.norm(host.raw, cfg.clip_obs))
        key, k = jax.random.split(key)
        net, opt_state, losses = update(net, opt_state, batch, last, jnp.asarray(lr, jnp.float32), k)
        return (net, opt_state, key), {"losses": losses, "steps": host.counts["steps"], "finished": np.asarray(finished)}

    def add_to_curve(_, __, m):
        if m["finished"].size:
            curve.append({"steps": int(m["steps"]), "return": float(np.mean(m["finished"]))})

    (net, opt_state, key), _ = run_chunks(
        rollout_and_update, (net, opt_state, key), updates, check=_check_finite, on_chunk=add_to_curve, progress=progress
    )
    counts = host.counts
    counts["wall_s"] = time.perf_counter() - start
    counts["curve"] = curve
    return _frozen_policy(net, host.norm, cfg, space), counts
