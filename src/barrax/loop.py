"""The chunked training-loop driver: run a chunk, bring its metrics to the host, check them, call the hooks.

Every learner that trains in jitted chunks (SAC, CQL and TD3+BC, PPO's rollouts, the SVF DQN) drives them with
`run_chunks`, so progress, the divergence check and the checkpoint hook come in the same order everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import jax
import numpy as np

S = TypeVar("S")

__all__ = ["run_chunks"]


def run_chunks(
    step: Callable[[S, int], tuple[S, Mapping[str, Any]]],
    state: S,
    n_chunks: int,
    *,
    check: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    on_chunk: Callable[[int, S, dict[str, np.ndarray]], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[S, list[dict[str, np.ndarray]]]:
    """Run `n_chunks` chunks of training; returns the final state and each chunk's metrics on the host.

    Args:
        step: `step(state, i) -> (state, metrics)` runs chunk `i` (0-based); `metrics` is a dict of arrays
            (on the device or not).
        state: the state before the first chunk.
        n_chunks: how many chunks to run (0 runs none).
        check: `check(i, metrics)` after chunk `i`, with the metrics as numpy arrays; raises the learner's own
            `BarraxError` (e.g. on a NaN loss) to stop training.
        on_chunk: `on_chunk(done, state, metrics)` after a chunk passed `check` (`done` = 1..n_chunks chunks
            done): the checkpoint hook.
        progress: `progress(done, n_chunks)` last, after `on_chunk`.

    Returns:
        `(state, rows)`: the state after the last chunk and one dict of numpy arrays per chunk, in order.

    Raises:
        Whatever `step`, `check` or the hooks raise; the chunks after it do not run.

    Why: one driver, so every learner reports progress, stops on divergence and checkpoints the same way.
    """
    rows: list[dict[str, np.ndarray]] = []
    for i in range(n_chunks):
        state, metrics = step(state, i)
        host = {k: np.asarray(v) for k, v in jax.device_get(dict(metrics)).items()}
        rows.append(host)
        if check is not None:
            check(i, host)
        if on_chunk is not None:
            on_chunk(i + 1, state, host)
        if progress is not None:
            progress(i + 1, n_chunks)
    return state, rows
