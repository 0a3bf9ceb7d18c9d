"""Behaviour policies for the offline datasets: SAC trained here, on gymnasium's MuJoCo systems, with barrax's SAC.

D4RL's `medium` policy is a SAC stopped at about a third of expert return and `expert` a fully trained one; we
do the same with one run: SAC on the real system (`rl.sac_gym`), evaluated every `eval_every` steps, each
evaluated actor kept. `expert` is the best evaluated snapshot, `medium` the snapshot whose return is closest to a
third of it. The run lives in the data cache (`behaviour/<system>-sac-<steps>-s<seed>/`): `behaviour.json` (the
config, every snapshot's evaluation, real steps and falls) and one `snap-<steps>.eqx` per snapshot, each written
atomically as soon as it exists, so an interrupted run keeps what it evaluated.

The standard/paper run of each system (`BehaviourConfig()`, about an hour) ships with barrax (`BUNDLED`): its record
and the two snapshots that `medium` and `expert` pick, trained by `train` on this project's 2-core machines and
written by `export_bundle`, with their SHA-256. `train` installs that bundle into the cache instead of training,
unless asked to retrain (`barrax data make --retrain-behaviour`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import equinox as eqx
import jax

from .._config import differing_fields
from .._errors import BarraxError
from ..envs import make_gym_system
from ..rl import sac, sac_gym
from ..runs import write_atomic
from ..tuning.svf_offline import D4RL_EXPERT_RETURN  # noqa: F401  (re-exported: reports compare with it)

MEDIUM_FRACTION = 1 / 3
BUNDLED = Path(__file__).parent / "behaviour_snapshots"
"""Shipped behaviour runs (record + the medium and expert snapshots), one directory per `run_dir` name."""
_RUN_NAME = re.compile(r"^(?P<system>.+)-sac-\d+-s\d+$")


def systems(bundled: Path = BUNDLED) -> tuple[str, ...]:
    """The systems with behaviour policies: those with a run shipped in `bundled` (a `behaviour.json` in a
    `<system>-sac-<steps>-s<seed>` directory), sorted. Why: adding a system's snapshots is all it takes to make its
    `medium`, `expert` and `mixed` datasets."""
    found = set()
    for run in Path(bundled).glob("*/behaviour.json"):
        match = _RUN_NAME.match(run.parent.name)
        if match:
            found.add(match["system"])
    return tuple(sorted(found))


SYSTEMS = systems()
"""The systems with shipped behaviour policies (`systems()`, read once at import)."""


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
    spec = make_gym_system(system)
    low, high = [-spec.action_high] * spec.action_dim, [spec.action_high] * spec.action_dim
    return sac.TanhGaussianActor(spec.obs_dim, low, high, cfg.sac_config(), key=jax.random.key(0))


def _cached(system: str, cfg: BehaviourConfig, root: Path, retrain: bool) -> dict | None:
    """The record of the complete run in the cache that `train` keeps, or None."""
    if not (run_dir(system, cfg, root) / "behaviour.json").exists():
        return None
    record = read(system, cfg, root)
    return record if record.get("complete") and not (retrain and "bundled" in record) else None


def source(system: str, cfg: BehaviourConfig, root: Path, retrain: bool = False) -> str:
    """Which run `train(system, cfg, root, retrain=retrain)` uses, in words."""
    record = _cached(system, cfg, root, retrain)
    if record is not None:
        return f"the cached run ({'shipped with barrax' if 'bundled' in record else 'trained here'})"
    if not retrain and bundled(system, cfg) is not None:
        return "the snapshots shipped with barrax (--retrain-behaviour trains them here)"
    return "training"


def train(system: str, cfg: BehaviourConfig, root: Path, progress=None, retrain: bool = False) -> Path:
    """The behaviour SAC of `system` under `root`, trained if it is not there yet; returns its directory.

    A run already in the cache is kept. Otherwise the shipped run of the same config (`BUNDLED`) is installed, unless
    `retrain`: then SAC trains here, also replacing an installed bundle."""
    _check_system(system)
    out = run_dir(system, cfg, root)
    if _cached(system, cfg, root, retrain) is not None:
        return out
    if not retrain and install_bundle(system, cfg, root):
        return out
    shutil.rmtree(out, ignore_errors=True)  # an unfinished earlier run (training restarts from scratch) or a bundle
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
        lambda: make_gym_system(system).make_gym(),
        cfg.sac_config(),
        cfg.loop_config(),
        cfg.seed,
        on_snapshot=on_snapshot,
        progress=progress,
    )
    record["complete"] = True
    write_atomic(out / "behaviour.json", json.dumps(record, indent=1))
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _shipped(system: str, cfg: BehaviourConfig) -> tuple[Path, dict] | None:
    src = BUNDLED / run_dir(system, cfg, Path()).name
    if not (src / "behaviour.json").is_file():
        return None
    try:
        record = json.loads((src / "behaviour.json").read_text())
    except json.JSONDecodeError as e:
        raise BarraxError(f"the shipped behaviour record {src / 'behaviour.json'} is corrupt ({e}); reinstall barrax") from None
    return None if differing_fields(BehaviourConfig, record.get("config", {}), cfg, str(src)) else (src, record)


def bundled(system: str, cfg: BehaviourConfig) -> Path | None:
    """The shipped run of `system` with exactly `cfg`, or None."""
    shipped = _shipped(system, cfg)
    return None if shipped is None else shipped[0]


def install_bundle(system: str, cfg: BehaviourConfig, root: Path) -> bool:
    """Copy the shipped run of `system` and `cfg` (if there is one) into the cache, checking every file's SHA-256;
    replaces an unfinished run there. False if nothing is shipped for this config."""
    shipped = _shipped(system, cfg)
    if shipped is None:
        return False
    src, record = shipped
    for name, digest in record["bundled"]["sha256"].items():
        if not (src / name).is_file() or _sha256(src / name) != digest:
            raise BarraxError(f"the shipped behaviour snapshot {src / name} is missing or corrupt; reinstall barrax")
    out = run_dir(system, cfg, root)
    tmp = out.with_name(f".{out.name}.installing")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    shutil.rmtree(out, ignore_errors=True)
    tmp.replace(out)
    return True


def export_bundle(system: str, cfg: BehaviourConfig, root: Path, dest: Path | None = None) -> Path:
    """Write the complete run of `system` under `root` as a shippable bundle in `dest`: its record (with the SHA-256
    of each kept file) and the snapshots that `medium` and `expert` pick; `dest` defaults to `BUNDLED`."""
    record = read(system, cfg, root)
    if not record.get("complete"):
        raise BarraxError(f"the behaviour run of {system} under {root} is not complete; train it first")
    src = run_dir(system, cfg, root)
    out = Path(BUNDLED if dest is None else dest) / src.name
    out.mkdir(parents=True, exist_ok=True)
    names = sorted({f"snap-{pick(record, kind)['steps']}.eqx" for kind in ("medium", "expert")})
    for name in names:
        shutil.copyfile(src / name, out / name)
    record = dict(record, bundled={"sha256": {n: _sha256(out / n) for n in names}})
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
