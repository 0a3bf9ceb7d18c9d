"""`svf-fig4`: SVF paper Fig. 4: the safety threshold R swept over {0, 0.1, ..., 1} x 1/(1 - gamma): filtered
episode length and filter passthrough of the CQL critic (mixed datasets), on the real system."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..report import tables  # noqa: E402
from ..runs import RunWriter  # noqa: E402
from ..svf import offline  # noqa: E402
from . import _svf_offline as common  # noqa: E402

NAME = "svf-fig4"
PRESETS = common.PRESETS
CELLS = [f"{s}/mixed" for s in common.SYSTEMS]
PAPER_FRACTIONS = tuple(round(0.1 * i, 1) for i in range(11))
FRACTIONS = tuple(sorted((*PAPER_FRACTIONS, 0.95, 0.97, 0.99)))
"""The paper's 0, 0.1, ..., 1, and the top of the presets' candidates (`offline.RECIPE`), where a calibrated
critic's filter starts to hold."""
EPISODES = 10
"""Filtered episodes per threshold and seed (the paper's 10)."""
# rl-cbf-2's `cql_safety_threshold.csv` (system and seed not recorded): fraction -> (length, passthrough)
ORIGINAL = dict(
    zip(
        PAPER_FRACTIONS,
        zip(
            (20.3, 372.1, 919.4, 975.0, 1000, 933.1, 1000, 1000, 1000, 1000, 1000),
            (1.0, 0.195, 0.073, 0.043, 0.0325, 0.031, 0.020, 0.016, 0.0088, 0.0038, 0.0),
        ),
    )
)
HEADERS = ["system", *[f"R = {f:g}" for f in FRACTIONS]]


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-fig4",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    root: Path | None = None,
    reuse: Path | str | None = None,
) -> Path:
    """Train CQL on each system's mixed dataset, sweep the threshold of every seed's filter, plot and report.

    With `reuse` (an `svf-table1` or `svf-fig3` report of the same preset, or a directory of its runs), the mixed CQL
    runs found there are copied into `out/runs/` and swept instead of being trained again."""
    p = common.check(preset, only, CELLS)
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    source = common.runs_source(reuse)
    sweeps: dict[str, list[list[dict]]] = {}
    reused: dict[str, list[int]] = {}
    chosen: dict[str, list[float]] = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for cell in common.selected(CELLS, only):
            system, kind = cell.split("/")
            cfg = common.cell_config(p, system, kind, "cql")
            cc = common.cell_critics(cfg, seed_list, w.path("runs"), f"{cell}/cql", progress, root, source)
            reused |= {cell: cc.reused_seeds} if cc.reused_seeds else {}
            sweeps[cell] = []
            chosen[cell] = cc.fractions
            for seed, critic in zip(seed_list, cc.final):
                rows = []
                for k, frac in enumerate(FRACTIONS):
                    ev = offline.evaluate(
                        cfg, critic, 40_000 + 100 * seed + k, episodes=EPISODES, threshold_fraction=frac, validity_states=0
                    )
                    f = ev["filtered"]
                    rows.append(
                        {"fraction": frac, "length": f["length_mean"], "passthrough": f["passthrough"], "falls": f["violations"]}
                    )
                sweeps[cell].append(rows)
        wall = time.perf_counter() - start
        results = {"preset": preset, "seeds": seed_list, "wall_time": wall, "sweeps": sweeps, "chosen": chosen, "reused": reused}
        w.json("results.json", results)
        figure(sweeps, w.path("figures/fig4_threshold_sweep.png"))
        w.text("report.md", report(preset, p, seed_list, sweeps, wall, common.reused_note(reused, source), chosen))
        return w.commit()


def _stats(rows_per_seed: list[list[dict]], key: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[r[key] for r in rows] for rows in rows_per_seed])
    return v.mean(axis=0), v.std(axis=0)


def figure(sweeps: dict, path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for cell, rows in sweeps.items():
        for ax, key in zip(axes, ("length", "passthrough")):
            m, s = _stats(rows, key)
            ax.errorbar(FRACTIONS, m, yerr=s, marker="o", capsize=3, label=cell.split("/")[0])
    axes[0].plot(PAPER_FRACTIONS, [ORIGINAL[f][0] for f in PAPER_FRACTIONS], "k--", lw=0.8, label="original code's CSV")
    axes[1].plot(PAPER_FRACTIONS, [ORIGINAL[f][1] for f in PAPER_FRACTIONS], "k--", lw=0.8, label="original code's CSV")
    axes[0].set_ylabel("safety-filtered episode length (steps)")
    axes[1].set_ylabel("filter passthrough")
    for ax in axes:
        ax.set_xlabel("threshold R x (1 - gamma)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def table_rows(sweeps: dict) -> list[list[str]]:
    rows = []
    for cell, per_seed in sweeps.items():
        ml, _ = _stats(per_seed, "length")
        mp, _ = _stats(per_seed, "passthrough")
        rows.append([cell.split("/")[0], *[f"{a:.0f} ({b:.3f})" for a, b in zip(ml, mp)]])
    rows.append(["original CSV", *[f"{ORIGINAL[f][0]:g} ({ORIGINAL[f][1]:g})" if f in ORIGINAL else "-" for f in FRACTIONS]])
    return rows


def report(preset: str, p, seeds: list[int], sweeps: dict, wall: float, reused: str = "", chosen: dict | None = None) -> str:
    cfg = common.cell_config(p, "hopper", "mixed", "cql")
    picks = "; ".join(f"{c.split('/')[0]} {', '.join(f'{f:g}' for f in fs)}" for c, fs in (chosen or {}).items())
    return f"""# SVF Fig. 4: the safety threshold trade-off (`{NAME}`, preset `{preset}`)

CQL on each system's `mixed` dataset ({cfg.learner.num_updates:,} updates, seeds {seeds}, {cfg.members} member(s)
each, Q their least, fallback `{cfg.fallback}`); the filter's threshold is R = fraction / (1 - gamma) for fraction in
{{0, 0.1, ..., 1}} (the paper's) and 0.95, 0.97, 0.99. Each cell: filtered episode length (passthrough in
brackets), mean over seeds of {EPISODES} episodes each on gymnasium's MuJoCo v5 system. The fractions the runs' own
selection chose (per seed): {picks or "-"}.
Wall time {wall:.0f} s.

{tables.markdown(HEADERS, table_rows(sweeps))}
![Fig. 4](figures/fig4_threshold_sweep.png)

The last row is rl-cbf-2's `plots/data/cql_safety_threshold.csv` (its system, seed and checkpoint are not recorded).

Per-seed runs are in `runs/`; the sweeps are in `results.json`.{reused}
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["sweeps"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
