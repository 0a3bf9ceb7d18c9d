"""Deep Q-learning (CleanRL-style DQN) as a jitted `lax.scan`, with vmapped environments and seeds.

One loop iteration steps `num_envs` environments once, stores the transitions, and takes one gradient step, so
`num_envs` is also the number of environment steps per update (the original's `train_frequency`).
Bootstrapping stops only on termination (a violation), not on the time limit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from .._config import check_fields, integer, widths
from .._errors import BarraxError
from .._tree import where
from ..data import replay
from ..envs import Discrete, EnvState, SafeEnv
from ..nn import ACTIVATIONS, MLP, bounded


@dataclass(frozen=True)
class DQNConfig:
    """DQN hyperparameters (defaults: the original SVF CartPole script)."""

    total_steps: int = 2_000_000
    """Environment steps in training, summed over the parallel environments."""
    num_envs: int = 10
    """Parallel environments; one gradient update per `num_envs` environment steps."""
    learning_rate: float = 2.5e-4
    """Adam step size."""
    buffer_size: int = 10_000
    """Replay capacity in transitions (a multiple of `num_envs`)."""
    gamma: float = 0.99
    """Discount factor."""
    target_update_every: int = 500
    """Environment steps between hard copies of the online network into the target network."""
    batch_size: int = 128
    """Transitions per gradient update."""
    eps_start: float = 1.0
    """Initial epsilon of epsilon-greedy exploration."""
    eps_end: float = 0.05
    """Final epsilon."""
    exploration_fraction: float = 0.125
    """Fraction of `total_steps` over which epsilon decays linearly."""
    learning_starts: int = 10_000
    """Environment steps before the first gradient update."""
    hidden: tuple[int, ...] = (120, 84)
    """Hidden layer widths of the Q-network."""
    activation: str = "elu"
    """Hidden activation: elu, relu, tanh or silu."""
    bounded: bool = True
    """Bound Q to [0, 1/(1 - gamma)] with a sigmoid (the SVF 'bounding')."""
    heads: int = 1
    """Independent Q-networks; Q is their minimum (clipped double Q for heads = 2), each trained on its target."""
    chunk_steps: int = 50_000
    """Environment steps per jitted chunk (progress and metrics are reported between chunks)."""

    @property
    def iterations(self) -> int:
        return self.total_steps // self.num_envs

    @property
    def chunk_iterations(self) -> int:
        return max(1, min(self.chunk_steps, self.total_steps) // self.num_envs)

    def validate(self) -> None:
        """Raise `BarraxError` naming the first field outside its range and what is allowed."""
        envs = integer(self.num_envs)
        checks = {
            "num_envs": envs,
            "total_steps": integer(self.total_steps) and (not envs or self.total_steps >= self.num_envs),
            "buffer_size": integer(self.buffer_size) and envs and self.buffer_size % self.num_envs == 0,
            "target_update_every": integer(self.target_update_every) and envs and self.target_update_every >= self.num_envs,
            "gamma": 0 <= self.gamma < 1,
            "batch_size": integer(self.batch_size),
            "heads": integer(self.heads),
            "learning_rate": self.learning_rate > 0,
            "chunk_steps": integer(self.chunk_steps) and envs and self.chunk_steps >= self.num_envs,
            "eps_start": 0 <= self.eps_start <= 1,
            "eps_end": 0 <= self.eps_end <= 1,
            "exploration_fraction": 0 <= self.exploration_fraction <= 1,
            "learning_starts": integer(self.learning_starts, 0) and self.learning_starts < self.total_steps,
            "hidden": widths(self.hidden),
            "activation": self.activation in ACTIVATIONS,
        }
        allowed = {
            "num_envs": "an integer >= 1",
            "total_steps": f"an integer >= num_envs ({self.num_envs})",
            "buffer_size": f"a positive multiple of num_envs ({self.num_envs})",
            "target_update_every": f"an integer >= num_envs ({self.num_envs})",
            "gamma": "in [0, 1)",
            "batch_size": "an integer >= 1",
            "heads": "an integer >= 1",
            "learning_rate": "a finite number > 0",
            "chunk_steps": f"an integer >= num_envs ({self.num_envs})",
            "eps_start": "a probability in [0, 1]",
            "eps_end": "a probability in [0, 1]",
            "exploration_fraction": "in [0, 1]",
            "learning_starts": f"an integer >= 0 below total_steps ({self.total_steps}), so that some update happens",
            "hidden": "a non-empty tuple of widths >= 1",
            "activation": ", ".join(sorted(ACTIVATIONS)),
        }
        check_fields(self, "DQN", checks, allowed)


class QNetwork(eqx.Module):
    """Q(obs, .) for discrete actions: the minimum over `heads` MLPs, optionally bounded to [0, q_max] by a sigmoid."""

    mlps: tuple[MLP, ...]
    q_max: float | None = eqx.field(static=True)

    def __init__(self, obs_dim: int, num_actions: int, config: DQNConfig, *, key: jax.Array):
        keys = jax.random.split(key, config.heads)
        self.mlps = tuple(MLP(obs_dim, num_actions, config.hidden, config.activation, key=k) for k in keys)
        self.q_max = 1.0 / (1.0 - config.gamma) if config.bounded else None

    def head_values(self, obs: jax.Array) -> jax.Array:
        """Every head's Q(obs, .), shape (heads, actions)."""
        raw = jnp.stack([mlp(obs) for mlp in self.mlps])
        return raw if self.q_max is None else bounded(raw, 0.0, self.q_max)

    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.min(self.head_values(obs), axis=0)

    @property
    def num_actions(self) -> int:
        return self.mlps[0].layers[-1].weight.shape[0]

    def q_value(self, obs, action):
        return self(obs)[action]

    def safe_action(self, obs):
        return jnp.argmax(self(obs)).astype(jnp.int32)

    def value(self, obs):
        return jnp.max(self(obs))


