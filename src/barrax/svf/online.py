"""Safe value functions online: DQN on the zero-one safety reward with bounding and supervision (Section V-B)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import tuning
from .._config import check_fields, integer, merged
from .._errors import BarraxError, unknown
from ..checkpoints import Checkpointing
from ..envs import Box, Discrete, SafeEnv, SafetySpec, env_ids, make_jax
from ..envs.discretised import discretised
from ..evaluate import rollout, summarize
from ..loop import run_chunks
from ..policies import BangBang, Deterministic, Uniform
from ..rl import DQN, DQNConfig, QNetwork
from ..verify import coverage, validity
from .certificate import ValueCertificate, default_threshold
from .reward import zero_one


@dataclass(frozen=True)
class SvfConfig:
    """Online safe value function training and evaluation."""

    env: str = tuning.svf_online.DEFAULT_ENV
    """The system: JAX dynamics with discrete actions, or a `Box` of actions seen through `box_actions`."""
    box_actions: int = 5
    """On a system with a `Box` of actions: the DQN chooses among this many evenly spaced values per action dimension,
    bounds included (`barrax.envs.discretised`); the run's policy and filter then take these action indices."""
    starts: str = "auto"
    """Training initial states: default (the system's), diverse (`<env>-diverse`, e.g. CartPole's x0 ~ U(-2, 2), the
    paper's) or auto (diverse where `<env>-diverse` exists, else default)."""
    supervised: bool = True
    """Add the supervised loss that pushes V to 0 on unsafe states drawn from the state box."""
    supervised_coef: float = 1.0
    """Weight of the supervised loss."""
    supervised_samples: int = 128
    """Box states drawn per update for the supervised loss (the unsafe ones are kept: rejection sampling)."""
    threshold_fraction: float = 0.5
    """R = threshold_fraction / (1 - gamma)."""
    dqn: DQNConfig = field(default_factory=DQNConfig)
    """The DQN learner; `dqn.bounded` is the SVF bounding."""
    eval_episodes: int = 200
    """Evaluation episodes per nominal policy and seed, from the diverse initial states."""
    coverage_samples: int = 10_000
    """Box samples for the coverage estimate."""
    validity_alpha: float = 0.9
    """alpha of the reported validity(alpha): h(s') >= (1 - alpha) h(s)."""
    sweep_fractions: tuple[float, ...] = (0.5, 0.7, 0.8, 0.9, 0.95, 0.98)
    """Thresholds R = fraction / (1 - gamma) of the evaluation's threshold sweep (random nominal policy)."""

    @property
    def train_env_id(self) -> str:
        diverse = self.starts == "diverse" or (self.starts == "auto" and f"{self.env}-diverse" in env_ids())
        return f"{self.env}-diverse" if diverse else self.env

    @property
    def eval_env_id(self) -> str:
        return f"{self.env}-diverse" if f"{self.env}-diverse" in env_ids() else self.env

    def system(self, env_id: str) -> SafeEnv:
        """The JAX system `env_id` as the DQN sees it: discretised by `box_actions` if its actions are a `Box`."""
        env = make_jax(env_id)
        return discretised(env, self.box_actions) if isinstance(env.action_space, Box) else env

    @property
    def threshold(self) -> float:
        return default_threshold(self.dqn.gamma, self.threshold_fraction)

    def validate(self) -> None:
        env = make_jax(self.env)
        if not isinstance(env.action_space, Discrete | Box):
            raise BarraxError(f"svf online (DQN) needs Discrete or Box actions; {self.env} has {env.action_space!r}")
        self.system(self.env)  # a bad box_actions is refused here
        if self.starts not in STARTS:
            raise unknown("starts", self.starts, STARTS)
        if self.starts == "diverse" and self.train_env_id not in env_ids():
            raise BarraxError(f"{self.env} has no diverse variant; use --starts default")
        checks = {
            "threshold_fraction": 0 < self.threshold_fraction < 1,
            "supervised_coef": self.supervised_coef >= 0,
            "supervised_samples": integer(self.supervised_samples),
            "eval_episodes": integer(self.eval_episodes),
            "coverage_samples": integer(self.coverage_samples),
            "validity_alpha": 0 < self.validity_alpha <= 1,
            "sweep_fractions": all(0 < f < 1 for f in self.sweep_fractions),
        }
        allowed = {
            "threshold_fraction": "in (0, 1)",
            "supervised_coef": "a finite number >= 0",
            "supervised_samples": "an integer >= 1",
            "eval_episodes": "an integer >= 1",
            "coverage_samples": "an integer >= 1",
            "validity_alpha": "in (0, 1]",
            "sweep_fractions": "fractions in (0, 1), like threshold_fraction (R = fraction / (1 - gamma) below max Q)",
        }
        check_fields(self, "svf", checks, allowed)
        self.dqn.validate()


