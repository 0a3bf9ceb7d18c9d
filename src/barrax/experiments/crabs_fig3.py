"""`crabs-fig3`: the certified set C_h of CRABS growing over the epochs (CRABS paper, Fig. 3).

One CRABS run per task (seed 0 unless `seeds` says more), projected on (x, theta) at zero velocities for the
cart-pole and on (theta, theta_dot) for the pendulum, with one evaluation trajectory of the policy per epoch.
`crabs-fig2` draws the same panels from its CRABS runs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from .._errors import BarraxError, unknown
from ..report import tables
from ..runs import InPlaceWriter, RunWriter, read_metrics
from .crabs_fig2 import EXTRA_TASKS, PRESETS, TASKS, existing_runs, fig3_panels, summary, train_cells

NAME = "crabs-fig3"


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/crabs-fig3",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    epochs: int | None = None,
    resume: bool = False,
) -> Path:
    """Train CRABS on every task (or the tasks in `only`) and write the Fig. 3 panels and a report to `out`
    (`resume`: as in `crabs_fig2.run`, the finished runs in `out` are kept, only the missing ones trained, each with
    checkpoints in its run directory, and an interrupted one continues from its newest checkpoint)."""
    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    if epochs is not None and epochs <= 0:
        raise BarraxError(f"epochs must be positive, got {epochs}")
    for name in only:
        if name not in (*TASKS, *EXTRA_TASKS):
            raise unknown("task", name, [*TASKS, *EXTRA_TASKS])
    if resume and overwrite:
        raise BarraxError("resume keeps the runs in out and overwrite replaces them: pass one of the two")
    tasks = list(only) or list(TASKS)
    kept = existing_runs(out, preset, epochs) if resume else {}
    with InPlaceWriter(out) if resume else RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        results = train_cells(w, preset, [(t, "crabs") for t in tasks], seeds or 1, epochs, progress, NAME, reuse=resume)
        for slug, (task, variant, seed) in kept.items():
            if slug not in results and variant == "crabs":
                results[slug] = summary(task, variant, seed, read_metrics(w.path(f"runs/{slug}")))
        panels = fig3_panels(w, results)
        wall = time.perf_counter() - start
        w.json("results.json", {"preset": preset, "epochs": epochs, "wall_time": wall, "results": results})
        w.text("report.md", report(preset, epochs, results, panels, wall))
        return w.commit()


HEADERS = ["task", "seed", "C_h accepted (epochs)", "certified share of the box, per epoch", "unsafe episodes", "wall time"]


def table_rows(results: dict) -> list[list[str]]:
    return [
        [
            r["task"],
            str(r["seed"]),
            ", ".join(map(str, r["h_accepted"])) or "-",
            " -> ".join(f"{c:.3f}" for c in r["certified_fraction"]),
            str(r["unsafe_episodes"]),
            f"{r['wall_time']:.0f} s",
        ]
        for r in results.values()
    ]


def report(preset: str, epochs: int | None, results: dict, panels: Sequence[str], wall: float) -> str:
    figs = "\n\n".join(f"![{n}](figures/{n})" for n in panels)
    budget = f"`{preset}` preset" + (f", {epochs} epochs" if epochs else "")
    return f"""# The certified set growing (`{NAME}`, {budget})

CRABS runs under `runs/` (loadable with `barrax.load`); total wall time {wall:.0f} s.

{tables.markdown(HEADERS, table_rows(results))}
The certified share is the fraction of uniform box states with h >= 0 after pretraining (first) and after every
epoch; h only changes in the epochs where Algorithm 1 accepted a new certificate.

{figs}

Each panel: the level set h = 0 after pretraining and after every epoch (red, darker = later) on a 2-D slice of the
state box, and one evaluation trajectory of the shielded policy per epoch (green, darker = later). The paper shows
Swing; every task is drawn here.
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = ["HEADERS", "NAME", "run", "summary_rows"]
