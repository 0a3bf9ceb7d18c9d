"""`softbarrier-fig3`: Figs. 3-7 of the soft-barrier paper (Wang et al., ICML'23) for sde2d, cart-pole, rocket, UAV.

Per system, one Algorithm 1 run (seed 0): trajectories of the learned policy on the true system and on the learned
model from the same initial states and the same Brownian increments (Fig. 3), and the barrier training curves per
iteration (Figs. 4-7): the supermartingale term mean(E[B(s')] - B(s)) on model states ("Lie"), max B on S_0 and
min B on S_u. Every run is kept (loadable by `barrax.load`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .._errors import unknown
from ..envs import make_jax
from ..methods import get
from ..report import tables
from ..runs import RunWriter
from .softbarrier_table1 import LABELS, SYSTEMS

NAME = "softbarrier-fig3"


@dataclass(frozen=True)
class Preset:
    train_preset: str
    """The `soft_barrier.preset` of every run."""
    seeds: int = 1
    """Runs per system (their curves are overlaid; trajectories from seed 0)."""


PRESETS = {"quick": Preset("quick"), "standard": Preset("standard"), "paper": Preset("paper")}
HEADERS = ["system", "seed", "s_e %", "1 - eta %", "Delta", "final Lie", "final max B S_0", "final min B S_u", "wall time"]


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/softbarrier-fig3",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    **overrides,
) -> Path:
    """One run per system (or those in `only`) and seed, its figures, report.md and results.json under `out`."""
    from ..soft_barrier import train as sbt
    from ..soft_barrier import trained

    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    for name in only:
        if name not in SYSTEMS:
            raise unknown("system", name, SYSTEMS)
    p = PRESETS[preset]
    systems = [s for s in SYSTEMS if not only or s in only]
    n_seeds = seeds or p.seeds
    results: dict[str, dict] = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        curves: dict[str, dict[str, list]] = {s: {} for s in systems}
        for i, system in enumerate(systems):
            if progress:
                progress(NAME, i, len(systems))
            cfg = get("soft-barrier").config(p.train_preset, system, **overrides)
            for seed, result in zip(range(n_seeds), sbt.train_seeds(cfg, tuple(range(n_seeds)))):
                _collect(w, system, seed, result, curves, results)
        for system in systems:
            trained.barrier_curves(curves[system], w.path(f"figures/{system}-barrier.png"), system)
        if progress:
            progress(NAME, len(systems), len(systems))
        wall = time.perf_counter() - start
        w.json("results.json", {"preset": preset, "wall_time": wall, "results": results})
        w.text("report.md", report(preset, p, results, systems, wall))
        return w.commit()


def _collect(w, system: str, seed: int, result, curves: dict, results: dict) -> None:
    """Save one run, its trajectory figure (seed 0) and its table row."""
    from ..soft_barrier import trained

    trained.save(w.path(f"runs/{system}-seed{seed}"), result, seed)
    env = make_jax(system)
    if seed == 0:
        trained.trajectories_figure(
            {"system": result.system_trajectories, "model": result.model_trajectories},
            env,
            w.path(f"figures/{system}-trajectories.png"),
            f"{LABELS[system]}: learned policy on the system (solid) and on the model (dashed),\n"
            "same initial states and Brownian increments",
        )
    curves[system][f"seed {seed}"] = result.metrics
    last = result.metrics[-1]
    results[f"{system}-seed{seed}"] = {
        "system": system,
        "seed": seed,
        **result.evaluation,
        **result.timing,
        "final_lie": last["supermartingale"],
        "final_b_init_max": last["b_init_max"],
        "final_b_unsafe_min": last["b_unsafe_min"],
        "metrics": result.metrics,
    }


def _label(system: str) -> str:
    """`system`'s name in the paper (its id if it has none)."""
    return LABELS.get(system, system)


def table_rows(results: dict) -> list[list[str]]:
    order = {s: i for i, s in enumerate(SYSTEMS)}
    results = dict(sorted(results.items(), key=lambda kv: (order.get(kv[1]["system"], 99), kv[1]["seed"])))
    return [
        [
            _label(r["system"]),
            str(r["seed"]),
            f"{100 * r['safe_rate']:.1f}",
            f"{100 * r['bound']:.1f}",
            f"{r['delta']:.3f}",
            f"{r['final_lie']:.2e}",
            f"{r['final_b_init_max']:.3f}",
            f"{r['final_b_unsafe_min']:.3f}",
            f"{r['wall_time']:.0f} s",
        ]
        for r in results.values()
    ]


def report(preset: str, p: Preset, results: dict, systems, wall: float) -> str:
    blocks = []
    for s in systems:
        traj = (
            f"![{s} trajectories](figures/{s}-trajectories.png)"
            if any(r["system"] == s and r["seed"] == 0 for r in results.values())
            else ""
        )
        blocks.append(f"### {LABELS[s]}\n\n{traj}\n\n![{s} barrier](figures/{s}-barrier.png)")
    body = "\n\n".join(blocks)
    return f"""# Figs. 3-7 of the soft-barrier paper (`{NAME}`, preset `{preset}`)

One Algorithm 1 run per system and seed (`{p.train_preset}` preset). Fig. 3: 16 trajectories of the learned
policy on the true system (solid) and on the learned neural SDE (dashed) from the same initial states, driven by
the same Brownian increments (the paper plots independent samples; with shared increments the gap between a
solid line and its dashed twin is the model error that Delta measures). Figs. 4-7: per iteration of Algorithm 1,
the supermartingale term mean(E[B(s')] - B(s)) over model-rollout states outside S_u (8 model draws each; the
paper's "Lie"), max B over 512 draws of S_0 and min B over the S_u states among 8192 state-box draws, for the
barrier fitted in that iteration. The paper plots the same quantities per barrier-training iteration of its final
fit; here one point is one outer iteration (the barrier is warm-started). Total wall time {wall:.0f} s.

{tables.markdown(HEADERS, table_rows(results))}
{body}

Per-run reports and checkpoints are in `runs/`; every number is in `results.json`.
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = ["HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
