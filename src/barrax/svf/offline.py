"""Offline safe value functions (SVF Section V-A): CQL or TD3+BC critics on a relabelled dataset of a black-box system.

The dataset (`svf.datasets`, or any source `data.offline.load` opens) is relabelled with the zero-one safety
reward (`data.relabel.zero_one`: reward 0 and termination on the transition that enters the unsafe set), the
critic is bounded to [0, 1/(1 - gamma)], and h(x) = Q(x, pi(x)) - R with R = threshold_fraction / (1 - gamma).
The filter: keep the nominal action a if Q(x, a) >= R, else take the actor's action pi(x).

Any `GymSystem` works: the shipped MuJoCo ones with the datasets `barrax data make` makes, or a user's (an import
path) with a dataset `barrax data collect` made (`source`). Settings tuned for the shipped systems live in
`barrax.tuning.svf_offline`; any other system gets the generic `BUDGETS`. Every evaluation number comes from the
system's gymnasium env (`svf.gym_eval`), never from the data.
"""

from __future__ import annotations

import functools
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import check_fields, merged
from .._errors import BarraxError, unknown
from ..checkpoints import Checkpointing, begin
from ..data import relabel
from ..envs import make_gym_system
from ..filters import MinCritic, ValueThresholdFilter
from ..loop import run_chunks
from ..report import tables
from ..rl import cql, td3bc
from ..runs import Run, RunWriter, eval_seed, read_checkpoint, read_config, record, seed_runs, writer
from ..tuning import svf_offline as tuned
from . import datasets, gym_eval, selection

ALGOS = ("cql", "td3bc")
FALLBACKS = ("actor", "target", "select")


@dataclass(frozen=True)
class OfflineConfig:
    """An offline SVF: which system, dataset and learner, and how the certificate is evaluated."""

    env: str = tuned.DEFAULT_ENV
    """A black-box system (`barrax envs`, or an import path my_pkg.robot:make or path/to/file.py:make); without
    `source`, one with behaviour policies (`barrax data make` datasets: the shipped MuJoCo ones)."""
    dataset: str = "mixed"
    """random, medium, expert or mixed (expert + medium + random), made by `barrax data make`."""
    data_preset: str = "quick"
    """Which made dataset: quick (50k per kind), standard (200k) or paper (1M)."""
    source: str | None = None
    """Instead of a made dataset: any dataset id or path `barrax data info` opens (e.g. one `barrax data collect`
    made, or an official Minari one); `dataset` and `data_preset` are then unused."""
    algo: str = "cql"
    """cql (the paper's) or td3bc (its Table III ablation)."""
    cql: cql.CQLConfig = field(default_factory=cql.CQLConfig)
    """CQL hyperparameters (rl-cbf-2's, bounded critics)."""
    td3bc: td3bc.TD3BCConfig = field(default_factory=td3bc.TD3BCConfig)
    """TD3+BC hyperparameters (CORL's, bounded critics)."""
    members: int = 1
    """Critics trained per seed, vmapped in one program, each from its own key; the filter's Q is the least of them
    (as `filters.MinCritic`), so it admits an action only where every member does."""
    fallback: str = "actor"
    """The actor the filter falls back on: `actor` (the first member's, averaged with its `actor_ema`), `target`
    (TD3+BC only: its Polyak target actor, the policy that its Bellman backup evaluates) or `select`: of every
    member's actor (and, for TD3+BC, target actor), and those of `fallback_learners`, the one lasting longest alone
    over `selection_episodes` real episodes (ties: the higher task return)."""
    fallback_learners: tuple[str, ...] = ()
    """Other learners (of `ALGOS`; `algo` itself is ignored, its actors being candidates anyway) trained beside the
    critic, `members` per seed on the same data and in the same program, whose actors (and TD3+BC's target actors)
    join `select`'s candidates; their critics are not used. Why: a behaviour-regularised actor (TD3+BC's) learns the
    data's gait in thousands of updates, CQL's does not, and the filter can only last as long as its fallback
    (docs/notes/svf-offline.md, "Issue 48", fallback learners)."""
    threshold_fraction: float = 0.5
    """R = threshold_fraction / (1 - gamma); the paper's 1/2. Unused if `threshold_fractions` is given."""
    threshold_fractions: tuple[float, ...] = ()
    """Candidate fractions: if given, R is chosen among them on `selection_episodes` filtered real episodes
    (`choose_threshold`: the smallest fraction with no fall among those that pass some action, else the longest
    lasting); the run records the choice."""
    selection_episodes: int = 10
    """Real episodes per candidate (actor or fraction) in the selection; their reset seeds are never those of the
    evaluation (`runs.eval_seed` streams 2 and 3), and their steps are counted in the run's evaluation."""
    eval_episodes: int = 30
    """Filtered episodes on the real system (each up to the system's horizon)."""
    validity_alpha: float = 0.9
    """validity(alpha): h(x') >= (1 - alpha) h(x) on the filtered state distribution."""
    validity_states: int = 1000
    """Filtered states on which validity is measured."""
    checkpoints: int = 10
    """Critic checkpoints kept over training (Fig. 3), evenly spaced (a chunk of training ends at each)."""

    @property
    def learner(self):
        return self.cql if self.algo == "cql" else self.td3bc

    @property
    def others(self) -> tuple[str, ...]:
        """The `fallback_learners` trained beside the critic: all but `algo`."""
        return tuple(a for a in self.fallback_learners if a != self.algo)

    @property
    def gamma(self) -> float:
        return self.learner.gamma

    @property
    def threshold(self) -> float:
        return self.threshold_fraction / (1.0 - self.gamma)

    def validate(self) -> None:
        make_gym_system(self.env)  # an unknown env, or one with JAX dynamics, names the black-box systems
        if self.source is None and self.env not in datasets.behaviour.SYSTEMS:
            raise BarraxError(
                f"{unknown('env', self.env, datasets.behaviour.SYSTEMS)} (the systems with `barrax data make` datasets); "
                f"for another black-box system pass --source DATASET, e.g. one `barrax data collect {self.env}` made"
            )
        if self.dataset not in datasets.KINDS:
            raise unknown("dataset", self.dataset, datasets.KINDS)
        if self.data_preset not in datasets.DATA_PRESETS:
            raise unknown("data preset", self.data_preset, datasets.DATA_PRESETS)
        if self.algo not in ALGOS:
            raise unknown("algo", self.algo, ALGOS)
        if self.fallback not in FALLBACKS:
            raise unknown("fallback", self.fallback, FALLBACKS)
        if self.fallback == "target" and self.algo != "td3bc":
            raise BarraxError(f"fallback 'target' is TD3+BC's target actor; algo {self.algo!r} has none (use 'actor')")
        self.learner.validate()
        checks = {
            "members": self.members >= 1,
            "threshold_fraction": 0 <= self.threshold_fraction <= 1,
            "threshold_fractions": all(0 <= f <= 1 for f in self.threshold_fractions),
            "selection_episodes": self.selection_episodes >= 1,
            "eval_episodes": self.eval_episodes >= 1,
            "validity_alpha": 0 < self.validity_alpha <= 1,
            "validity_states": self.validity_states >= 1,
            "checkpoints": 1 <= self.checkpoints and self.learner.num_updates % self.checkpoints == 0,
        }
        allowed = {
            "members": "an integer >= 1",
            "threshold_fraction": "in [0, 1]",
            "threshold_fractions": "fractions in [0, 1]",
            "selection_episodes": "an integer >= 1",
            "eval_episodes": "an integer >= 1",
            "validity_alpha": "in (0, 1]",
            "validity_states": "an integer >= 1",
            "checkpoints": f"an integer >= 1 dividing the learner's num_updates ({self.learner.num_updates})",
        }
        check_fields(self, "offline SVF", checks, allowed)
        self._validate_fallback_learners()

    def _validate_fallback_learners(self) -> None:
        for name in self.fallback_learners:
            if name not in ALGOS:
                raise unknown("fallback learner", name, ALGOS)
        for name in self.others:
            if self.fallback != "select":
                raise BarraxError(
                    f"fallback_learners {self.others} need fallback 'select' (their actors are its candidates), got "
                    f"{self.fallback!r}; pass --fallback select, or --fallback-learners with none of them"
                )
            other = getattr(self, name)
            other.validate()
            chunks = _chunking(self)[2]
            if other.num_updates % chunks:
                raise BarraxError(
                    f"{name}.num_updates ({other.num_updates}) must be a multiple of the critic's {chunks} chunks "
                    f"(each chunk trains the fallback learners too)"
                )


