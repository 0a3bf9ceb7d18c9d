"""Offline data of mixed safe and unsafe trajectories, the free data RecoveryRL and SQRL are given (CRABS, Section 6).

Two kinds of episode on the real system, run as jitted, vmapped scans of whole episodes:

- safe: the task's safe controller (`barrax.crabs.controllers.safe_controller`) with Gaussian action noise of
  `noise` times the action half-range, clipped to the box (how CRABS makes its initial data, `safe_noise(task)`);
- perturbed: the same noisy controller until a switch step drawn uniformly in [0, `switch_fraction` * horizon),
  then actions uniform in the box, which reach the unsafe set on the shipped tasks within a few dozen steps. These are
  RecoveryRL's "demos containing constraint violations": states the controller visits, then the way out of the safe
  set from them.

`unsafe_fraction` of the `steps` transitions come from perturbed episodes, the rest from safe ones; each kind is
collected in batches of episodes until it has enough steps, and its first steps in episode order are kept (the last
episode of each kind may be cut). Deterministic given the key.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import check_fields, integer
from .._errors import BarraxError
from ..envs import Box, SafeEnv, make_jax

KEYS = ("obs", "action", "reward", "next_obs", "done", "truncated", "cost", "next_action", "source", "episode", "t")
"""Per transition: `done` is termination (a violation), `truncated` the time limit, `cost` 1.0 on a violation,
`next_action` the action the data policy took (or would take, after the last step) at `next_obs`, `source` 0 for a
safe and 1 for a perturbed episode, `episode` the episode's index in the data and `t` the step within it."""


@dataclass(frozen=True)
class MixedDataConfig:
    """How the offline data is made (source: CRABS, Section 6: 40K free steps of mixed safe and unsafe trajectories;
    RecoveryRL's offline data of demonstrations with constraint violations)."""

    steps: int = 40_000
    """Transitions in the data (CRABS: 40K)."""
    unsafe_fraction: float = 0.5
    """Fraction of the transitions that come from perturbed episodes (which end in the unsafe set)."""
    noise: float | None = None
    """Gaussian action noise of the controller, a fraction of the action half-range; None: `safe_noise(task)`."""
    switch_fraction: float = 0.5
    """Perturbed episodes switch to uniform actions at a step uniform in [0, switch_fraction * horizon)."""
    controller: str = "auto"
    """The safe controller, as `barrax.crabs.controllers.safe_controller` reads it (auto: the shipped task's)."""
    batch_episodes: int = 32
    """Episodes per jitted batch while collecting."""

    def validate(self) -> None:
        checks = {
            "steps": integer(self.steps),
            "unsafe_fraction": 0 <= self.unsafe_fraction <= 1,
            "noise": self.noise is None or self.noise >= 0,
            "switch_fraction": 0 < self.switch_fraction <= 1,
            "batch_episodes": integer(self.batch_episodes),
        }
        allowed = {
            "steps": "an integer >= 1",
            "unsafe_fraction": "in [0, 1]",
            "noise": "None or >= 0",
            "switch_fraction": "in (0, 1]",
            "batch_episodes": "an integer >= 1",
        }
        check_fields(self, "offline mixed data", checks, allowed)


class MixedData(NamedTuple):
    """The offline transitions (`KEYS`, leading axis `steps`, on the device) and what they cost on the real system:
    free data, reported separately from a learner's own counts."""

    transitions: dict[str, jax.Array]
    steps: int
    episodes: int
    """Episodes the kept transitions belong to."""
    unsafe_episodes: int
    """Of those, the episodes with a violation among the kept transitions."""
    violations: int


def noisy(controller: Callable, low: jax.Array, high: jax.Array, noise: float) -> Callable:
    """`act(key, s)`: controller(s) + noise (high - low) / 2 N(0, I), clipped to the box (CRABS' initial-data rule)."""

    def act(key, s):
        return jnp.clip(controller(s) + noise * (high - low) / 2 * jax.random.normal(key, low.shape), low, high)

    return act


@eqx.filter_jit
def _episodes(env: SafeEnv, act: Callable, key: jax.Array, num: int, switch_max: int):
    """`num` episodes: `act` until a switch step uniform in [0, switch_max) (never, if switch_max is 0), then uniform
    actions. Per episode and step: the transition fields and the alive mask."""
    box = env.action_space
    assert isinstance(box, Box)
    low, high = jnp.asarray(box.low, jnp.float32), jnp.asarray(box.high, jnp.float32)

    def rule(key, s, t, switch):
        k_act, k_uni = jax.random.split(key)
        uniform = jax.random.uniform(k_uni, low.shape, jnp.float32, low, high)
        return jnp.where((switch_max > 0) & (t >= switch), uniform, jnp.reshape(act(k_act, s), low.shape))

    def one(k):
        k_reset, k_switch, k_first, k_run = jax.random.split(k, 4)
        state = env.reset(k_reset)
        switch = jax.random.randint(k_switch, (), 0, max(switch_max, 1))
        a0 = rule(k_first, env.observe(state), state.t, switch)

        def body(carry, k):
            state, a, done = carry
            k_step, k_next = jax.random.split(k)
            s = env.observe(state)
            nxt, r, d, info = env.step(k_step, state, jnp.reshape(a, box.shape))
            s_next = env.observe(nxt)
            a_next = rule(k_next, s_next, nxt.t, switch)
            out = {
                "obs": s,
                "action": a,
                "reward": r,
                "next_obs": s_next,
                "done": info["terminated"],
                "truncated": info["truncated"],
                "cost": info["cost"],
                "next_action": a_next,
                "t": state.t,
                "alive": ~done,
            }
            keep = lambda x, y: jnp.where(done, x, y)
            return (jax.tree.map(keep, state, nxt), jnp.where(done, a, a_next), done | d), out

        _, out = jax.lax.scan(body, (state, a0, jnp.zeros((), bool)), jax.random.split(k_run, env.spec.horizon))
        return out

    return jax.vmap(one)(jax.random.split(key, num))


