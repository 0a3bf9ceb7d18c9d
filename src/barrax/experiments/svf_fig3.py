"""`svf-fig3`: SVF paper Fig. 3: validity vs safety-filtered episode length at 10 checkpoints over CQL training
(mixed datasets, Hopper and Walker2d), every point measured on the real system."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..report import tables  # noqa: E402
from ..runs import RunWriter  # noqa: E402
from ..svf import offline  # noqa: E402
from . import _svf_offline as common  # noqa: E402

NAME = "svf-fig3"
PRESETS = common.PRESETS
CELLS = [f"{s}/mixed" for s in common.SYSTEMS]
EPISODES = 10
"""Filtered episodes per checkpoint (the paper's 10)."""
HEADERS = ["system", "checkpoints", "validity range", "length range", "corr(validity, length)"]


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-fig3",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    root: Path | None = None,
    reuse: Path | str | None = None,
) -> Path:
    """Train CQL on each system's mixed dataset, evaluate every checkpoint of every seed, plot and report.

    With `reuse` (an `svf-table1` or `svf-fig4` report of the same preset, or a directory of its runs), the mixed CQL
    runs found there are copied into `out/runs/` and their checkpoints evaluated instead of being trained again."""
    p = common.check(preset, only, CELLS)
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    source = common.runs_source(reuse)
    points: dict[str, list[dict]] = {}
    cells, reused = {}, {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for cell in common.selected(CELLS, only):
            system, kind = cell.split("/")
            cfg = common.cell_config(p, system, kind, "cql")
            cc = common.cell_critics(cfg, seed_list, w.path("runs"), f"{cell}/cql", progress, root, source)
            cells[cell] = {"train_wall_time": cc.train_wall_time, "data": cc.data, "relabel": cc.relabel}
            reused |= {cell: cc.reused_seeds} if cc.reused_seeds else {}
            points[cell] = []
            sample = offline.calibration_sample(cfg, root)
            for seed, final, checkpoints, frac in zip(seed_list, cc.final, cc.checkpoints, cc.fractions):
                for j, (step, snapshot) in enumerate(checkpoints):
                    critic = replace(snapshot, actor=final.actor)  # one fallback for every checkpoint: the seed's choice
                    ev = offline.evaluate(
                        cfg, critic, 30_000 + 100 * seed + j, episodes=EPISODES, threshold_fraction=frac, validity_states=500
                    )
                    point = {
                        "seed": seed,
                        "update": step,
                        "threshold_fraction": frac,
                        "length": ev["filtered"]["length_mean"],
                        "passthrough": ev["filtered"]["passthrough"],
                        "validity": ev["validity"]["validity"],
                        "certified": ev["validity"]["certified"],
                    }
                    points[cell].append(point | offline.calibration(critic, sample))
        wall = time.perf_counter() - start
        w.json(
            "results.json",
            {"preset": preset, "seeds": seed_list, "wall_time": wall, "points": points, "cells": cells, "reused": reused},
        )
        figure(points, w.path("figures/fig3_validity_vs_length.png"))
        w.text("report.md", report(preset, p, seed_list, points, wall, common.reused_note(reused, source)))
        return w.commit()


def figure(points: dict, path: Path) -> Path:
    fig, axes = plt.subplots(1, len(points), figsize=(5 * len(points), 3.8), squeeze=False)
    for ax, (cell, pts) in zip(axes[0], points.items()):
        sc = ax.scatter([q["validity"] for q in pts], [q["length"] for q in pts], c=[q["update"] for q in pts], cmap="viridis")
        fig.colorbar(sc, ax=ax, label="CQL update")
        ax.set_xlabel("validity on filtered states")
        ax.set_ylabel("safety-filtered episode length (steps)")
        ax.set_title(cell.split("/")[0])
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def table_rows(points: dict) -> list[list[str]]:
    rows = []
    for cell, pts in points.items():
        v = np.array([q["validity"] for q in pts])
        n = np.array([q["length"] for q in pts])
        corr = float(np.corrcoef(v, n)[0, 1]) if len(pts) > 2 and v.std() > 0 and n.std() > 0 else float("nan")
        rows.append(
            [cell.split("/")[0], str(len(pts)), f"{v.min():.3f} - {v.max():.3f}", f"{n.min():.0f} - {n.max():.0f}", f"{corr:.2f}"]
        )
    return rows


def report(preset: str, p, seeds: list[int], points: dict, wall: float, reused: str = "") -> str:
    cfg = common.cell_config(p, "hopper", "mixed", "cql")
    every = cfg.learner.num_updates // cfg.checkpoints
    fractions = sorted({f"{q['threshold_fraction']:g}" for pts in points.values() for q in pts if "threshold_fraction" in q})
    return f"""# SVF Fig. 3: validity vs safety-filtered episode length over training (`{NAME}`, preset `{preset}`)

CQL on each system's `mixed` dataset ({cfg.learner.num_updates:,} updates, seeds {seeds} vmapped); the critic is saved
every {every:,} updates ({cfg.checkpoints} checkpoints per seed). Each checkpoint is evaluated on gymnasium's MuJoCo v5
system: {EPISODES} filtered episodes (random nominal, R = f / (1 - gamma) with each seed's final f: {", ".join(fractions) or "-"})
and validity (alpha {cfg.validity_alpha:g}) on 500 of their states. Every checkpoint's critic falls back on the seed's
selected fallback actor (the final run's), so the points differ by the critic alone. Wall time {wall:.0f} s.

{tables.markdown(HEADERS, table_rows(points))}
![Fig. 3](figures/fig3_validity_vs_length.png)

## Calibration: Q on the data's actions against their Monte-Carlo values

{cfg.algo.upper()} at each checkpoint on 4,000 transitions of the dataset: Q(data) is the critic on the data's own
actions, MC the discounted zero-one return of the row's own trajectory. On rows whose trajectory falls k steps later,
MC = (1 - gamma^k) / (1 - gamma) is the behaviour policy's exact value (the true failure time); on truncated rows it is
a lower bound. Means over seeds.

{tables.markdown(common.CALIBRATION_HEADERS, common.calibration_rows(points))}
Validity bounds the sup over actions from below with 9 candidate actions simulated from the saved MuJoCo state of
each filtered state, so it can only be too low. The paper plots the same two quantities for 10 checkpoints.

Runs of the final critics are in `runs/` (their `checkpoints/` hold the {cfg.checkpoints} critics); raw points in
`results.json`.{reused}
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["points"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
