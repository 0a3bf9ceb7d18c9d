"""`svf-table1`: SVF paper Table I: safety-filtered episode length and filter passthrough of CQL critics trained on
the zero-one relabelled Hopper and Walker2d datasets (random, medium, expert, mixed), 3 seeds each."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .._errors import BarraxError  # noqa: E402
from ..report import tables  # noqa: E402
from ..runs import InPlaceWriter, RunWriter  # noqa: E402
from ..svf import datasets  # noqa: E402
from ..sweep import Executor
from . import _svf_offline as common  # noqa: E402

NAME = "svf-table1"
PRESETS = common.PRESETS
ALGO = "cql"
CELLS = [f"{s}/{d}" for s in common.SYSTEMS for d in datasets.KINDS]
HEADERS = [
    "system",
    "dataset",
    "filtered length",
    "% reaching 1000",
    "passthrough",
    "validity (certified share)",
    "fallback alone",
    "R x (1 - gamma)",
    "paper length",
    "paper passthrough",
]
TARGET_990 = {("walker2d", "medium"), ("walker2d", "expert"), ("walker2d", "mixed"), ("hopper", "expert")}
"""The cells whose `standard` target is at least 990 steps (issue 48), besides the paper's length and passthrough."""
BARS = {
    "quick": "quick: passthrough > 0 and longer than the fallback alone",
    "standard": "the paper's length and passthrough; 990 steps on walker2d medium/expert/mixed and hopper expert",
}


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-table1",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    root: Path | None = None,
    algo: str = ALGO,
    resume: bool = False,
    executor: Executor | None = None,
) -> Path:
    """Train and evaluate every cell (or those in `only`: a system, a dataset kind, or `system/kind`), report.

    With `resume`, `out` may exist: a seed whose run is already in `out/runs/` (same config, e.g. from an
    interrupted invocation or from `barrax train svf-offline --out out/runs/SYSTEM-KIND-ALGO-seedN`) is reused, the
    others are trained and each written as soon as its cell finishes; the report covers the selected cells. A cell's
    training is then checkpointed beside its runs (`out/runs/SYSTEM-KIND-ALGO.training`, every minute), so an
    interrupted invocation's unfinished cell continues from its newest checkpoint.

    With `executor` (`barrax.sweep.Executor`), the seeds' runs are trained first as Ray tasks (one per seed, or one
    per cell with `vmap_seeds`), retried and resumed from their checkpoints, then reported as reused runs are."""
    p = common.check(preset, only, CELLS)
    if resume and overwrite:
        raise BarraxError("resume keeps the runs in out and overwrite replaces them: pass one of the two")
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    cells = {}
    with InPlaceWriter(out) if resume else RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        if executor is not None:
            common.train_on(executor, p, common.selected(CELLS, only), algo, seed_list, w.path("runs"), root)
        for cell in common.selected(CELLS, only):
            system, kind = cell.split("/")
            cfg = common.cell_config(p, system, kind, algo)
            train = common.resume_cell if resume or executor is not None else common.train_cell
            cells[cell] = train(cfg, seed_list, w.path("runs"), f"{cell}/{algo}", progress, root)
        calibration = {}
        for cell in cells:
            runs = [w.path("runs") / common.run_name(f"{cell}/{algo}", s) for s in seed_list]
            system, kind = cell.split("/")
            cfg = common.cell_config(p, system, kind, algo)
            calibration[cell] = common.calibration_over_training(cfg, runs, root)
        wall = time.perf_counter() - start
        results = {"preset": preset, "algo": algo, "seeds": seed_list, "wall_time": wall, "cells": cells}
        w.json("results.json", results | {"calibration": calibration})
        figure(cells, w.path("figures/table1.png"))
        systems = sorted({c.split("/")[0] for c in cells})
        w.text("report.md", report(preset, p, algo, seed_list, cells, wall, systems, root, calibration))
        return w.commit()