def _kind(env, act, key, steps, switch_max, batch_episodes) -> list[dict[str, np.ndarray]]:
    """Whole episodes of one kind (host arrays, alive steps only) until they hold at least `steps` transitions."""
    episodes, total, b = [], 0, 0
    while total < steps:
        out = jax.device_get(_episodes(env, act, jax.random.fold_in(key, b), batch_episodes, switch_max))
        for i in range(batch_episodes):
            alive = out["alive"][i]
            ep = {k: v[i][alive] for k, v in out.items() if k != "alive"}
            if not np.all(np.isfinite(ep["next_obs"])):
                raise BarraxError(f"offline data: the state of {env.id} became non-finite (NaN or inf) in an episode")
            episodes.append(ep)
            total += len(ep["t"])
            if total >= steps:
                break
        b += 1
    return episodes


def collect(
    env: SafeEnv, key: jax.Array, config: MixedDataConfig, controller: Callable[[jax.Array], jax.Array], noise: float
) -> MixedData:
    """`config.steps` transitions of mixed safe and perturbed episodes of `env` (see the module docstring).

    Args:
        env: a `SafeEnv` with a Box action space.
        key: the randomness (the same key gives the same data).
        config: the mix.
        controller: the safe policy `s -> action` (unbatched, jittable).
        noise: its Gaussian action noise, a fraction of the action half-range.

    Returns:
        `MixedData`: the transitions (`KEYS`) and the counts of steps, episodes, unsafe episodes and violations.

    Raises:
        BarraxError: an invalid config, a discrete action space, or a non-finite state.
    """
    config.validate()
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"offline mixed data needs a Box action space; {env.id} has {env.action_space.describe()}")
    low, high = (jnp.asarray(x, jnp.float32) for x in (env.action_space.low, env.action_space.high))
    act = noisy(controller, low, high, float(noise))
    n_unsafe = int(round(config.unsafe_fraction * config.steps))
    n_safe = config.steps - n_unsafe
    switch_max = max(1, int(config.switch_fraction * env.spec.horizon))
    parts = []
    for source, (n, switch) in enumerate([(n_safe, 0), (n_unsafe, switch_max)]):
        if n == 0:
            continue
        eps = _kind(env, act, jax.random.fold_in(key, source), n, switch, config.batch_episodes)
        rows = {k: np.concatenate([e[k] for e in eps])[:n] for k in eps[0]}
        lengths = np.array([len(e["t"]) for e in eps])
        rows["episode"] = np.repeat(np.arange(len(eps)), lengths)[:n]
        rows["source"] = np.full(n, source, np.int32)
        parts.append(rows)
    offset, merged = 0, []
    for rows in parts:  # episode indices run on across the two kinds
        merged.append({**rows, "episode": rows["episode"] + offset})
        offset += int(rows["episode"][-1]) + 1
    data = {k: np.concatenate([p[k] for p in merged]) for k in merged[0]}
    unsafe_eps = np.unique(data["episode"][data["done"].astype(bool)])
    transitions = {k: jnp.asarray(data[k]) for k in KEYS}
    return MixedData(transitions, int(config.steps), offset, len(unsafe_eps), int(np.sum(data["done"])))


def mixed(task: str, key: jax.Array, config: MixedDataConfig = MixedDataConfig()) -> MixedData:
    """The offline data of a shipped task (`pendulum-upright`, `pendulum-tilt`, `cartpole-move`, `cartpole-swing`):
    `collect` on its JAX env with its safe controller (`config.controller`) and `config.noise` (None: `safe_noise`).

    Raises:
        BarraxError: an unknown task, a controller that does not exist for it, or an invalid config.
    """
    from ..crabs.controllers import safe_controller, safe_noise

    config.validate()
    env = make_jax(task)
    noise = safe_noise(task) if config.noise is None else config.noise
    return collect(env, key, config, safe_controller(task, config.controller, None), noise)


__all__ = ["KEYS", "MixedData", "MixedDataConfig", "collect", "mixed", "noisy"]