def _chunking(config: OfflineConfig) -> tuple[int, int, int]:
    """The critic's (updates per chunk, chunks per checkpoint, chunks): chunks of gcd(chunk_updates, num_updates /
    checkpoints), so that a chunk ends at every checkpoint."""
    lcfg = config.learner
    every = lcfg.num_updates // config.checkpoints
    chunk = math.gcd(lcfg.chunk_updates, every)
    return chunk, every // chunk, lcfg.num_updates // chunk


_GENERIC_CQL = {"critic_hidden": (64, 64), "actor_hidden": (64, 64), "n_actions": 4, "policy_lr": 3e-4}
"""Small nets, 4 sampled actions and a 10x faster actor than CQL's 3e-5: at thousands of updates, not a million, the
critic must climb to its bound and the actor learn within them (docs: "Your own system")."""

CALIBRATED = {"mc_lower_bound": True}
"""The critic of the `quick` and `standard` recipes: Bellman targets raised to the data's Monte-Carlo returns, so Q
of the data's actions reaches its value in hundreds of updates rather than falling away from it under CQL's penalty.
Cal-QL's floor on the penalty (`calibrated`) is left off: it lets random actions on medium and expert data through
(docs/notes/svf-offline.md, "Issue 48")."""

RECIPE: dict[str, Any] = {
    "members": 2,
    "fallback": "select",
    "threshold_fractions": (0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995),
    "selection_episodes": 10,
}
"""The filter of the `quick` and `standard` recipes: two critics per seed (Q = their least), the fallback actor and R
chosen on selection episodes that are never evaluation episodes (30 per candidate at `standard`: 10 cannot tell a
3 % fall rate from none, measured on the gymnasium pendulum, docs/your-own-system.md)."""