STARTS = ("auto", "default", "diverse")


def threshold_sweep(config: SvfConfig, q: QNetwork, env: SafeEnv, key: jax.Array) -> list[dict]:
    """Filtered random-policy episodes for each R in `config.sweep_fractions` (same episodes' keys for every R)."""
    rows = []
    for fraction in config.sweep_fractions:
        shield = ValueCertificate(q, fraction / (1 - config.dqn.gamma)).filter()
        s = summarize(rollout(env, Uniform(env.action_space), key, config.eval_episodes, shield), env.spec.horizon, env.id)
        rows.append({"fraction": fraction, **{k: s[k] for k in ("length_mean", "full_length_fraction", "passthrough")}})
    return rows


BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {"dqn": {"total_steps": 2_000_000, "heads": 2, "chunk_steps": 100_000}},
    "quick": {"dqn": {"total_steps": 300_000, "heads": 2, "chunk_steps": 50_000}},
}
"""Each preset's changes to `SvfConfig`'s defaults (the original script's DQN hyperparameters): `paper` is its budget
of 2M environment steps, `quick` a few minutes on 2 cores (the demo and the tests). Both use two Q heads, Q = their
minimum (docs/design-decisions.md)."""

PRESETS: dict[str, SvfConfig] = {name: merged(SvfConfig(), changes) for name, changes in BUDGETS.items()}
"""The presets as configs."""


def preset(name: str, **overrides) -> SvfConfig:
    """The `name` budget (`BUDGETS`: `quick` or `paper`) with top-level fields replaced by `overrides`.

    Raises:
        BarraxError: an unknown preset, naming the known ones."""
    if name not in BUDGETS:
        raise unknown("preset", name, BUDGETS)
    return replace(merged(SvfConfig(), BUDGETS[name]), **overrides)


def supervised_loss(spec: SafetySpec, num: int, coef: float) -> Callable[[QNetwork, jax.Array], jax.Array]:
    """coef * mean over unsafe box samples of V(s)^2 (rejection sampling from the state box), for every head."""

    def loss(net: QNetwork, key: jax.Array) -> jax.Array:
        s = spec.sample_box(key, num)
        unsafe = jax.vmap(spec.is_unsafe)(s).astype(jnp.float32)
        per_state = jnp.mean(jnp.max(jax.vmap(net.head_values)(s), axis=2) ** 2, axis=1)
        return coef * jnp.sum(unsafe * per_state) / jnp.maximum(jnp.sum(unsafe), 1.0)

    return loss


@dataclass
class TrainResult:
    """Trained Q-networks stacked over seeds, the per-chunk metrics of every seed, and the wall time."""

    q: QNetwork
    metrics: list[dict]
    seeds: list[int]
    wall_time: float
    steps: int

    def seed_network(self, i: int) -> QNetwork:
        return jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, self.q)


def learner(config: SvfConfig) -> DQN:
    env = config.system(config.train_env_id)
    aux = supervised_loss(env.spec, config.supervised_samples, config.supervised_coef) if config.supervised else None
    return DQN(zero_one(env), config.dqn, aux_loss=aux)