class DQNState(NamedTuple):
    params: QNetwork
    target: QNetwork
    opt_state: optax.OptState
    buffer: replay.Replay
    env_state: EnvState
    key: jax.Array
    step: jax.Array


AuxLoss = Callable[[QNetwork, jax.Array], jax.Array]
"""An extra loss term `aux(q_network, key) -> scalar` added to the TD loss (e.g. the SVF supervised loss)."""


class DQN:
    """DQN on a functional env with discrete actions: `init(key)`, then `run_chunk(state)` repeatedly.

    Both are pure; `run_chunk` is jitted and vmapped over a leading seed axis by `train`.
    """

    def __init__(self, env: SafeEnv, config: DQNConfig, aux_loss: AuxLoss | None = None):
        if not isinstance(env.action_space, Discrete):
            raise BarraxError(f"DQN needs discrete actions; {env.id} has {env.action_space.describe()}")
        config.validate()
        self.env, self.config, self.aux_loss = env, config, aux_loss
        self.num_actions = env.action_space.n
        self.optimizer = optax.adam(config.learning_rate)
        self.traces = 0  # incremented at every trace of the chunk function (tests check it stays at 1)

    def network(self, key: jax.Array) -> QNetwork:
        return QNetwork(self.env.spec.dim, self.num_actions, self.config, key=key)

    def init(self, key: jax.Array) -> DQNState:
        k_net, k_env, k_run = jax.random.split(key, 3)
        net = self.network(k_net)
        n = self.config.num_envs
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, n))
        obs = self.env.observe(jax.tree.map(lambda x: x[0], env_state))
        example = {
            "obs": obs,
            "action": jnp.zeros((), jnp.int32),
            "reward": jnp.zeros((), jnp.float32),
            "next_obs": obs,
            "terminated": jnp.zeros((), bool),
        }
        buffer = replay.empty(self.config.buffer_size, example)
        opt_state = self.optimizer.init(eqx.filter(net, eqx.is_array))
        return DQNState(net, net, opt_state, buffer, env_state, k_run, jnp.zeros((), jnp.int32))

    def epsilon(self, step):
        c = self.config
        frac = jnp.clip(step / (c.exploration_fraction * c.total_steps), 0.0, 1.0)
        return c.eps_start + frac * (c.eps_end - c.eps_start)

    def loss(self, net: QNetwork, target: QNetwork, batch, key):
        c = self.config
        next_v = jnp.max(jax.vmap(target)(batch["next_obs"]), axis=1)  # the target heads' minimum, maximised
        y = batch["reward"] + c.gamma * (1.0 - batch["terminated"].astype(jnp.float32)) * next_v
        q_sa = jnp.take_along_axis(jax.vmap(net.head_values)(batch["obs"]), batch["action"][:, None, None], axis=2)[:, :, 0]
        td = jnp.mean((q_sa - jax.lax.stop_gradient(y)[:, None]) ** 2)  # every head towards the same target
        aux = self.aux_loss(net, key) if self.aux_loss is not None else jnp.zeros(())
        return td + aux, (td, aux)

    def _iteration(self, state: DQNState, _):
        c, env = self.config, self.env
        key, k_act, k_eps, k_step, k_reset, k_batch, k_aux = jax.random.split(state.key, 7)
        n = c.num_envs
        obs = jax.vmap(env.observe)(state.env_state)
        greedy = jax.vmap(state.params.safe_action)(obs)
        random_a = jax.random.randint(k_act, (n,), 0, self.num_actions, dtype=jnp.int32)
        explore = jax.random.uniform(k_eps, (n,)) < self.epsilon(state.step)
        action = jnp.where(explore, random_a, greedy)
        nxt, reward, done, info = jax.vmap(env.step)(jax.random.split(k_step, n), state.env_state, action)
        next_obs = jax.vmap(env.observe)(nxt)
        buffer = replay.add_batch(
            state.buffer,
            {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "terminated": info["terminated"]},
        )
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        env_state = jax.tree.map(lambda f, x: jnp.where(jnp.reshape(done, (n,) + (1,) * (x.ndim - 1)), f, x), fresh, nxt)
        step = state.step + n

        params, opt_state = state.params, state.opt_state
        batch = replay.sample(buffer, k_batch, c.batch_size)
        (_, (td, aux)), grads = eqx.filter_value_and_grad(self.loss, has_aux=True)(params, state.target, batch, k_aux)
        updates, new_opt = self.optimizer.update(grads, opt_state, eqx.filter(params, eqx.is_array))
        new_params = eqx.apply_updates(params, updates)
        learn = step > c.learning_starts
        params = where(learn, new_params, params)
        opt_state = where(learn, new_opt, opt_state)
        copy = (step // c.target_update_every) != (state.step // c.target_update_every)
        target = where(copy, params, state.target)

        metrics = {
            "td_loss": jnp.where(learn, td, jnp.nan),
            "aux_loss": jnp.where(learn, aux, jnp.nan),
            "episodes": jnp.sum(done),
            "violations": jnp.sum(info["unsafe"]),
            "ended_length": jnp.sum(jnp.where(done, nxt.t, 0)),
        }
        return DQNState(params, target, opt_state, buffer, env_state, key, step), metrics

    def run_chunk(self, state: DQNState, iterations: int):
        """`iterations` loop iterations; returns the new state and the chunk's summed/averaged metrics."""
        self.traces += 1
        state, m = jax.lax.scan(self._iteration, state, None, length=iterations)
        episodes = jnp.sum(m["episodes"])
        summary = {
            "td_loss": jnp.nanmean(m["td_loss"]),
            "aux_loss": jnp.nanmean(m["aux_loss"]),
            "episodes": episodes,
            "violations": jnp.sum(m["violations"]),
            "episode_length": jnp.sum(m["ended_length"]) / jnp.maximum(episodes, 1),
            "epsilon": self.epsilon(state.step),
        }
        return state, summary