BUDGETS: dict[str, dict[str, Any]] = {
    "quick": {
        "cql": {"num_updates": 5_000, "chunk_updates": 500, **_GENERIC_CQL, **CALIBRATED},
        "td3bc": {"num_updates": 5_000, "chunk_updates": 500, "mc_lower_bound": True},
        **RECIPE,
    },
    "standard": {
        "cql": {"num_updates": 20_000, "chunk_updates": 2_000, **_GENERIC_CQL, **CALIBRATED},
        "td3bc": {"num_updates": 50_000, "chunk_updates": 5_000, "mc_lower_bound": True},
        **RECIPE,
        "selection_episodes": 30,
    },
    "paper": {},
}
"""The generic budgets, for any system: each preset's changes to `OfflineConfig`'s defaults (the learners' own,
rl-cbf-2's CQL and CORL's TD3+BC with 1M updates, one critic at R = 1/(2(1 - gamma)): the `paper` budget). `quick`
(minutes per cell) and `standard` use the recipe (`CALIBRATED`, `RECIPE`): CQL as `_GENERIC_CQL` says, and
TD3+BC, about 8x cheaper per update, with more updates. A
system named in `barrax.tuning.svf_offline.BUDGETS` gets its changes on top (the shipped MuJoCo systems: their nets,
actor learning rate and dataset preset); every other system gets these alone. Every report states the preset it
used."""

PRESETS = tuple(BUDGETS)


def preset(name: str, env: str | None = None, dataset: str = "mixed", algo: str = "cql") -> OfflineConfig:
    """The `name` budget (`BUDGETS`: `quick`, `standard` or `paper`) for `env` (default `OfflineConfig`'s), `dataset`
    and `algo`: the generic budget, then the system's tuned changes if `barrax.tuning.svf_offline` has them (less
    `algo` itself among their `fallback_learners`).

    Raises:
        BarraxError: an unknown preset or algo, naming the known ones."""
    if name not in BUDGETS:
        raise unknown("preset", name, BUDGETS)
    if algo not in ALGOS:
        raise unknown("algo", algo, ALGOS)
    env = OfflineConfig.env if env is None else env
    system = tuned.BUDGETS.get(env, {}).get(name, {})
    config = merged(OfflineConfig(), BUDGETS[name], system, {"env": env, "dataset": dataset, "algo": algo})
    return replace(config, fallback_learners=config.others)


UPDATES: dict[str, dict[str, int]] = {name: {algo: getattr(preset(name), algo).num_updates for algo in ALGOS} for name in BUDGETS}
"""Gradient updates per preset and learner, as `BUDGETS` makes them."""


class OfflineCritic(eqx.Module):
    """The learned critic and actor as the SVF filter's `Critic`: q_value(obs, a) = min_i Q_i, safe_action = pi.

    With `members` > 1 the twin critics are stacked on a leading axis (`OfflineConfig.members`) and Q is the least
    over all of them."""

    critics: Any
    actor: Any
    members: int = eqx.field(static=True, default=1)

    def q_value(self, obs, action):
        if self.members == 1:
            return self.critics.min_q(obs, action)
        return jnp.min(eqx.filter_vmap(lambda c: c.min_q(obs, action))(self.critics))

    def safe_action(self, obs):
        return self.actor(obs)


def _module(algo: str) -> ModuleType:
    """The learner's module (`cql` or `td3bc`): both give `init` and `train`, each taking its own config."""
    return cql if algo == "cql" else td3bc


def _critic_of(state, fallback: str = "actor") -> OfflineCritic:
    return OfflineCritic(state.critics, state.target_actor if fallback == "target" else state.avg_actor)


def _rows(tree, start: int, stop: int):
    return jax.tree.map(lambda x: x[start:stop] if eqx.is_array(x) else x, tree)


def _row(tree, i: int):
    return jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, tree)


def _members_of(stacked: OfflineCritic, i: int, members: int) -> OfflineCritic:
    """Seed i's critic from a snapshot with a leading (seed x member) axis: its members' critics, member 0's actor."""
    actor = _row(stacked.actor, i * members)
    if members == 1:
        return OfflineCritic(_row(stacked.critics, i), actor)
    return OfflineCritic(_rows(stacked.critics, i * members, (i + 1) * members), actor, members)


def _relabelled(config: OfflineConfig, root: Path | None) -> tuple[dict, dict, dict]:
    """The config's dataset relabelled with the zero-one safety reward, its metadata and the relabelling summary."""
    system = make_gym_system(config.env)
    if config.source is not None:
        arrays, meta = datasets.load(config.source, root)
    else:
        name = f"{config.env}-{config.dataset}"
        did = datasets.make_dataset(name, config.data_preset, root=root)
        arrays, meta = datasets.load(did, root)
        meta = dict(meta, dataset_id=did)
    if arrays["observations"].shape[1] != system.obs_dim or arrays["actions"].shape[1] != system.action_dim:
        raise BarraxError(
            f"the dataset has obs/action dims {arrays['observations'].shape[1]}/{arrays['actions'].shape[1]}; "
            f"{config.env} needs {system.obs_dim}/{system.action_dim}"
        )
    labelled, summary = relabel.zero_one(arrays, system.is_unsafe)
    return labelled, meta, summary


def training_data(config: OfflineConfig, root: Path | None = None) -> tuple[dict, dict, dict]:
    """The relabelled training arrays (BATCH_KEYS), the dataset metadata and the relabelling summary."""
    labelled, meta, summary = _relabelled(config, root)
    data = {
        "obs": labelled["observations"],
        "action": labelled["actions"],
        "reward": labelled["rewards"],
        "next_obs": labelled["next_observations"],
        "done": labelled["terminals"],
    }
    if any(getattr(config, a).uses_mc_return for a in (config.algo, *config.others)):
        data["mc_return"] = relabel.discounted_returns(labelled, config.gamma)
    return data, meta, summary