def train(
    config: SvfConfig,
    seeds: Sequence[int],
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> TrainResult:
    """Train one Q-network per seed, all seeds vmapped in one jitted scan; `progress(done, total)` between chunks.

    With `checkpointing`, the whole DQN state (networks, optimiser, replay buffers, environments, keys) is checkpointed
    at its interval and a resumed run continues from the newest checkpoint, ending where the uninterrupted run ends.
    """
    config.validate()
    dqn = learner(config)
    c = config.dqn
    n_chunks = max(1, math.ceil(c.iterations / c.chunk_iterations))
    per_chunk = c.iterations // n_chunks
    keys = jnp.stack([jax.random.key(s) for s in seeds])
    state = jax.vmap(dqn.init)(keys)
    run = eqx.filter_jit(jax.vmap(lambda st: dqn.run_chunk(st, per_chunk)))
    start = time.perf_counter()

    def check(i, m):
        step = (i + 1) * per_chunk * c.num_envs
        if step > c.learning_starts and not np.all(np.isfinite(m["td_loss"])):
            raise BarraxError(f"training diverged on {config.train_env_id} at step {step}: TD loss {m['td_loss']}")

    def timed(done, _, m):
        m["wall_time"] = time.perf_counter() - start  # kept in the row, so a resumed run's restored rows keep theirs

    state, rows = run_chunks(
        lambda st, _: run(st), state, n_chunks, check=check, on_chunk=timed, progress=progress, checkpoints=checkpointing
    )
    jax.block_until_ready(state.params)
    metrics = [
        {"seed": seed, "step": (i + 1) * per_chunk * c.num_envs, "wall_time": float(row["wall_time"])}
        | {k: float(v[j]) for k, v in row.items() if k != "wall_time"}
        for i, row in enumerate(rows)
        for j, seed in enumerate(seeds)
    ]
    return TrainResult(state.params, metrics, list(seeds), time.perf_counter() - start, n_chunks * per_chunk * c.num_envs)


def evaluate(config: SvfConfig, q: QNetwork, key: jax.Array, record: bool = False) -> dict:
    """Metrics of one Q-network on the true dynamics, from the diverse initial states.

    Filtered episodes with a uniformly random and with the bang-bang nominal policy, the greedy policy's rollout
    length, coverage of the state box, and validity(alpha) on the random-filtered state distribution.
    """
    env: SafeEnv = config.system(config.eval_env_id)
    cert = ValueCertificate(q, config.threshold)
    shield = cert.filter()
    k1, k2, k3, k4 = jax.random.split(key, 4)
    n = config.eval_episodes
    horizon = env.spec.horizon
    random_ep = rollout(env, Uniform(env.action_space), k1, n, shield, record_states=True)
    bang_ep = rollout(env, BangBang(high=cast(Discrete, env.action_space).n - 1), k2, n, shield)
    greedy_ep = rollout(env, Deterministic(q.safe_action), k3, n, record_states=True)
    assert random_ep.states is not None and random_ep.alive is not None  # record_states=True fills them
    states = random_ep.states.reshape(-1, env.spec.dim)
    mask = random_ep.alive.reshape(-1)
    out = {
        "filtered_random": summarize(random_ep, horizon, env.id),
        "filtered_bang_bang": summarize(bang_ep, horizon, env.id),
        "greedy": summarize(greedy_ep, horizon, env.id),
        "coverage": float(coverage(cert, env.spec, k4, config.coverage_samples)),
        f"validity_{config.validity_alpha:g}": float(validity(cert, env, states, config.validity_alpha, mask)),
        "validity_0.1": float(validity(cert, env, states, 0.1, mask)),
        "threshold": config.threshold,
        "sweep": threshold_sweep(config, q, env, jax.random.fold_in(key, 7)),
    }
    if record:
        out["_episodes"] = {"filtered_random": random_ep, "greedy": greedy_ep}
    return out
