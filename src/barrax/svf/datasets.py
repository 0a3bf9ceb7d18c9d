"""The offline datasets of SVF Section V-A, made here: `<system>-<kind>` for the systems with behaviour policies
(`behaviour.SYSTEMS`: Hopper and Walker2d; D4RL can't be downloaded on these machines, so `random`, `medium`,
`expert` and `mixed` are collected by barrax itself). Any other black-box system's data comes from
`barrax data collect` (`barrax.data.collect_dataset`).

- `random`: uniform actions; `medium` / `expert`: the sampled (stochastic) actions of the behaviour SAC's medium and
  expert snapshots (`svf.behaviour`; the ones shipped with barrax unless retrained, for every preset);
  `mixed`: expert + medium + random concatenated, as in the paper.
- Every transition is collected on gymnasium's MuJoCo v5 system with the safety predicate as termination
  (`SafetyWrapper`): an episode ends on the transition that falls, which carries `costs = 1`.
- Stored as Minari datasets `barrax/<system>-<kind>-<preset>-v<VERSIONS>` in the data cache (`$BARRAX_DATA`), with the
  behaviour policy, its measured return and the collection counts in the metadata.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import equinox as eqx
import numpy as np

from .._errors import BarraxError, unknown
from ..data import collect_gym, offline
from ..envs import make_gym_system
from ..tuning import svf_offline as tuned
from . import behaviour

KINDS = ("random", "medium", "expert", "mixed")


@dataclass(frozen=True)
class DataPreset:
    """How big a dataset is and how long its behaviour policy trained."""

    size: int
    """Transitions per kind (`mixed` holds three times as many)."""
    behaviour: behaviour.BehaviourConfig


# Every preset collects medium and expert from the same behaviour SAC (the shipped snapshots unless retrained), so a
# `quick` dataset is minutes of collection on a fresh machine; `quick` differs in size only.
DATA_PRESETS = {name: DataPreset(size, behaviour.BehaviourConfig()) for name, size in tuned.DATA_SIZES.items()}


def parse_name(name: str) -> tuple[str, str]:
    """`hopper-medium` -> ("hopper", "medium"), with errors naming what is allowed."""
    system, _, kind = name.rpartition("-")
    if system not in behaviour.SYSTEMS:
        raise unknown("dataset system", system or name, behaviour.SYSTEMS)
    if kind not in KINDS:
        raise unknown("dataset kind", kind, KINDS)
    return system, kind


VERSIONS = {"quick": 1}
"""Dataset versions that are not 0: `quick` v1 is collected from the shipped behaviour snapshots (v0 trained its own
30k-step behaviour SAC), so a v0 dataset in a cache is never taken for it."""


def dataset_id(system: str, kind: str, preset: str, size: int | None = None) -> str:
    suffix = "" if size is None else f"-n{size}"
    return f"barrax/{system}-{kind}-{preset}{suffix}-v{VERSIONS.get(preset, 0)}"


def _preset(preset: str) -> DataPreset:
    if preset not in DATA_PRESETS:
        raise unknown("data preset", preset, DATA_PRESETS)
    return DATA_PRESETS[preset]


def _collect(system: str, kind: str, size: int, cfg: behaviour.BehaviourConfig, root: Path, seed: int):
    spec = make_gym_system(system)
    if kind == "random":
        rng = np.random.default_rng(seed)
        high = spec.action_high

        def uniform(key, obs, t):
            return rng.uniform(-high, high, spec.action_dim).astype(np.float32)

        policy = uniform
        info: dict[str, Any] = {"policy": "uniform random actions"}
    else:
        actor, snap = behaviour.load_actor(system, cfg, root, kind)
        sample = eqx.filter_jit(lambda k, o: actor.sample(k, o)[0])

        def sampled(key, obs, t):
            return sample(key, obs)

        policy = sampled
        info = {
            "policy": f"SAC snapshot at {snap['steps']} steps ({kind}), sampled actions",
            "behaviour_return": snap["return"],
            "behaviour_return_std": snap["return_std"],
            "behaviour_steps": snap["steps"],
            "behaviour_source": "shipped with barrax" if "bundled" in behaviour.read(system, cfg, root) else "trained here",
        }
    start = time.perf_counter()
    arrays = collect_gym(spec.make_gym(), policy, size, seed=seed)
    ends = arrays["terminals"] | arrays["timeouts"]
    returns = np.add.reduceat(arrays["rewards"], np.r_[0, np.flatnonzero(ends)[:-1] + 1]) if ends.any() else arrays["rewards"][:1]
    info.update(
        steps=size,
        falls=int(arrays["costs"].sum()),
        episodes=int(ends.sum()),
        dataset_return_mean=float(np.mean(returns[: max(1, int(ends.sum()))])),
        collect_wall_s=time.perf_counter() - start,
    )
    return arrays, info


def make_dataset(
    name: str,
    preset: str = "quick",
    *,
    size: int | None = None,
    root: Path | None = None,
    seed: int = 0,
    overwrite: bool = False,
    retrain_behaviour: bool = False,
    log=print,
) -> str:
    """Make the `name` (= `<system>-<kind>`) dataset of `preset`, getting its behaviour policy first if needed: the
    cached run, else the one shipped with barrax for this preset (`behaviour.BUNDLED`), else trained here; with
    `retrain_behaviour`, trained here in any case (about an hour for `standard`).

    Returns the Minari dataset id. An existing dataset is kept unless `overwrite`.
    """
    system, kind = parse_name(name)
    p = _preset(preset)
    if size is not None and size < 1:
        raise BarraxError(f"dataset size must be >= 1, got {size}")
    n = p.size if size is None else size
    root = Path(root) if root is not None else offline.data_dir()
    did = dataset_id(system, kind, preset, size)
    if (root / did).exists() and not overwrite:
        return did
    if kind == "mixed":
        parts = [
            load(
                make_dataset(
                    f"{system}-{k}", preset, size=size, root=root, seed=seed, retrain_behaviour=retrain_behaviour, log=log
                ),
                root,
            )[0]
            for k in KINDS[:3]
        ]
        meta = {"kind": "mixed", "parts": [dataset_id(system, k, preset, size) for k in KINDS[:3]]}
        offline.save(did, offline.concat(parts), env_id=make_gym_system(system).gym_id, metadata=meta, root=root, overwrite=True)
        return did
    if kind != "random":
        where = behaviour.run_dir(system, p.behaviour, root)
        how = behaviour.source(system, p.behaviour, root, retrain_behaviour)
        log(f"behaviour SAC for {system}, {p.behaviour.steps:,} real steps: {how}; cached under {where}")
        behaviour.train(system, p.behaviour, root, retrain=retrain_behaviour)
    log(f"collecting {n:,} transitions of {system}-{kind}")
    arrays, info = _collect(system, kind, n, p.behaviour, root, seed)
    meta = {"system": system, "kind": kind, "preset": preset, "seed": seed, "behaviour_config": asdict(p.behaviour), **info}
    offline.save(did, arrays, env_id=make_gym_system(system).gym_id, metadata=meta, root=root, overwrite=True)
    return did


def load(dataset: str, root: Path | None = None) -> tuple[dict, dict]:
    """A stored dataset's arrays and metadata (any source `data.offline.load` opens)."""
    return offline.load(dataset, root=root)


def behaviour_returns(system: str, preset: str, root: Path | None = None) -> dict:
    """The medium and expert snapshots' measured returns, next to D4RL's expert reference (None for a system D4RL
    has none of)."""
    root = Path(root) if root is not None else offline.data_dir()
    record = behaviour.read(system, _preset(preset).behaviour, root)
    return {
        "medium": behaviour.pick(record, "medium"),
        "expert": behaviour.pick(record, "expert"),
        "d4rl_expert": tuned.D4RL_EXPERT_RETURN.get(system),
        "counts": record.get("counts", {}),
        "source": "shipped with barrax" if "bundled" in record else "trained here",
    }