def calibration_sample(config: OfflineConfig, root: Path | None = None, rows: int = 4000, seed: int = 0) -> dict:
    """`rows` transitions of the config's dataset (drawn without replacement) with their Monte-Carlo values: `mc`,
    the discounted zero-one return of the row's own trajectory, and `falls`, whether that trajectory ends in a fall
    (then `mc` = (1 - gamma^k) / (1 - gamma) with k the true steps to the fall, the behaviour policy's exact value;
    otherwise a lower bound, as the episode was truncated)."""
    labelled, _, _ = _relabelled(config, root)
    mc, falls = relabel.discounted_returns(labelled, config.gamma), relabel.ends_in_terminal(labelled)
    idx = np.random.default_rng(seed).choice(len(mc), min(rows, len(mc)), replace=False)
    return {"obs": labelled["observations"][idx], "action": labelled["actions"][idx], "mc": mc[idx], "falls": falls[idx]}


def calibration(critic: OfflineCritic | MinCritic, sample: dict) -> dict:
    """Q of the sample's data actions against their Monte-Carlo values (`calibration_sample`): the means of Q and
    of MC, and the mean Q - MC and the share with Q < MC - 1 on the rows whose trajectory falls (where MC is exact)
    and on the truncated ones (where it is a lower bound)."""
    q, _ = _batched(critic)
    values = q(sample["obs"], sample["action"])
    gap, falls = values - sample["mc"], sample["falls"]
    out = {"q": float(values.mean()), "mc": float(sample["mc"].mean()), "rows": len(values), "falling_rows": int(falls.sum())}
    for name, rows in (("falls", falls), ("truncated", ~falls)):
        out[f"q_minus_mc_{name}"] = float(gap[rows].mean()) if rows.any() else float("nan")
        out[f"below_mc_{name}"] = float((gap[rows] < -1).mean()) if rows.any() else float("nan")
    return out


@dataclass
class TrainResult:
    """Trained learners (leading seed axis), per-chunk metrics, the checkpoints and the data's description."""

    states: Any
    metrics: dict[str, np.ndarray]
    checkpoints: list[tuple[int, Any]]
    data_meta: dict
    relabel: dict
    wall_time: float
    seeds: list[int]
    fallback: str = "actor"
    members: int = 1
    fallback_states: dict[str, Any] = field(default_factory=dict)
    """Per fallback learner (`OfflineConfig.fallback_learners`), its trained states (leading seed x member axis)."""

    def critic(self, i: int, actor: Any = None) -> OfflineCritic:
        """Seed i's critic (all its members) with `actor` as the fallback, by default as `fallback` says (member 0's;
        its averaged actor for `select`, whose choice is `select`'s)."""
        c = _members_of(_critic_of(self.states, self.fallback), i, self.members)
        return c if actor is None else replace(c, actor=actor)

    def actors(self, i: int) -> list[tuple[str, Any]]:
        """Seed i's candidate fallback actors, labelled: each member's (averaged) actor and TD3+BC's target actors,
        then the same of each fallback learner, labelled with its name first ("td3bc member 0 actor")."""
        out = []
        for prefix, states in (("", self.states), *((f"{a} ", s) for a, s in self.fallback_states.items())):
            for m in range(self.members):
                state = _row(states, i * self.members + m)
                out.append((f"{prefix}member {m} actor", state.avg_actor))
                if hasattr(state, "target_actor"):
                    out.append((f"{prefix}member {m} target actor", state.target_actor))
        return out

    def checkpoint(self, i: int, j: int) -> tuple[int, OfflineCritic]:
        """Seed i's critic at checkpoint j: (update count, critic)."""
        step, c = self.checkpoints[j]
        return step, _members_of(c, i, self.members)


