"""What the offline SVF experiments share: their presets, and training + evaluating + saving one cell
(system x dataset x learner, all seeds vmapped) as loadable runs."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .. import sweep
from .._config import differing_fields, to_dict
from .._errors import BarraxError, unknown
from ..checkpoints import Checkpointing, config_diff, start_training
from ..methods import get
from ..report import tables
from ..runs import read_record
from ..svf import datasets, offline
from ..sweep import Executor

SYSTEMS = ("walker2d", "hopper")
PAPER_TABLE1 = {
    # (system, dataset): (filtered episode length, passthrough), paper Table I (10 episodes x 3 seeds)
    ("walker2d", "random"): ("89.3 ± 22.3", "0.000 ± 0.000"),
    ("walker2d", "medium"): ("951.9 ± 46.8", "0.061 ± 0.003"),
    ("walker2d", "expert"): ("1000 ± 0", "0.030 ± 0.003"),
    ("walker2d", "mixed"): ("993.6 ± 11.0", "0.029 ± 0.002"),
    ("hopper", "random"): ("451.5 ± 389.3", "0.000 ± 0.000"),
    ("hopper", "medium"): ("340.5 ± 10.0", "0.234 ± 0.037"),
    ("hopper", "expert"): ("550.0 ± 59.5", "0.287 ± 0.013"),
    ("hopper", "mixed"): ("337.5 ± 25.4", "0.344 ± 0.013"),
}


@dataclass(frozen=True)
class Preset:
    """An experiment budget: the offline preset (dataset size + updates), seeds and evaluation episodes."""

    offline: str
    seeds: int
    episodes: int


PRESETS = {"quick": Preset("quick", 3, 30), "standard": Preset("standard", 3, 30), "paper": Preset("paper", 3, 30)}


def check(preset: str, only: Sequence[str], cells: Sequence[str]) -> Preset:
    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    for c in only:
        if c not in cells and not any(cell.startswith(c + "/") or cell.endswith("/" + c) or f"/{c}/" in cell for cell in cells):
            raise unknown("cell", c, cells)
    return PRESETS[preset]


def selected(cells: Sequence[str], only: Sequence[str]) -> list[str]:
    """The cells named by `only` (a cell, or any of its `/`-separated parts), all if empty."""
    if not only:
        return list(cells)
    return [c for c in cells if any(o == c or o in c.split("/") for o in only)]


def cell_config(preset: Preset, system: str, dataset: str, algo: str, episodes: int | None = None) -> offline.OfflineConfig:
    cfg = get("svf-offline").config(preset.offline, system, dataset=dataset, algo=algo)
    return replace(cfg, eval_episodes=episodes or preset.episodes)


def train_cell(
    cfg: offline.OfflineConfig,
    seeds: list[int],
    runs_dir: Path,
    label: str,
    progress: Callable[[str, int, int], None] | None,
    root: Path | None = None,
    evaluate: bool = True,
    checkpointing: Checkpointing | None = None,
) -> dict:
    """Train all seeds of one cell (vmapped), evaluate each on the real system, save each as a run.

    With `checkpointing` (`cell_training`), the training is checkpointed there (and continued from there if it
    resumes), and its directory is removed once every run is written.

    Returns {"per_seed": [evaluation], "wall_time", "data", "relabel", "runs": [run paths relative to the report]}.

    Raises:
        BarraxError: what `offline.train` raises."""
    start = time.perf_counter()
    if checkpointing is not None:
        start_training(checkpointing, {"method": "svf-offline", "seeds": list(seeds), "config": to_dict(cfg)})
    res = offline.train(cfg, seeds, root, (lambda i, n: progress(label, i, n)) if progress else None, checkpointing)
    per_seed, runs = [], []
    for j, seed in enumerate(seeds):
        critic, ev = offline.finish(cfg, res, j) if evaluate else (res.critic(j), {})
        ev["train_wall_time"] = res.wall_time
        name = run_name(label, seed)
        offline.save(runs_dir / name, cfg, res, j, ev, overwrite=True, critic=critic)
        per_seed.append(ev)
        runs.append(f"{runs_dir.name}/{name}")
    if checkpointing is not None:
        shutil.rmtree(checkpointing.directory)  # every run is written: nothing is left to resume
    return {
        "per_seed": per_seed,
        "train_wall_time": res.wall_time,
        "wall_time": time.perf_counter() - start,
        "data": res.data_meta,
        "relabel": res.relabel,
        "runs": runs,
    }


def cell_training(cfg: offline.OfflineConfig, missing: list[int], runs_dir: Path, label: str) -> tuple[Checkpointing, list[int]]:
    """Where the cell `label` checkpoints its vmapped training (`runs_dir/NAME.training`, beside its runs), and the
    seeds to train for the `missing` ones: those of an unfinished training there if they include `missing` (it was
    stopped while its runs were being written), else `missing` (an unfinished training of other seeds starts over).

    Raises:
        BarraxError: the unfinished training there has another config, naming the differing fields."""
    directory = runs_dir / f"{label.replace('/', '-')}.training"
    try:
        saved = json.loads((directory / "run.json").read_text())
    except (OSError, ValueError):  # none (or a corrupt one, which starts over)
        return Checkpointing(directory), missing
    diff = config_diff(saved.get("config"), json.loads(json.dumps(to_dict(cfg))))
    if diff:
        raise BarraxError(
            f"{directory} holds the unfinished training of another config (saved -> now: {'; '.join(diff)}); "
            "resume with the same --preset or choose another --out"
        )
    seeds = saved.get("seeds")
    if isinstance(seeds, list) and set(missing) <= set(seeds):
        return Checkpointing(directory, resume=True), sorted(seeds)
    return Checkpointing(directory), missing


def run_name(label: str, seed: int) -> str:
    """The directory of one seed's run of the cell `label` (e.g. `hopper/mixed/cql`) under an experiment's `runs/`."""
    return f"{label.replace('/', '-')}-seed{seed}"


def checked_run(run_dir: Path, seed: int, cfg: offline.OfflineConfig, hint: str) -> dict:
    """The eval.json of `run_dir`, checked to be the svf-offline run of `seed` trained with exactly `cfg` (a field the
    stored config lacks counts with its default, as `barrax.load` restores it); another run is a BarraxError naming
    the fields that differ, followed by `hint`."""
    record = read_record(run_dir)
    if record.get("method") != "svf-offline" or record.get("seed") != seed:
        raise BarraxError(f"{run_dir} is not an svf-offline run of seed {seed} (method {record.get('method')!r})")
    diff = differing_fields(offline.OfflineConfig, record["config"], cfg, f"{run_dir}/config.json:config", complete=True)
    if diff:
        raise BarraxError(f"{run_dir} was trained with another config than this preset's (differs in {', '.join(diff)}); {hint}")
    try:
        return json.loads((run_dir / "eval.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BarraxError(f"{run_dir}/eval.json can't be read ({e}); delete the run to train it again") from None


def saved_seeds(cfg: offline.OfflineConfig, seeds: list[int], runs_dir: Path, label: str) -> dict[int, dict]:
    """{seed: the run's eval.json} of the cell's finished runs in `runs_dir` (by `run_name`), each `checked_run`.
    Runs of `barrax train svf-offline` with the preset's config count as well."""
    found = {}
    for seed in seeds:
        run_dir = runs_dir / run_name(label, seed)
        if not run_dir.is_dir():
            continue
        found[seed] = checked_run(run_dir, seed, cfg, "resume with the same --preset or choose another --out")
        if "filtered" not in found[seed].get("evaluation", {}):
            raise BarraxError(f"{run_dir} holds no filtered evaluation; delete it to train it again")
    return found


@dataclass
class CellCritics:
    """One cell's learners: `final[k]` and `checkpoints[k]` (update count, critic) are those of `seeds[k]`."""

    seeds: list[int]
    final: list[offline.OfflineCritic]
    checkpoints: list[list[tuple[int, offline.OfflineCritic]]]
    fractions: list[float]
    """Each seed's threshold fraction: its selection's (`offline.select`), or the config's."""
    train_wall_time: float
    data: dict
    relabel: dict
    reused_seeds: list[int]


def cell_critics(
    cfg: offline.OfflineConfig,
    seeds: list[int],
    runs_dir: Path,
    label: str,
    progress: Callable[[str, int, int], None] | None,
    root: Path | None = None,
    source: Path | None = None,
) -> CellCritics:
    """Every seed's run of the cell saved in `runs_dir`, and its critics: copied from `source` (an earlier report's
    `runs/`; each run `checked_run` against `cfg`) for the seeds it has, trained here (vmapped) for the others."""
    by_seed, saved_times, first = {}, set(), {}
    for seed in seeds if source is not None else []:
        assert source is not None  # the loop runs only with a source
        name = run_name(label, seed)
        if not (source / name).is_dir():
            continue
        record = checked_run(source / name, seed, cfg, f"--reuse takes runs of the same --preset, not those in {source}")
        run_dir = Path(shutil.copytree(source / name, runs_dir / name))
        first = first or record
        # seeds trained together (vmapped) each saved that one training's time: count it once
        saved_times.add(record.get("evaluation", {}).get("train_wall_time", 0.0))
        run = offline.restore(run_dir, read_record(run_dir))
        by_seed[seed] = (run.critic, offline.load_checkpoints(run_dir, cfg), run.config.threshold_fraction)
    reused = list(by_seed)
    missing = [s for s in seeds if s not in by_seed]
    fresh = None
    if missing:
        fresh = offline.train(cfg, missing, root, progress=(lambda i, n: progress(label, i, n)) if progress else None)
        for j, seed in enumerate(missing):
            critic, chosen = offline.select(cfg, fresh, j)
            ev = {"train_wall_time": fresh.wall_time, "selection": chosen}
            offline.save(runs_dir / run_name(label, seed), cfg, fresh, j, ev, overwrite=True, critic=critic)
            checkpoints = [fresh.checkpoint(j, c) for c in range(len(fresh.checkpoints))]
            by_seed[seed] = (critic, checkpoints, chosen["threshold_fraction"])
    return CellCritics(
        seeds=list(seeds),
        final=[by_seed[s][0] for s in seeds],
        checkpoints=[by_seed[s][1] for s in seeds],
        fractions=[by_seed[s][2] for s in seeds],
        train_wall_time=sum(saved_times) + (fresh.wall_time if fresh else 0.0),
        data=fresh.data_meta if fresh else first.get("data", {}),
        relabel=fresh.relabel if fresh else first.get("relabel", {}),
        reused_seeds=reused,
    )


def runs_source(reuse: Path | str | None) -> Path | None:
    """The runs directory behind `--reuse`: an experiment report's `runs/`, or `reuse` itself if it has none."""
    if reuse is None:
        return None
    reuse = Path(reuse)
    runs = reuse / "runs" if (reuse / "runs").is_dir() else reuse
    if not runs.is_dir():
        raise BarraxError(f"reuse: {reuse} is not a directory of svf-offline runs (an svf-table1 report, say)")
    if not any(_is_offline_run(d) for d in runs.iterdir()):
        raise BarraxError(
            f"reuse: {reuse} holds no svf-offline run (run directories such as {run_name('hopper/mixed/cql', 0)}, as in an "
            "svf-table1 report's runs/), so nothing would be reused; give such a report, or leave out --reuse to train all"
        )
    return runs


def _is_offline_run(path: Path) -> bool:
    try:
        return path.is_dir() and read_record(path)["method"] == "svf-offline"
    except BarraxError:
        return False


def resume_cell(
    cfg: offline.OfflineConfig,
    seeds: list[int],
    runs_dir: Path,
    label: str,
    progress: Callable[[str, int, int], None] | None,
    root: Path | None = None,
) -> dict:
    """`train_cell` for the seeds without a finished run in `runs_dir` only, checkpointed (`cell_training`): an
    interrupted cell continues from its newest checkpoint. Returns the cell (as `train_cell` does) over all `seeds`,
    the finished runs' saved evaluations included; wall times add the saved runs' training times.

    Raises:
        BarraxError: a finished run or an unfinished training of another config in `runs_dir`."""
    saved = saved_seeds(cfg, seeds, runs_dir, label)
    missing = [s for s in seeds if s not in saved]
    fresh, trained = None, []
    if missing:
        spec, trained = cell_training(cfg, missing, runs_dir, label)
        saved = {s: ev for s, ev in saved.items() if s not in trained}  # made again, identically, with the others
        fresh = train_cell(cfg, trained, runs_dir, label, progress, root, checkpointing=spec)
    by_seed = {s: saved[s]["evaluation"] for s in saved}
    if fresh is not None:
        by_seed |= dict(zip(trained, fresh["per_seed"]))
    first = saved[min(saved)] if saved else {}
    # seeds trained together (vmapped) each saved that one training's time: count it once
    saved_train = sum({saved[s]["evaluation"].get("train_wall_time", 0.0) for s in saved})
    return {
        "per_seed": [by_seed[s] for s in seeds],
        "train_wall_time": saved_train + (fresh["train_wall_time"] if fresh else 0.0),
        "wall_time": saved_train + (fresh["wall_time"] if fresh else 0.0),
        "data": fresh["data"] if fresh else first.get("data", {}),
        "relabel": fresh["relabel"] if fresh else first.get("relabel", {}),
        "runs": [f"{runs_dir.name}/{run_name(label, s)}" for s in seeds],
        "reused_seeds": sorted(saved),
    }


def train_on(
    executor: Executor, preset: Preset, cells: Sequence[str], algo: str, seeds: list[int], runs_dir: Path, root: Path | None
) -> None:
    """Train the seeds of `cells` that have no finished run in `runs_dir` as Ray tasks (`barrax.sweep.execute`), each
    an svf-offline run at `run_name`, recorded in `runs_dir/../cells.json`.

    Raises:
        BarraxError: a finished run of another config, Ray unreachable, or a run that failed every attempt."""
    jobs = []
    for cell in cells:
        system, kind = cell.split("/")
        cfg = cell_config(preset, system, kind, algo)
        done = saved_seeds(cfg, seeds, runs_dir, f"{cell}/{algo}")
        for seed in seeds:
            name = run_name(f"{cell}/{algo}", seed)
            if seed not in done:
                jobs.append(sweep.Cell(name, system, seed, (("kind", kind),), cfg, runs_dir / name))
    path = runs_dir.parent / "cells.json"
    grid = {"cells": list(cells), "algo": algo, "seeds": seeds}
    states = sweep.execute(get("svf-offline"), jobs, path, executor, grid, {"root": root})
    sweep.failures(states, path)


def reused_note(reused: dict[str, list[int]], source: Path | None, what: str = "runs") -> str:
    """The report's line on the cells whose runs came from `source` (`{cell: seeds}`); empty if none did."""
    if not reused:
        return ""
    cells = ", ".join(f"{c} (seeds {s})" for c, s in reused.items())
    return f"\n\nReused, not trained here ({what} from `{source}`): {cells}."


def lengths(cell: dict) -> list[float]:
    return [ev["filtered"]["length_mean"] for ev in cell["per_seed"]]


def passthrough(cell: dict) -> list[float]:
    return [ev["filtered"]["passthrough"] for ev in cell["per_seed"]]


def validity(cell: dict) -> list[float]:
    return [ev["validity"]["validity"] for ev in cell["per_seed"] if "validity" in ev]


def certified(cell: dict) -> list[float]:
    return [ev["validity"]["certified"] for ev in cell["per_seed"] if "validity" in ev]


def recipe(cfg) -> str:
    """The filter's recipe as the config makes it: critic, ensemble, fallback and threshold selection."""
    learner = cfg.learner
    nets = "x".join(map(str, learner.critic_hidden))
    if cfg.algo == "cql":
        nets += f", {learner.n_actions} sampled actions per CQL term"
    calibration = []
    if learner.mc_lower_bound:
        calibration.append("Bellman targets raised to the data's Monte-Carlo return (`mc_lower_bound`)")
    if getattr(learner, "calibrated", False):  # CQL's only
        calibration.append("the CQL penalty calibrated to it (Cal-QL, `calibrated`)")
    fallback = {
        "actor": "the first member's actor",
        "target": "the first member's target actor",
        "select": f"of every member's actor{' and target actor' if cfg.algo == 'td3bc' else ''}{_beside(cfg)}, the one "
        f"lasting longest alone over {cfg.selection_episodes} selection episodes",
    }[cfg.fallback]
    if cfg.threshold_fractions:
        threshold = (
            f"R = f / (1 - gamma) with f chosen per seed among {', '.join(f'{f:g}' for f in cfg.threshold_fractions)} on "
            f"{cfg.selection_episodes} filtered selection episodes (the smallest f with no fall among those passing some "
            "action, else the longest-lasting)"
        )
    else:
        threshold = f"R = {cfg.threshold_fraction:g} / (1 - gamma) = {cfg.threshold:g}"
    return (
        f"Critic: {cfg.algo.upper()}, {learner.num_updates:,} updates, critics {nets}, bounded to [0, 1/(1 - gamma)]"
        + (f"; {' and '.join(calibration)}" if calibration else "")
        + f". Ensemble: {cfg.members} member{'s' if cfg.members > 1 else ''} per seed, trained vmapped in one program, "
        f"Q = their least. Fallback: {fallback}. Threshold: {threshold}. Selection episodes use reset seeds no "
        "evaluation episode uses; their real steps are in `results.json` (`selection.steps`)."
    )


def learner_name(algo: str) -> str:
    """A learner as the reports name it: CQL, TD3+BC."""
    return algo.upper().replace("TD3BC", "TD3+BC")


def _beside(cfg) -> str:
    """The recipe's words for the fallback learners trained beside the critic, if any."""
    others = [f"{getattr(cfg, a).num_updates:,}-update {learner_name(a)}" for a in cfg.others]
    if not others:
        return ""
    return f" and those of a {' and a '.join(others)} trained beside each member (its actor and target actor)"


CALIBRATION_HEADERS = [
    "cell",
    "update",
    "Q(data)",
    "MC",
    "Q - MC (falling rows)",
    "Q < MC - 1 (falling rows)",
    "Q - MC (truncated rows)",
    "passthrough",
    "length",
]


CALIBRATION_KEYS = ("q", "mc", "q_minus_mc_falls", "below_mc_falls", "q_minus_mc_truncated", "passthrough", "length")


def calibration_rows(points: dict, every: int = 1) -> list[list[str]]:
    """Per cell and checkpoint (the first, every `every`-th and the last; means over seeds): Q of the data's actions against
    their Monte-Carlo values (`offline.calibration`), and, where the points have them, what the filter did there."""
    rows = []
    for cell, pts in points.items():
        updates = sorted({q["update"] for q in pts})
        for update in [u for k, u in enumerate(updates) if k in (0, len(updates) - 1) or k % every == every - 1]:
            at = [q for q in pts if q["update"] == update]
            m = {k: float(np.mean([q.get(k, np.nan) for q in at])) for k in CALIBRATION_KEYS}
            rows.append(
                [
                    cell,
                    f"{update:,}",
                    f"{m['q']:.1f}",
                    f"{m['mc']:.1f}",
                    f"{m['q_minus_mc_falls']:+.1f}",
                    f"{m['below_mc_falls']:.2f}",
                    f"{m['q_minus_mc_truncated']:+.1f}",
                    "-" if np.isnan(m["passthrough"]) else f"{m['passthrough']:.3f}",
                    "-" if np.isnan(m["length"]) else f"{m['length']:.0f}",
                ]
            )
    return rows


def calibration_over_training(cfg: offline.OfflineConfig, run_dirs: Sequence[Path], root: Path | None = None) -> list[dict]:
    """`offline.calibration` of every saved checkpoint of every run (its `seed` and `update` added), on one sample of
    the cell's dataset."""
    sample = offline.calibration_sample(cfg, root)
    points = []
    for run_dir in run_dirs:
        seed = read_record(run_dir)["seed"]
        for update, critic in offline.load_checkpoints(run_dir, cfg):
            points.append({"seed": seed, "update": update, **offline.calibration(critic, sample)})
    return points


def behaviour_section(preset: Preset, systems: Sequence[str], root: Path | None = None) -> str:
    """The behaviour policies' measured returns next to D4RL's expert references."""
    rows = []
    for system in systems:
        try:
            b = datasets.behaviour_returns(system, preset.offline, root)
        except BarraxError as e:
            rows.append([system, "-", "-", "-", str(e)])
            continue
        m, x = b["medium"], b["expert"]
        rows.append(
            [
                system,
                f"{m['return']:.0f} ± {m['return_std']:.0f} (step {m['steps']:,})",
                f"{x['return']:.0f} ± {x['return_std']:.0f} (step {x['steps']:,})",
                f"{b['d4rl_expert']:.0f}",
                f"{b['counts'].get('train_steps', 0):,} real steps, {b['counts'].get('wall_s', 0):.0f} s ({b['source']})",
            ]
        )
    return (
        "## Behaviour policies\n\nbarrax's SAC on gymnasium's MuJoCo v5 systems (falls terminate), evaluated with "
        "its deterministic action over 5 episodes at each snapshot; `expert` = the best snapshot, `medium` = the snapshot "
        "closest to a third of it. Datasets use the sampled (stochastic) actions.\n\n"
        + tables.markdown(["system", "medium return", "expert return", "D4RL expert reference", "training"], rows)
    )


def data_section(cells: dict) -> str:
    rows = []
    for label, c in cells.items():
        d, r = c["data"], c["relabel"]
        rows.append(
            [
                label,
                d.get("dataset_id", "-"),
                f"{r.get('kept', '-'):,}" if isinstance(r.get("kept"), int) else str(r.get("kept", "-")),
                str(r.get("unsafe_entries", r.get("unsafe", "-"))),
                f"{d.get('dataset_return_mean', float('nan')):.0f}" if "dataset_return_mean" in d else "-",
            ]
        )
    return "## Datasets\n\n" + tables.markdown(
        ["cell", "dataset", "transitions", "falls (unsafe entries)", "mean episode return"], rows
    )
