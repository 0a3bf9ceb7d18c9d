"""Choosing an offline SVF filter's fallback actor and threshold on selection episodes (`OfflineConfig.fallback =
"select"`, `OfflineConfig.threshold_fractions`).

The rules are pure functions of what the selection episodes measured, so a run's choice can be re-derived from the
rows it records. Why they exist: at a laptop's budget which actor is reliable depends on the seed and the last few
hundred updates, and the threshold that keeps the system safe differs per dataset (docs/notes/svf-offline.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .._errors import BarraxError


def choose_actor(rows: Sequence[dict[str, Any]]) -> int:
    """The index of the candidate actor that lasted longest alone (`length_mean`), ties broken by `return_mean`.

    Raises:
        BarraxError: no candidate."""
    if not rows:
        raise BarraxError("choose_actor: no candidate actor")
    return max(range(len(rows)), key=lambda k: (rows[k]["length_mean"], rows[k]["return_mean"]))


def choose_threshold(rows: Sequence[dict[str, Any]]) -> int:
    """The index of the chosen threshold among `rows` (each with `threshold_fraction`, `passthrough`, `violations`,
    `length_mean`): of the fractions whose filter passed some nominal action (all, if none did), the smallest with no
    fall; if every one had a fall, the one lasting longest (ties: the smaller fraction, which passes more).

    A filter that passes nothing is its fallback alone, so it is chosen only when nothing else is on offer.

    Raises:
        BarraxError: no candidate."""
    if not rows:
        raise BarraxError("choose_threshold: no candidate threshold")
    live = [k for k, r in enumerate(rows) if r["passthrough"] > 0] or list(range(len(rows)))
    safe = [k for k in live if rows[k]["violations"] == 0]
    if safe:
        return min(safe, key=lambda k: rows[k]["threshold_fraction"])
    return max(live, key=lambda k: (rows[k]["length_mean"], -rows[k]["threshold_fraction"]))


__all__ = ["choose_actor", "choose_threshold"]