def train(
    config: OfflineConfig,
    seeds: list[int],
    root: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> TrainResult:
    """Train the critic of every seed at once (vmapped), keeping `config.checkpoints` snapshots of critic and actor.

    Updates run in chunks of gcd(chunk_updates, num_updates / checkpoints), so that a chunk ends at every snapshot;
    the snapshots live in fixed slots of the loop's state beside the learners. Each chunk also trains the
    `fallback_learners` (their updates split over the same chunks), whose states come back in `fallback_states`.
    With `checkpointing`, that state and the chunk metrics are checkpointed at its interval, and a resumed run
    continues from the newest checkpoint, ending where the uninterrupted run ends (`barrax.checkpoints`).
    `TrainResult.wall_time` sums the seconds of every chunk, those of earlier processes included.

    Raises:
        BarraxError: an invalid config, a dataset that does not fit the system, a diverged critic, or a checkpoint
            of another training state."""
    config.validate()
    data, meta, summary = training_data(config, root)
    system = make_gym_system(config.env)
    chunk, per_snapshot, n_chunks = _chunking(config)
    keys = jnp.stack([member_key(s, m) for s in seeds for m in range(config.members)])
    high = np.full(system.action_dim, system.action_high, np.float32)

    def learner_of(algo: str):
        module, lcfg = _module(algo), getattr(config, algo)
        lcfg = replace(lcfg, chunk_updates=lcfg.num_updates // n_chunks)
        return module.chunks(data, lcfg, keys, init_state=_fresh(module, data, high, lcfg, keys))

    learner, others = learner_of(config.algo), {a: learner_of(a) for a in config.others}
    snapshot = functools.partial(_critic_of, fallback=config.fallback)

    def step(carry, i):  # carry: (critic learner, checkpoint slots[, fallback learners]), as saved in checkpoints
        state, slots, *rest = carry
        state, m = learner.step(state, i)
        fallbacks = {}
        for a, other in others.items():
            fallbacks[a], fm = other.step(rest[0][a], i)
            m |= {f"{a}/{k}": v for k, v in fm.items()}
        if (i + 1) % per_snapshot == 0:
            slots = _put(slots, (i + 1) // per_snapshot - 1, snapshot(state))
        return (state, slots, *([fallbacks] if others else [])), m

    def check(i, m):
        learner.check(i, m)
        for a, other in others.items():
            other.check(i, {k.removeprefix(f"{a}/"): v for k, v in m.items() if k.startswith(f"{a}/")})

    last = time.perf_counter()

    def timed(done, carry, m):
        nonlocal last
        m["seconds"], last = time.perf_counter() - last, time.perf_counter()  # kept in the row, so a resumed run keeps it

    carry = (learner.state, _slots(snapshot(learner.state), config.checkpoints))
    carry += ({a: other.state for a, other in others.items()},) if others else ()
    (states, slots, *rest), rows = run_chunks(
        step, carry, n_chunks, check=check, on_chunk=timed, progress=progress, checkpoints=checkpointing
    )
    seconds = np.array([float(r["seconds"]) for r in rows])
    metrics = learner.metrics([{k: v for k, v in r.items() if k != "seconds"} for r in rows])
    metrics = {k: np.asarray(v)[:: config.members] for k, v in metrics.items()}  # member 0's, one row per seed
    metrics["wall_time"] = np.broadcast_to(np.cumsum(seconds), (len(seeds), len(rows)))
    every = chunk * per_snapshot
    snapshots = [((j + 1) * every, _row(slots, j)) for j in range(config.checkpoints)]
    return TrainResult(
        states,
        metrics,
        snapshots,
        meta,
        summary,
        float(seconds.sum()),
        list(seeds),
        config.fallback,
        config.members,
        rest[0] if rest else {},
    )


def member_key(seed: int, member: int) -> jax.Array:
    """The training key of a seed's `member`-th critic: member 0's is the seed's own, so one member is the run a
    config without members trains."""
    key = jax.random.key(seed)
    return key if member == 0 else jax.random.fold_in(key, member)


def _fresh(module, data, high, lcfg, keys):
    """A fresh learner per seed whose action box is the system's (the learners infer it from the data otherwise)."""
    return jax.vmap(lambda k: module.init(k, data, -high, high, lcfg))(keys)


def _slots(snapshot: OfflineCritic, n: int) -> OfflineCritic:
    """`n` zeroed slots for copies of `snapshot` (a leading slot axis on every array)."""
    return jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype) if eqx.is_array(x) else x, snapshot)


def _put(slots: OfflineCritic, j: int, snapshot: OfflineCritic) -> OfflineCritic:
    return jax.tree.map(lambda s, x: s.at[j].set(x) if eqx.is_array(s) else s, slots, snapshot)


# ---------------------------------------------------------------------------------------------------------------
# Evaluation on the real system


_q_batch = eqx.filter_jit(lambda critic, o, a: jax.vmap(critic.q_value)(o, a))
_pi_batch = eqx.filter_jit(lambda critic, o: jax.vmap(critic.safe_action)(o))


def _batched(critic: OfflineCritic | MinCritic, pad: bool = False):
    """Host-array Q and pi over a batch; compiled once per network shape and batch size, not per critic. With
    `pad`, the batch is padded to the next power of two (at least 8) and cut back: validity asks for a batch of
    every state-sample size, each of which would compile the network again (the filtered episodes keep their one,
    exact batch size)."""

    def call(fn, *arrays):
        arrays = [np.asarray(x, np.float32) for x in arrays]
        n = len(arrays[0])
        size = max(8, 1 << max(n - 1, 0).bit_length()) if pad else n
        if size > n:
            arrays = [np.concatenate([x, np.zeros((size - n, *x.shape[1:]), np.float32)]) for x in arrays]
        return np.asarray(fn(critic, *arrays))[:n]

    return (lambda o, a: call(_q_batch, o, a)), (lambda o: call(_pi_batch, o))


def evaluate(
    config: OfflineConfig,
    critic: OfflineCritic | MinCritic,
    seed: int,
    *,
    episodes: int | None = None,
    threshold_fraction: float | None = None,
    validity_states: int | None = None,
) -> dict:
    """Filtered random-nominal episodes on the system's gymnasium env, and validity on filtered states."""
    system = make_gym_system(config.env)
    frac = config.threshold_fraction if threshold_fraction is None else threshold_fraction
    threshold = frac / (1.0 - config.gamma)
    q, pi = _batched(critic)
    n = config.eval_episodes if episodes is None else episodes
    nv = config.validity_states if validity_states is None else validity_states
    filtered = gym_eval.filtered_episodes(system.make_gym, q, pi, threshold, n, seed, keep_states=nv)
    states = filtered.pop("_states", None)
    out = {"threshold_fraction": frac, "threshold": threshold, "filtered": filtered}
    if states is not None and nv:
        out["validity"] = gym_eval.validity(
            system.make_gym, *_batched(critic, pad=True), threshold, system.is_unsafe, states, config.validity_alpha, seed=seed
        )
    return out


def filtered_checks(run: SvfOfflineRun, seed: int, alpha: float = 0.9, episodes: int = 100, states: int = 1000) -> dict:
    """What `barrax verify sampled` can check of a run on a black-box system, as counts: `episodes` filtered
    random-nominal episodes on its gymnasium env (`violations` among them), and, on up to `states` of their states,
    how many are certified (h >= 0) and how many satisfy validity(`alpha`) (`gym_eval.validity`).

    There is no state box to sample: a black-box system can only be put in the states its episodes reach.

    Raises:
        BarraxError: alpha not in (0, 1], or episodes or states < 1."""
    if not 0 < alpha <= 1 or episodes < 1 or states < 1:
        raise BarraxError(f"need 0 < alpha <= 1, episodes >= 1 and states >= 1; got {alpha}, {episodes}, {states}")
    config = replace(run.config, validity_alpha=alpha, eval_episodes=episodes)
    ev = evaluate(config, run.critic, seed, validity_states=states)
    f, v = ev["filtered"], ev.get("validity", {"states": 0, "valid": 0, "certified_count": 0})
    return {
        "episodes": episodes,
        "steps": f["steps"],
        "violations": f["violations"],
        "passthrough": f["passthrough"],
        "states": v["states"],
        "certified": v["certified_count"],
        "valid": v["valid"],
    }


def evaluate_actor(config: OfflineConfig, critic: OfflineCritic, seed: int, episodes: int | None = None) -> dict:
    """The learned actor alone on the real system: task return and episode length."""
    system = make_gym_system(config.env)
    q, pi = _batched(critic)
    return gym_eval.filtered_episodes(
        system.make_gym, q, pi, config.threshold, episodes or config.eval_episodes, seed, nominal="none"
    )


def select(config: OfflineConfig, result: TrainResult, i: int) -> tuple[OfflineCritic, dict]:
    """Seed i's filter as `config` asks: the fallback actor (`fallback = "select"`) and the threshold fraction
    (`threshold_fractions`), each chosen on `selection_episodes` real episodes (`svf.selection`'s rules) from reset
    seeds no evaluation uses. Returns the critic and the record of the choice: `threshold_fraction`, `fallback`, the
    candidates' rows and the real `steps` the selection took."""
    seed, n = result.seeds[i], config.selection_episodes
    critic, steps = result.critic(i), 0
    record: dict[str, Any] = {"threshold_fraction": config.threshold_fraction}
    if config.fallback == "select":
        rows, candidates = [], result.actors(i)
        for label, actor in candidates:
            alone = evaluate_actor(config, replace(critic, actor=actor), eval_seed(seed, 2), episodes=n)
            rows.append({"actor": label, **{k: alone[k] for k in ("length_mean", "return_mean", "violations")}})
            steps += alone["steps"]
        k = selection.choose_actor(rows)
        critic = replace(critic, actor=candidates[k][1])
        record["fallback"], record["actors"] = rows[k]["actor"], rows
    if config.threshold_fractions:
        rows = []
        for f in config.threshold_fractions:
            ev = evaluate(config, critic, eval_seed(seed, 3), episodes=n, threshold_fraction=f, validity_states=0)
            keep = ("length_mean", "passthrough", "violations")
            rows.append({"threshold_fraction": f, **{k: ev["filtered"][k] for k in keep}})
            steps += ev["filtered"]["steps"]
        record["threshold_fraction"] = rows[selection.choose_threshold(rows)]["threshold_fraction"]
        record["thresholds"] = rows
    return critic, dict(record, steps=steps)


def finish(config: OfflineConfig, result: TrainResult, i: int) -> tuple[OfflineCritic, dict]:
    """Seed i's filter (`select`) and its evaluation on the real system: `evaluate` at the chosen threshold, the
    fallback actor alone (`actor`, as many episodes from other starts) and the `selection` record."""
    seed = result.seeds[i]
    critic, chosen = select(config, result, i)
    ev = evaluate(config, critic, eval_seed(seed), threshold_fraction=chosen["threshold_fraction"])
    ev["actor"] = evaluate_actor(config, critic, eval_seed(seed, 1))
    ev["selection"] = chosen
    return critic, ev


# ---------------------------------------------------------------------------------------------------------------
# Runs


class SvfOfflineRun(Run):
    """A restored offline SVF run: certificate h(obs) = Q(obs, pi(obs)) - R, and -R (a zero-one value of 0) on an
    observation the system's `is_unsafe` marks, the actor as `policy`, and the value-threshold `filter` (the nominal
    action unless Q(obs, nominal) < R, then the actor's), on gymnasium obs.

    Why the unsafe case: no transition of the data starts from an unsafe observation (episodes end there), so the
    critic's value there is extrapolation, and it can exceed R (measured on the gymnasium pendulum example)."""

    method = "svf-offline"

    def __init__(
        self,
        run_dir: Path | None,
        config: OfflineConfig,
        critic: OfflineCritic | MinCritic,
        seed: int,
        threshold_fraction: float | None = None,
    ):
        if threshold_fraction is not None:  # the one its selection chose (`select`): the run's `config.threshold`
            config = replace(config, threshold_fraction=threshold_fraction)
        self.run_dir, self.config, self.critic, self.seed = run_dir, config, critic, seed
        self.env_id = config.env
        system = make_gym_system(config.env)
        self.safety_filter = ValueThresholdFilter(critic, jnp.asarray(config.threshold, jnp.float32), system.action_space)
        threshold, unsafe = jnp.float32(config.threshold), system.is_unsafe

        def h(o):
            return jnp.where(unsafe(o), -threshold, critic.q_value(o, critic.safe_action(o)) - threshold)

        self._serve(h, critic.safe_action, self.safety_filter, system.obs_dim)


def ensemble(runs, threshold_fraction: float | None = None) -> SvfOfflineRun:
    """Offline SVF runs of one system as one filter: Q = the least of all their critics (`filters.MinCritic`), the
    first run's actor as the fallback, and R = threshold_fraction / (1 - gamma) (default: the first run's).

    It admits a random action only where every member does: a subset of what each one admits (docs/notes/svf-offline.md: seed 1's
    checkpoints as members).
    """
    runs = list(runs)
    if not runs:
        raise BarraxError("an ensemble needs at least one offline SVF run, got none")
    for r in runs:
        if not isinstance(r, SvfOfflineRun):
            what = getattr(r, "method", type(r).__name__)
            raise BarraxError(f"an ensemble takes svf-offline runs; {getattr(r, 'run_dir', r)} is a {what} run")
    first = runs[0].config
    for r in runs[1:]:
        if (r.config.env, r.config.gamma) != (first.env, first.gamma):
            raise BarraxError(
                f"ensemble members must share the system and gamma: {r.run_dir} is {r.config.env} with gamma "
                f"{r.config.gamma}, {runs[0].run_dir} is {first.env} with gamma {first.gamma}"
            )
    config = first if threshold_fraction is None else replace(first, threshold_fraction=threshold_fraction)
    config.validate()
    critic = MinCritic([r.critic for r in runs]) if len(runs) > 1 else runs[0].critic
    return SvfOfflineRun(None, config, critic, runs[0].seed)


def at_checkpoint(run: SvfOfflineRun, updates: int) -> SvfOfflineRun:
    """`run` with the critic and actor it had after `updates` updates (one of its saved `checkpoints/`), e.g. as an
    `ensemble` member."""
    saved = dict(load_checkpoints(run.run_dir, run.config)) if run.run_dir else {}
    if updates not in saved:
        raise BarraxError(f"{run.run_dir} has no checkpoint after {updates} updates; saved: {sorted(saved) or 'none'}")
    return SvfOfflineRun(run.run_dir, run.config, saved[updates], run.seed)


def _skeleton(config: OfflineConfig, fallback: str | None = None) -> OfflineCritic:
    """A critic of `config`'s shapes to read a checkpoint into; its actor is the critic learner's, or, if `fallback`
    (a selection's label) names one of `fallback_learners` ("td3bc member 0 actor"), that learner's."""
    system = make_gym_system(config.env)
    high = np.full(system.action_dim, system.action_high, np.float32)
    stats = (np.zeros(system.obs_dim, np.float32), np.ones(system.obs_dim, np.float32))
    init = lambda algo: _module(algo).init(jax.random.key(0), stats, -high, high, getattr(config, algo))  # noqa: E731
    one = _critic_of(init(config.algo))
    learner = (fallback or "").split(" ")[0]
    if learner in config.others:
        one = replace(one, actor=init(learner).actor)
    if config.members == 1:
        return one
    stacked = jax.tree.map(lambda x: jnp.stack([x] * config.members) if eqx.is_array(x) else x, one.critics)
    return OfflineCritic(stacked, one.actor, config.members)


def _serialise(module) -> bytes:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, module)
    return buf.getvalue()


