"""Behaviour policies for the offline datasets: SAC trained here, on gymnasium's MuJoCo systems, with barrax's SAC.

D4RL's `medium` policy is a SAC stopped at about a third of expert return and `expert` a fully trained one; we
do the same with one run: SAC on the real system (`rl.sac_gym`), evaluated every `eval_every` steps, each
evaluated actor kept. `expert` is the best evaluated snapshot, `medium` the snapshot whose return is closest to a
third of it. The run lives in the data cache (`behaviour/<system>-sac-<steps>-s<seed>/`): `behaviour.json` (the
config, every snapshot's evaluation, real steps and falls) and one `snap-<steps>.eqx` per snapshot, each written
atomically as soon as it exists, so an interrupted run keeps what it evaluated.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import equinox as eqx
import jax

from .._errors import BarraxError
from ..envs import make
from ..rl import sac, sac_gym
from ..runs import write_atomic

SYSTEMS = ("hopper", "walker2d")
D4RL_EXPERT_RETURN = {"hopper": 3234.3, "walker2d": 4592.3}
"""D4RL's reference expert returns (Fu et al. 2020, `REF_MAX_SCORE`), for comparison in reports."""
MEDIUM_FRACTION = 1 / 3


@dataclass(frozen=True)
class BehaviourConfig:
    """The SAC run that produces a system's behaviour policies."""

    steps: int = 300_000
    """Real training steps: about an hour on 2 cores with both systems training at once (issue 5's `expert` budget)."""
    seed: int = 0
    learning_starts: int = 10_000
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of actor and critics (the usual MuJoCo SAC)."""
    eval_every: int = 10_000
    eval_episodes: int = 5

    def sac_config(self) -> sac.SACConfig:
        return sac.SACConfig(
            total_steps=self.steps,
            learning_starts=min(self.learning_starts, self.steps),
            buffer_size=max(50, min(1_000_000, math.ceil(self.steps / 50) * 50)),
            actor_hidden=self.hidden,
            critic_hidden=self.hidden,
        )

    def loop_config(self) -> sac_gym.GymLoopConfig:
        return sac_gym.GymLoopConfig(eval_every=min(self.eval_every, self.steps), eval_episodes=self.eval_episodes)


def _check_system(system: str) -> None:
    if system not in SYSTEMS:
        raise BarraxError(f"no behaviour policies for system {system!r}; allowed: {', '.join(SYSTEMS)}")


def run_dir(system: str, cfg: BehaviourConfig, root: Path) -> Path:
    return Path(root) / "behaviour" / f"{system}-sac-{cfg.steps}-s{cfg.seed}"


def _skeleton(system: str, cfg: BehaviourConfig) -> sac.TanhGaussianActor:
    spec = make(system)
    low, high = [-spec.action_high] * spec.action_dim, [spec.action_high] * spec.action_dim
    return sac.TanhGaussianActor(spec.obs_dim, low, high, cfg.sac_config(), key=jax.random.key(0))


def train(system: str, cfg: BehaviourConfig, root: Path, progress=None) -> Path:
    """Train (or find already trained) the behaviour SAC of `system` under `root`; returns its directory."""
    _check_system(system)
    out = run_dir(system, cfg, root)
    if (out / "behaviour.json").exists() and json.loads((out / "behaviour.json").read_text()).get("complete"):
        return out
    out.mkdir(parents=True, exist_ok=True)
    record = {"system": system, "config": asdict(cfg), "snapshots": [], "complete": False}

    def on_snapshot(snap: sac_gym.Snapshot, counts: dict) -> None:
        path = out / f"snap-{snap.steps}.eqx"
        tmp = path.with_suffix(".tmp")
        eqx.tree_serialise_leaves(tmp, snap.actor)
        tmp.replace(path)
        record["snapshots"].append(
            {"steps": snap.steps, "return": snap.mean_return, "return_std": snap.std_return, "length": snap.mean_length}
        )
        record["counts"] = counts
        write_atomic(out / "behaviour.json", json.dumps(record, indent=1))

    sac_gym.train(
        lambda: make(system).make_gym(), cfg.sac_config(), cfg.loop_config(), cfg.seed, on_snapshot=on_snapshot, progress=progress
    )
    record["complete"] = True
    write_atomic(out / "behaviour.json", json.dumps(record, indent=1))
    return out


def read(system: str, cfg: BehaviourConfig, root: Path) -> dict:
    """The behaviour run's record (`behaviour.json`); a clear error if it was never trained or is unreadable."""
    path = run_dir(system, cfg, root) / "behaviour.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise BarraxError(f"no behaviour run at {path.parent}; train it with barrax data make {system}-expert") from None
    except json.JSONDecodeError as e:
        raise BarraxError(f"behaviour record {path} is corrupt ({e}); delete its directory and retrain") from None


def pick(record: dict, kind: str) -> dict:
    """The snapshot for `kind`: `expert` = the best return, `medium` = closest to a third of it."""
    snaps = record["snapshots"]
    if not snaps:
        raise BarraxError(f"the behaviour run of {record['system']} has no evaluated snapshot yet")
    best = max(snaps, key=lambda s: s["return"])
    if kind == "expert":
        return best
    if kind == "medium":
        return min(snaps, key=lambda s: abs(s["return"] - MEDIUM_FRACTION * best["return"]))
    raise BarraxError(f"behaviour kind must be medium or expert, got {kind!r}")


def load_actor(system: str, cfg: BehaviourConfig, root: Path, kind: str) -> tuple[sac.TanhGaussianActor, dict]:
    """The `kind` behaviour actor of `system` and its snapshot record."""
    record = read(system, cfg, root)
    snap = pick(record, kind)
    path = run_dir(system, cfg, root) / f"snap-{snap['steps']}.eqx"
    try:
        actor = eqx.tree_deserialise_leaves(path, _skeleton(system, cfg))
    except Exception as e:  # a truncated or foreign file: say which
        raise BarraxError(f"behaviour snapshot {path} can't be read ({type(e).__name__}: {e}); retrain it") from None
    return actor, snap