def table_rows(cells: dict) -> list[list[str]]:
    ms = tables.mean_std
    rows = []
    for cell, c in cells.items():
        system, kind = cell.split("/")
        full = [100 * ev["filtered"]["full_length_fraction"] for ev in c["per_seed"]]
        paper = common.PAPER_TABLE1.get((system, kind), ("-", "-"))
        valid, certified = common.validity(c), common.certified(c)
        validity = f"{ms(valid, 3)} ({ms(certified, 3)})" if valid else "-"
        alone = [ev["actor"]["length_mean"] for ev in c["per_seed"] if "actor" in ev]
        fractions = sorted({f"{ev.get('threshold_fraction', 0.5):g}" for ev in c["per_seed"]}, key=float)
        rows.append(
            [
                system,
                kind,
                ms(common.lengths(c)),
                ms(full),
                ms(common.passthrough(c), 3),
                validity,
                ms(alone) if alone else "-",
                ", ".join(fractions),
                *paper,
            ]
        )
    return rows


def check_rows(cells: dict, preset: str) -> list[list[str]]:
    """Per cell, the issue's bar for `preset`: at `quick`, some passthrough and longer than the fallback alone (every
    seed; seeds whose filter and fallback alone both last every episode to T, where longer cannot be, are counted
    apart); at `standard` and `paper`, the paper's length and passthrough (the seeds' means), and 990 steps where
    `TARGET_990` asks for it."""
    rows = []
    for cell, c in cells.items():
        system, kind = cell.split("/")
        lengths, passes = common.lengths(c), common.passthrough(c)
        alone = [ev.get("actor", {}).get("length_mean", float("inf")) for ev in c["per_seed"]]
        horizon = [ev["filtered"].get("horizon") or float("inf") for ev in c["per_seed"]]
        live = sum(p > 0 and n > a for p, n, a in zip(passes, lengths, alone))
        capped = sum(p > 0 and n >= t and a >= t for p, n, a, t in zip(passes, lengths, alone, horizon))
        quick = f"{live} of {len(lengths)} seeds" + (f" (and {capped} at T, as their fallback alone)" if capped else "")
        length, passthrough = (float(np.mean(lengths)), float(np.mean(passes)))
        paper_len, paper_pass = (float(v.split(" ")[0]) for v in common.PAPER_TABLE1[(system, kind)])
        bar = max(paper_len, 990.0) if (system, kind) in TARGET_990 else paper_len
        met = length >= bar and passthrough >= paper_pass
        standard = f"{'met' if met else 'missed'}: {length:.1f} vs {bar:g} steps, {passthrough:.3f} vs {paper_pass:g}"
        rows.append([system, kind, quick if preset == "quick" else standard])
    return rows