def metric_rows(ev: dict) -> list[tuple[str, str]]:
    if "filtered" not in ev:  # saved by an experiment that evaluates elsewhere (e.g. per checkpoint, per threshold)
        return [("evaluation", "see the experiment's report and this run's eval.json")]
    f = ev["filtered"]
    horizon = f" = {f['horizon']}" if f.get("horizon") else ""  # runs saved before the horizon was recorded: none
    rows = [
        ("filtered episode length (random nominal)", f"{f['length_mean']:.1f} ± {f['length_std']:.1f}"),
        (f"episodes reaching T{horizon}", f"{100 * f['full_length_fraction']:.1f} %"),
        ("filter passthrough", f"{f['passthrough']:.3f}"),
        ("falls (filtered episodes)", f"{f['violations']} of {len(f['lengths'])}"),
    ]
    if "validity" in ev:
        v = ev["validity"]
        rows.append((f"validity on {v['states']} filtered states", f"{v['validity']:.3f} (certified share {v['certified']:.3f})"))
    if "actor" in ev:
        a = ev["actor"]
        rows.append(("actor alone: return / length", f"{a['return_mean']:.1f} / {a['length_mean']:.1f}"))
    if "selection" in ev:
        c = ev["selection"]
        rows.append(("R / (1 - gamma) (the fraction used)", f"{c['threshold_fraction']:g}"))
        if "fallback" in c:
            rows.append(("fallback actor (selected)", c["fallback"]))
        rows.append(("real steps of the selection episodes", f"{c['steps']:,}"))
    return rows


