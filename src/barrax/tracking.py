"""Optional TensorBoard logging of a run's training: `barrax train METHOD ... --log tensorboard`.

While a tracker is `active`, the training-loop driver (`barrax.loop.run_chunks`) calls `log_chunk(done, row)` after
each chunk of the run's own loop (the one that checkpoints), and the row's numeric scalars become TensorBoard scalar
events at step `done` (chunks done) in `OUT/training/tensorboard/`. That folder moves into the run directory with the
checkpoints when the run is written, so `tensorboard --logdir RUN/training/tensorboard` shows the run.

Each chunk's events are flushed to disk before its checkpoint is written. A resumed run opens a new event file whose
first event is TensorBoard's restart marker (`SessionLog.START`) at the first step it trains, so TensorBoard drops the
events a killed process wrote for the chunks after its last checkpoint, which are trained again: one value per chunk
and tag, the resumed run's. tensorboardX is an optional dependency (the `barrax[tensorboard]` extra), imported only
when a tracker with `tensorboard` is activated.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import BarraxError

__all__ = ["KINDS", "active", "kinds", "log_chunk", "scalars"]

KINDS = ("jsonl", "tensorboard")
"""What `--log` takes: `jsonl` (the run's `metrics.jsonl`, always written: nothing extra) and `tensorboard`."""


def kinds(values: Sequence[str]) -> tuple[str, ...]:
    """The `--log` values as a tuple of `KINDS` (each value one kind, or several separated by commas), in order,
    without repeats.

    Raises:
        BarraxError: an empty list or a value that is not one of `KINDS`, naming it and the allowed ones."""
    out: list[str] = []
    for value in values:
        for kind in str(value).split(","):
            kind = kind.strip()
            if kind not in KINDS:
                raise BarraxError(
                    f"--log {value!r}: unknown kind {kind!r}; allowed: {', '.join(KINDS)} (several: --log jsonl tensorboard)"
                )
            out += [] if kind in out else [kind]
    if not out:
        raise BarraxError(f"--log needs at least one kind; allowed: {', '.join(KINDS)}")
    return tuple(out)


def scalars(row: Mapping[str, Any], prefix: str = "") -> list[tuple[str, float]]:
    """The numeric scalars of a chunk's metrics row as `(tag, value)` pairs: a 0-d number (or bool, as 0/1) is `key`;
    a 1-D array, one value per vmapped seed, is `key` if it has one element, else `key/0`, `key/1`, ... (by seed
    index); a nested dict's values are `key/subkey`. Strings, lists and arrays of 2 or more dimensions are left out."""
    out: list[tuple[str, float]] = []
    for key, value in row.items():
        tag = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out += scalars(value, f"{tag}/")
            continue
        if isinstance(value, str | bytes) or value is None or isinstance(value, list | tuple):
            continue
        a = np.asarray(value)
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_) or a.ndim > 1:
            continue
        if a.ndim == 0 or a.size == 1:
            out.append((tag, float(a.reshape(()))))
        else:
            out += [(f"{tag}/{i}", float(x)) for i, x in enumerate(a)]
    return out


class _TensorBoard:
    """One event file in `logdir`, opened at the first chunk logged (after the run's `training/` folder was set up:
    a fresh start clears it), written synchronously and flushed after every chunk."""

    def __init__(self, logdir: Path):
        # event_pb2 is protobuf-generated: its classes are made at import, which a type checker cannot see
        try:
            from tensorboardX.event_file_writer import EventsWriter
            from tensorboardX.proto.event_pb2 import Event, SessionLog  # pyright: ignore[reportAttributeAccessIssue]
            from tensorboardX.summary import scalar
        except ImportError:
            raise BarraxError(
                '--log tensorboard needs tensorboardX, which is not installed: pip install "barrax[tensorboard]"'
            ) from None
        self.logdir, self._writer = Path(logdir), None
        self._new, self._event, self._session, self._scalar = EventsWriter, Event, SessionLog, scalar

    def log(self, done: int, values: list[tuple[str, float]]) -> None:
        if self._writer is None:
            self.logdir.mkdir(parents=True, exist_ok=True)
            # a unique name, ordered after the older files of the run (a resumed run's): TensorBoard reads them in order
            self._writer = self._new(str(self.logdir / "events"), f".{time.time_ns()}.{os.getpid()}")
            self._writer.write_event(
                self._event(wall_time=time.time(), step=done, session_log=self._session(status=self._session.START))
            )
        now = time.time()
        for tag, value in values:
            self._writer.write_event(self._event(wall_time=now, step=done, summary=self._scalar(tag, value)))
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


_active: _TensorBoard | None = None


@contextmanager
def active(logdir: Path | str, log: Sequence[str]) -> Iterator[None]:
    """Log the chunks of the run trained inside the block (those of its checkpointed loop, `barrax.loop.run_chunks`)
    to TensorBoard, if `log` (as `kinds` reads it) has `tensorboard`; the event file is closed when the block ends,
    also on an exception or KeyboardInterrupt.

    Arguments:
        logdir: the event files' folder (the CLI's: `OUT/training/tensorboard`).
        log: the `--log` values.

    Raises:
        BarraxError: a malformed `log`, or `tensorboard` without tensorboardX installed (naming the extra)."""
    global _active
    tracker = _TensorBoard(Path(logdir)) if "tensorboard" in kinds(log) else None
    previous, _active = _active, tracker
    try:
        yield
    finally:
        _active = previous
        if tracker is not None:
            tracker.close()


def log_chunk(done: int, row: Mapping[str, Any]) -> None:
    """Write the numeric scalars of a chunk's metrics `row` (`scalars`) as events at step `done` (chunks done) to the
    active tracker; nothing when none is active."""
    if _active is not None:
        _active.log(done, scalars(row))