def figure(cells: dict, path: Path) -> Path:
    """Filtered episode length (per-seed means) and passthrough per cell."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    labels = list(cells)
    for i, cell in enumerate(labels):
        axes[0].scatter([i] * len(common.lengths(cells[cell])), common.lengths(cells[cell]), color="C0")
        axes[1].scatter([i] * len(common.passthrough(cells[cell])), common.passthrough(cells[cell]), color="C1")
    for ax, name in zip(axes, ("safety-filtered episode length (steps)", "filter passthrough")):
        ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].axhline(1000, color="k", lw=0.8, ls="--")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _reused(cells: dict) -> str:
    """What a resumed report took over from earlier invocations (their runs' training time is not in its wall time)."""
    runs = sum(len(c.get("reused_seeds", [])) for c in cells.values())
    return f" for what it trained and evaluated (runs reused from earlier invocations: {runs})" if runs else ""


def report(
    preset: str, p, algo: str, seeds: list[int], cells: dict, wall: float, systems, root, calibration: dict | None = None
) -> str:
    cfg = common.cell_config(p, systems[0] if systems else "hopper", "mixed", algo)
    steps = sum(ev.get("selection", {}).get("steps", 0) for c in cells.values() for ev in c["per_seed"])
    bar = BARS["quick" if preset == "quick" else "standard"]
    return f"""# SVF Table I: CQL safety filters from offline MuJoCo data (`{NAME}`, preset `{preset}`)

Reproduces Table I of `safe-value-functions.md` (Section V-A): each cell trains critics on the zero-one relabelled
dataset, seeds {seeds} vmapped in one jitted scan; the filter keeps a uniformly random action a unless Q(x, a) < R,
then takes the fallback actor's action.

{common.recipe(cfg)}

Every number is measured on gymnasium's MuJoCo v5 system: {p.episodes} held-out filtered episodes per seed (the paper:
10), T = 1000; mean ± std over the seeds' means. "fallback alone": the fallback actor without the filter, {p.episodes}
episodes from other starts. Validity: the share of {cfg.validity_states} filtered states meeting the CBF conditions
with alpha = {cfg.validity_alpha:g} (the sup over actions bounded below by 9 candidate actions simulated from the saved
MuJoCo state, so it can only be too low); the certified share (h >= 0) next to it, so that a filter certifying nothing
(validity 1 by default) shows as such. Real steps of all selection episodes: {steps:,}. Wall time {wall:.0f} s on this
machine{_reused(cells)}.

{tables.markdown(HEADERS, table_rows(cells))}
![Table I](figures/table1.png)

## Checks ({bar})

{tables.markdown(["system", "dataset", "result"], check_rows(cells, preset))}
## Calibration over training

Q of each dataset's own actions against their Monte-Carlo values (the discounted zero-one return of the row's own
trajectory: on rows that fall k steps later, (1 - gamma^k) / (1 - gamma), the behaviour policy's exact value from the
true failure time; on truncated rows a lower bound), on 4,000 rows, at the first, fifth and last of the
{cfg.checkpoints} saved checkpoints, means over seeds. A critic far below MC admits no action (the paper's critic at
this budget: docs/notes/svf-offline.md).

{tables.markdown(common.CALIBRATION_HEADERS, common.calibration_rows(calibration or {}, every=5))}
{common.behaviour_section(p, systems, root)}
{common.data_section(cells)}
## Deviations from the paper

- Datasets are made here (D4RL can't be downloaded): behaviour policies are barrax's SAC on gymnasium's v5 systems
  (D4RL: v2 datasets from SAC on mujoco-py v3 systems); sizes per kind are the preset's ({datasets.DATA_PRESETS[p.offline].size:,}
  transitions; paper: 1M). `mixed` concatenates expert + medium + random as in the paper.
- Relabelling puts the zero reward and the termination on the transition that enters the unsafe set (the original
  code relabelled on the current state and kept D4RL's terminals, see the reference notes).
- The safety predicates are rl-cbf-2's (Hopper: height > 0.7, |angle| < 0.2, |obs[2:]| < 100; Walker2d:
  0.8 < height < 2, |angle| < 1); the paper's text swaps the Hopper and Walker2d height ranges.
- {p.episodes} evaluation episodes per seed instead of 10; the preset's update budget instead of 1M unless `paper`.
- Below `paper` the recipe above replaces the paper's single critic at R = 1/(2(1 - gamma)): the calibration, the
  ensemble and the selected fallback and threshold, because at thousands of updates instead of 1M the paper's critic
  admits no random action (docs/notes/svf-offline.md); the paper's update (3x256 critics, 10 sampled actions) takes
  about 180 ms on this 2-core machine (`benchmarks/cql_update.py`): 1M updates = 50 hours.{_beside_note(cfg)}

Per-seed runs, loadable with `barrax.load`, are in `runs/`; raw numbers in `results.json`.
"""


def _beside_note(cfg) -> str:
    """The deviation of a fallback learned beside the critic, if the preset trains one."""
    if not cfg.others:
        return ""
    return (
        f"\n- The fallback may be the actor of a {' or a '.join(map(common.learner_name, cfg.others))} "
        "trained beside the critic (`fallback_learners`; the paper falls back on CQL's own actor): within these\n  "
        'budgets CQL\'s actor learns no gait (docs/notes/svf-offline.md, "Issue 48, fallback learners").'
    )


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["cells"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
