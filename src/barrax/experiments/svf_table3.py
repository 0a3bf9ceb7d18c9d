"""`svf-table3`: SVF paper Table III: safety-filtered episode length of CQL vs TD3+BC critics, same datasets,
same bounded zero-one critics, same filter."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from ..report import tables
from ..runs import RunWriter
from ..svf import datasets
from . import _svf_offline as common

NAME = "svf-table3"
PRESETS = common.PRESETS
ALGOS = ("cql", "td3bc")
CELLS = [f"{s}/{d}" for s in common.SYSTEMS for d in datasets.KINDS]
PAPER = {  # paper Table III: (CQL, TD3+BC) filtered episode length
    ("walker2d", "random"): ("89.3 ± 22.3", "87.9 ± 30.7"),
    ("walker2d", "medium"): ("951.9 ± 46.8", "31.0 ± 13.1"),
    ("walker2d", "expert"): ("1000 ± 0", "128.1 ± 16.4"),
    ("walker2d", "mixed"): ("993.6 ± 11.0", "144.3 ± 71.7"),
    ("hopper", "random"): ("451.5 ± 389.3", "333.5 ± 119.2"),
    ("hopper", "medium"): ("340.5 ± 10.0", "204.2 ± 43.8"),
    ("hopper", "expert"): ("550.0 ± 59.5", "56.0 ± 36.3"),
    ("hopper", "mixed"): ("337.5 ± 25.4", "210.4 ± 32.7"),
}
HEADERS = [
    "system",
    "dataset",
    "CQL length",
    "TD3+BC length",
    "CQL passthrough",
    "TD3+BC passthrough",
    "paper CQL",
    "paper TD3+BC",
]


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-table3",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    root: Path | None = None,
    reuse: Path | str | None = None,
) -> Path:
    """Train CQL and TD3+BC on every cell (or those in `only`), evaluate both filters on the real system, report.

    With `reuse` (an `svf-table1` or `svf-table3` report directory, or a directory of runs), the runs of either
    learner found there with this preset's config are copied into `out/runs/` with their saved evaluations instead of
    being trained again (the others are trained); a run there of another config is a BarraxError naming what
    differs."""
    p = common.check(preset, only, CELLS)
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    source = common.runs_source(reuse)
    cells: dict[str, dict] = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for cell in common.selected(CELLS, only):
            system, kind = cell.split("/")
            for algo in ALGOS:
                cfg, label = common.cell_config(p, system, kind, algo), f"{cell}/{algo}"
                if source is not None:
                    for seed in seed_list:
                        name = common.run_name(label, seed)
                        if (source / name).is_dir():
                            shutil.copytree(source / name, w.path("runs") / name)
                    cells[label] = common.resume_cell(cfg, seed_list, w.path("runs"), label, progress, root)
                else:
                    cells[label] = common.train_cell(cfg, seed_list, w.path("runs"), label, progress, root)
        wall = time.perf_counter() - start
        reused = {c: v["reused_seeds"] for c, v in cells.items() if v.get("reused_seeds")}
        w.json("results.json", {"preset": preset, "seeds": seed_list, "wall_time": wall, "cells": cells, "reused": reused})
        w.text("report.md", report(preset, p, seed_list, cells, wall, source))
        return w.commit()


def table_rows(cells: dict) -> list[list[str]]:
    ms = tables.mean_std
    rows = []
    for cell in dict.fromkeys(c.rsplit("/", 1)[0] for c in cells):
        system, kind = cell.split("/")
        c, t = cells.get(f"{cell}/cql"), cells.get(f"{cell}/td3bc")
        rows.append(
            [
                system,
                kind,
                ms(common.lengths(c)) if c else "-",
                ms(common.lengths(t)) if t else "-",
                ms(common.passthrough(c), 3) if c else "-",
                ms(common.passthrough(t), 3) if t else "-",
                *PAPER.get((system, kind), ("-", "-")),
            ]
        )
    return rows


def report(preset: str, p, seeds: list[int], cells: dict, wall: float, source: Path | None = None) -> str:
    cfg = common.cell_config(p, "hopper", "mixed", "cql")
    n_td3bc = common.cell_config(p, "hopper", "mixed", "td3bc").learner.num_updates
    reused = {c: v["reused_seeds"] for c, v in cells.items() if v.get("reused_seeds")}
    note = common.reused_note(reused, source, "runs and saved evaluations")
    return f"""# SVF Table III: CQL vs TD3+BC safety filters (`{NAME}`, preset `{preset}`)

Both learners train bounded critics (Q in [0, 1/(1 - gamma)]) on the same zero-one relabelled datasets, CQL for
{cfg.learner.num_updates:,} updates and TD3+BC for {n_td3bc:,}, seeds {seeds} vmapped; the filter is made the same way
for both (random nominal action unless Q(x, a) < R, then the fallback actor's action), with the same recipe:

- CQL: {common.recipe(cfg)}
- TD3+BC: {common.recipe(common.cell_config(p, "hopper", "mixed", "td3bc"))}

Measured on gymnasium's MuJoCo v5 systems, {p.episodes} held-out episodes per seed, T = 1000, mean ± std over the
seeds' means. Wall time {wall:.0f} s.{note}

{tables.markdown(HEADERS, table_rows(cells))}
The paper's claim to check: CQL's conservatism (pushing down Q of out-of-distribution actions) is what makes the
critic a usable CBF; TD3+BC's behaviour-cloning term regularises the actor, not the critic.

## Deviations from the paper

- TD3+BC is CORL's (alpha 2.5, policy noise 0.2, clip 0.5, delay 2) with the same sigmoid-bounded critics as CQL.
- The datasets are those of `svf-table1` at this preset (see its report). The paper trains both for 1M updates
  (the `paper` preset); below it, TD3+BC gets more updates than CQL for about the same wall time, its update being
  about 8x cheaper (`offline.UPDATES`).{_shared_fallbacks(cfg)}

Per-seed runs are in `runs/`; raw numbers in `results.json`.
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["cells"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]


def _shared_fallbacks(cfg) -> str:
    """Where the CQL filter's fallback candidates include TD3+BC's actors (`fallback_learners`), say so."""
    if "td3bc" not in cfg.others:
        return ""
    return (
        "\n- The CQL filter's fallback candidates include the actors of a TD3+BC trained beside it, configured as the\n"
        "  TD3+BC row's (same keys, data and number of updates; its updates run in the critic's chunks, so the batches\n"
        "  differ), so both filters can fall back on like actors and the rows differ mostly by their critic."
    )
