"""A sweep's `report.md`: each cell group's (system and field values) headline metrics, mean and std over seeds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import BarraxError
from .methods import Method
from .report.compare import headline
from .report.tables import markdown
from .runs import write_atomic

__all__ = ["write_report"]


def _cell_numbers(run_dir: Path, method: str) -> dict[str, float] | None:
    """The run's headline numbers (`barrax.report.compare.HEADLINES`), None if it cannot be read."""
    try:
        return {k: float(v) for k, v in headline(run_dir, method).items()}
    except (BarraxError, OSError):
        return None


def write_report(method: Method, cells: Sequence[Any], states: dict[str, dict], out: Path) -> Path:
    """Write `out/report.md`: the cells' states, then per metric and group the mean ± std over the finished seeds."""
    groups: dict[str, list[dict[str, float]]] = {}
    for c in cells:
        numbers = _cell_numbers(c.out, method.name) if states[c.name].get("state") == "finished" else None
        groups.setdefault(c.group, [])
        if numbers is not None:
            groups[c.group].append(numbers)
    names = sorted({k for rows in groups.values() for r in rows for k in r})
    table = []
    for name in names:
        row = [name]
        for rows in groups.values():
            xs = np.asarray([r[name] for r in rows if name in r])
            row.append(f"{xs.mean():.4g} ± {xs.std():.2g} (n={xs.size})" if xs.size else "")
        table.append(row)
    status = [[c.name, states[c.name].get("state", "?"), str(states[c.name].get("attempts", 0))] for c in cells]
    text = "\n".join(
        [
            f"# Sweep of {method.name}: {len(cells)} cells",
            "",
            "Each cell is a run directory under `runs/`; `sweep.json` has the grid, the executor and each cell's state.",
            "",
            "## Cells",
            "",
            markdown(["cell", "state", "attempts"], status),
            "",
            "## Headline metrics (`barrax runs`' headline numbers of each run; mean ± std over seeds)",
            "",
            markdown(["metric", *groups], table) if table else "No finished cell yet.",
            "",
        ]
    )
    path = out / "report.md"
    write_atomic(path, text)
    return path
