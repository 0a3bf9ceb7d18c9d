"""A sweep's `report.md`: each cell group's (system and field values) headline metrics, mean and std over seeds."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .methods import Method
from .report.tables import markdown
from .runs import write_atomic

__all__ = ["headline_numbers", "write_report"]


def headline_numbers(evaluation: dict, prefix: str = "", depth: int = 2) -> dict[str, float]:
    """The numeric scalars of a run's `eval.json`, up to `depth` levels deep, as `a.b` names (lists left out)."""
    out: dict[str, float] = {}
    for k, v in evaluation.items():
        name = f"{prefix}{k}"
        if isinstance(v, bool):
            out[name] = float(v)
        elif isinstance(v, int | float) and math.isfinite(v):
            out[name] = float(v)
        elif isinstance(v, dict) and depth > 1:
            out |= headline_numbers(v, f"{name}.", depth - 1)
    return out


def _cell_numbers(run_dir: Path) -> dict[str, float] | None:
    try:
        return headline_numbers(json.loads((run_dir / "eval.json").read_text()))
    except (OSError, ValueError):
        return None


def write_report(method: Method, cells: Sequence[Any], states: dict[str, dict], out: Path) -> Path:
    """Write `out/report.md`: the cells' states, then per metric and group the mean ± std over the finished seeds."""
    groups: dict[str, list[dict[str, float]]] = {}
    for c in cells:
        numbers = _cell_numbers(c.out) if states[c.name].get("state") == "finished" else None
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
            "## Headline metrics (each run's eval.json; mean ± std over seeds)",
            "",
            markdown(["metric", *groups], table) if table else "No finished cell yet.",
            "",
        ]
    )
    path = out / "report.md"
    write_atomic(path, text)
    return path
