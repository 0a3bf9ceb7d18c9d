"""The chunked training-loop driver: run a chunk, bring its metrics to the host, check them, call the hooks, and
checkpoint.

Every learner that trains in chunks (SAC, CQL and TD3+BC, PPO's rollouts, the SVF DQN, CRABS' epochs, the soft
barrier's iterations) drives them with `run_chunks`, so progress, the divergence check, checkpoints and resuming
come in the same order everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import jax
import numpy as np

from . import tracking
from .checkpoints import Checkpointing, Checkpoints, fault, interruptible

S = TypeVar("S")

__all__ = ["run_chunks"]


def _host(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """A chunk's metrics on the host: arrays as numpy arrays, Python values (e.g. CRABS' rows) as they are."""
    return {k: np.asarray(v) if isinstance(v, jax.Array | np.ndarray) else v for k, v in jax.device_get(dict(metrics)).items()}


def run_chunks(
    step: Callable[[S, int], tuple[S, Mapping[str, Any]]],
    state: S,
    n_chunks: int,
    *,
    check: Callable[[int, dict[str, Any]], None] | None = None,
    on_chunk: Callable[[int, S, dict[str, Any]], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpoints: Checkpointing | None = None,
) -> tuple[S, list[dict[str, Any]]]:
    """Run `n_chunks` chunks of training; returns the final state and each chunk's metrics on the host.

    Args:
        step: `step(state, i) -> (state, metrics)` runs chunk `i` (0-based); `metrics` is a dict of arrays (on the
            device or not) or of Python values. With `checkpoints`, `step` must be a function of `(state, i)` only
            (keys in the state or derived from `i`), so that a resumed run is the uninterrupted one.
        state: the state before the first chunk (with `checkpoints.resume`, also the structure a checkpoint is
            restored into).
        n_chunks: how many chunks to run (0 runs none).
        check: `check(i, metrics)` after chunk `i`, with the metrics on the host; raises the learner's own
            `BarraxError` (e.g. on a NaN loss) to stop training (that chunk is never checkpointed).
        on_chunk: `on_chunk(done, state, metrics)` after a chunk passed `check` (`done` = 1..n_chunks chunks done).
        progress: `progress(done, n_chunks)` last, after `on_chunk` (and once after a restore).
        checkpoints: checkpoint the state and the rows so far at its interval and after the last chunk; with
            `resume`, start from its newest checkpoint. SIGINT and SIGTERM save the last finished chunk, then raise.
            Each chunk's row (after `on_chunk`) also goes to the active tracker, if any (`barrax.tracking.log_chunk`).

    Returns:
        `(state, rows)`: the state after the last chunk and one dict of metrics per chunk, in order (a resumed run's
        include the restored chunks', for which `check` and `on_chunk` are not called again).

    Raises:
        Whatever `step`, `check` or the hooks raise (the chunks after it do not run); `KeyboardInterrupt` (SIGTERM
        as `Terminated`) after the last finished chunk was saved; BarraxError: a checkpoint that does not fit.

    Why: one driver, so every learner reports progress, stops on divergence, checkpoints and resumes the same way.
    """
    if checkpoints is None:
        return _run(step, state, 0, n_chunks, [], check, on_chunk, progress, None)
    with Checkpoints(checkpoints) as ck, interruptible():
        start, rows = 0, []
        if checkpoints.resume and ck.latest() is not None:
            start, state, rows = ck.restore(state)
            ck.saved_at = start
            if progress is not None:
                progress(start, n_chunks)
        return _run(step, state, start, n_chunks, rows, check, on_chunk, progress, ck)


def _run(step, state, start, n_chunks, rows, check, on_chunk, progress, ck: Checkpoints | None):
    done = start
    try:
        for i in range(start, n_chunks):
            new, metrics = step(state, i)
            fault("kill-during", i + 1)
            host = _host(metrics)
            if check is not None:
                check(i, host)
            rows.append(host)
            state, done = new, i + 1
            if on_chunk is not None:
                on_chunk(done, state, host)
            fault("term-after-chunk", done)
            if ck is not None:  # the run's own loop (its chunk count is the run's step, kept across a resume)
                tracking.log_chunk(done, host)
            if ck is not None and (ck.due(done) or done == n_chunks):
                ck.save(done, state, rows)
            if progress is not None:
                progress(done, n_chunks)
        if ck is not None and n_chunks > 0:
            ck.save(done, state, rows)  # the final checkpoint (a no-op when the last chunk's was just written)
    except KeyboardInterrupt:
        if ck is not None and done > ck.saved_at:
            ck.save(done, state, rows[:done])
        raise
    return state, rows