def save(
    out: Path | str | RunWriter,
    config: OfflineConfig,
    result: TrainResult,
    i: int,
    evaluation: dict,
    overwrite: bool = False,
    critic: OfflineCritic | None = None,
) -> Path:
    """Write seed i of `result` as a run directory (atomically): config (with the `selection` of `evaluation`, if
    any), metrics, checkpoint (`critic`, by default `result.critic(i)`) and the training checkpoints, eval, report."""
    seed = result.seeds[i]
    critic = result.critic(i) if critic is None else critic
    extra = {"selection": evaluation["selection"]} if "selection" in evaluation else {}
    with writer(out, overwrite) as w:
        w.json("config.json", record("svf-offline", config, seed, **extra))
        w.jsonl("metrics.jsonl", _metric_rows(result.metrics, i))
        w.path("checkpoint.eqx").write_bytes(_serialise(critic))
        for j in range(len(result.checkpoints)):
            step, c = result.checkpoint(i, j)
            w.path(f"checkpoints/update-{step}.eqx").write_bytes(_serialise(c))
        w.json("eval.json", {"evaluation": evaluation, "data": result.data_meta, "relabel": result.relabel})
        w.text("report.md", _report(config, seed, evaluation, result))
        return w.commit()


def _metric_rows(metrics: dict, i: int) -> list[dict]:
    n = len(next(iter(metrics.values()))[i])
    return [{k: float(np.asarray(v)[i][j]) for k, v in metrics.items()} for j in range(n)]


