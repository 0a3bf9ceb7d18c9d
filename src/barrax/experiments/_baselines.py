"""The baselines' cells in the papers' experiments: train (or keep) each baseline run, and summarise it.

A cell is (system, method); its seeds are trained together, vmapped in one program (`Baseline.train_runs`), into
`runs/<system>-<method>-seed<s>` of the experiment's output. With `reuse` a finished run there is kept (checked to
hold the config the preset gives now) and the group's training state is checkpointed in `runs/.<system>-<method>`,
so an interrupted experiment continues where it stopped.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from .._config import differing_fields, to_dict
from .._errors import BarraxError
from ..checkpoints import Checkpointing
from ..methods import get
from ..runs import RunWriter, read_metrics, read_record


def _checked(run_dir: Path, method: str, config) -> None:
    """A kept run must be of `method` with exactly `config`. Raises BarraxError naming the differing fields."""
    record = read_record(run_dir)
    if record.get("method") != method:
        raise BarraxError(f"{run_dir} is a {record.get('method')!r} run, not {method!r}; choose another --out")
    diff = differing_fields(type(config), record.get("config"), config, f"{run_dir}/config.json:config", complete=True)
    if diff:
        raise BarraxError(f"{run_dir} was trained with another config (differs in {', '.join(diff)}); choose another --out")


def train_cell(
    w: RunWriter,
    method: str,
    env: str,
    seeds: Sequence[int],
    preset: str,
    reuse: bool = False,
    progress: Callable[[int, int], None] | None = None,
    **changes,
) -> dict[str, dict]:
    """Train `method` on `env` for `seeds` (vmapped) at `preset` (with `changes` to its config) into `w`'s `runs/`;
    returns {slug: summary} (see `summary`).

    Raises:
        BarraxError: an invalid config, a kept run of another config, or the learner's own errors."""
    m = get(method)
    config = m.config(preset, env, **changes)
    slugs = [f"{env}-{method}-seed{s}" for s in seeds]
    outs = [w.path(f"runs/{slug}") for slug in slugs]
    for out in outs:
        if reuse and (out / "config.json").is_file():
            _checked(out, method, config)
    todo = [s for s, out in zip(seeds, outs) if not (out / "config.json").is_file()]
    checkpointing = Checkpointing.of(w.path(f"runs/.{env}-{method}"), resume=True) if reuse else None
    start = time.perf_counter()
    m.module.train_runs(config, list(seeds), outs, checkpointing=checkpointing, progress=progress)
    wall = (time.perf_counter() - start) / max(len(todo), 1)  # the seeds share one program: its time split evenly
    return {
        slug: dict(summary(out, env, method, seed), wall_time=wall if seed in todo else None)
        for slug, out, seed in zip(slugs, outs, seeds)
    }


def summary(run_dir: Path, env: str, method: str, seed: int) -> dict:
    """A baseline run's line in an experiment's `results.json`: its evaluation, counts and training curve (per chunk:
    real steps, cumulative unsafe episodes and the return: of the learner's evaluation episodes where it runs them,
    RecoveryRL and SQRL; else of the chunk's training episodes, which on-policy learners take with the current policy)."""
    ev = json.loads((Path(run_dir) / "eval.json").read_text())
    rows = read_metrics(run_dir)
    key = "eval_return" if any("eval_return" in r for r in rows) else "episode_return"  # on-policy: the training episodes
    curve = [
        {"real_steps": r["real_steps"], "violations": r["unsafe_episodes"], "eval_return": r[key]}
        for r in rows
        if math.isfinite(r.get(key, math.nan))
    ]
    return {
        "system": env,
        "task": env,
        "method": method,
        "setting": method,
        "variant": method,
        "seed": seed,
        **ev,
        "curve": curve,
    }


def config_record(method: str, preset: str, env: str, **changes) -> dict:
    """The config a cell's runs get (the preset with `changes`), as JSON (for the experiment's report)."""
    return to_dict(get(method).config(preset, env, **changes))


__all__ = ["config_record", "summary", "train_cell"]