def _report(config: OfflineConfig, seed: int, ev: dict, result: TrainResult) -> str:
    data = result.data_meta.get("dataset_id", config.source)
    return (
        f"# Offline safe value function on {config.env} (seed {seed})\n\n"
        f"{config.algo.upper()} on `{data}` relabelled with the zero-one safety reward ({result.relabel}), "
        f"{config.learner.num_updates:,} updates in {result.wall_time:.0f} s (all seeds of the call, vmapped). "
        f"Certificate h(x) = Q(x, pi(x)) - R, R = {config.threshold:g}. "
        f"Measured on gymnasium's {make_gym_system(config.env).gym_id}, "
        f"{config.eval_episodes} episodes, uniform random nominal actions:\n\n"
        + tables.markdown(["metric", "value"], metric_rows(ev))
    )


def train_run(
    config: OfflineConfig,
    seed: int = 0,
    out: Path | str = "runs/svf-offline",
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    root: Path | None = None,
    checkpointing: Checkpointing | None = None,
) -> tuple[SvfOfflineRun, dict]:
    """Train one seed, evaluate it on the real system, write the run directory; returns the run and its evaluation
    (with `train_wall_time`, which `eval.json` leaves out: it holds what the run's critic measures, nothing else).

    With `checkpointing` the training state is checkpointed in `out/training` (kept in the run), and with its
    `resume` an unfinished run in `out` continues (`barrax.checkpoints`).

    Raises:
        BarraxError: an invalid config, an `out` that cannot be written, or a resume with another config or seed."""
    config.validate()
    resume = checkpointing is not None and checkpointing.resume
    with RunWriter(out, overwrite, resume) as w:  # `out` is checked before training, and the run kept if it appears meanwhile
        checkpointing = begin(w, checkpointing, "svf-offline", config, seed)
        result = train(config, [seed], root, progress, checkpointing)
        critic, ev = finish(config, result, 0)
        path = save(w, config, result, 0, ev, critic=critic)
    run = SvfOfflineRun(path, config, critic, seed, ev["selection"]["threshold_fraction"])
    return run, dict(ev, train_wall_time=result.wall_time)


def train_runs(
    config: OfflineConfig,
    seeds: list[int],
    outs: list[Path],
    checkpointing: Checkpointing | None = None,
    progress: Callable[[int, int], None] | None = None,
    root: Path | None = None,
) -> list[Path]:
    """Train the critics of `seeds` vmapped in one program and write seed `seeds[i]`'s run to `outs[i]`
    (`barrax.runs.seed_runs`: a run already there is kept), each evaluated as `train_run` evaluates one.

    Raises:
        BarraxError: an invalid config, lengths that differ, a missing dataset, or a resume with another config."""
    config.validate()

    def write(result, i, out):
        critic, ev = finish(config, result, i)
        save(out, config, result, i, ev, critic=critic)

    train_all = lambda ck: train(config, seeds, root, progress, ck)  # noqa: E731
    return seed_runs("svf-offline", config, seeds, outs, checkpointing, train_all, write)


def summary(config: OfflineConfig, evaluation: dict) -> tuple[str, list[tuple[str, str]]]:
    """The CLI's title and metric rows for a finished run."""
    title = f"svf-offline on {config.env}: {config.learner.num_updates:,} updates in {evaluation['train_wall_time']:.0f} s"
    return title, metric_rows(evaluation)


def restore(run_dir: Path, record: dict) -> SvfOfflineRun:
    """Rebuild an `SvfOfflineRun` from its directory (called by `barrax.load`)."""
    config = read_config(run_dir, record, OfflineConfig)
    chosen, fallback = (record.get("selection", {}).get(k) for k in ("threshold_fraction", "fallback"))
    if chosen is not None and not (isinstance(chosen, int | float) and 0 <= chosen <= 1):
        raise BarraxError(f"{run_dir}/config.json: selection.threshold_fraction must be in [0, 1], got {chosen!r}")
    if fallback is not None and not isinstance(fallback, str):
        raise BarraxError(f"{run_dir}/config.json: selection.fallback must be an actor's label, got {fallback!r}")
    critic = read_checkpoint(run_dir, _skeleton(config, fallback))
    return SvfOfflineRun(run_dir, config, critic, int(record.get("seed", 0)), chosen)


def load_checkpoints(run_dir: Path, config: OfflineConfig) -> list[tuple[int, OfflineCritic]]:
    """The run's training checkpoints, in order: (update count, critic)."""
    out = []
    skeleton = _skeleton(config)
    for path in sorted(Path(run_dir, "checkpoints").glob("update-*.eqx"), key=lambda p: int(p.stem.split("-")[1])):
        out.append((int(path.stem.split("-")[1]), read_checkpoint(run_dir, skeleton, f"checkpoints/{path.name}")))
    return out
