"""Training-state checkpoints: what `barrax train ... --resume` continues a killed run from.

While a run trains, `OUT/training/` holds `run.json` (the method, seed and whole config it was started with) and
`checkpoints/`, an Orbax checkpoint directory with one step per saved chunk (the step is the number of chunks
done), each committed atomically, the last `keep` kept. A checkpoint holds the whole training state: every array
leaf of the loop's state (networks, optimiser states, replay buffers, PRNG keys, counters), its Python scalars,
and the per-chunk metrics so far. When the run is written, `training/` moves into the run directory with the
final checkpoint, so a finished run can be resumed from (nothing to train) and checked against.

The training-loop driver (`barrax.loop.run_chunks`) saves every `Interval` (chunks, or seconds at a chunk
boundary) and at the end; SIGINT and SIGTERM save the last finished chunk before the process exits. The state's
array leaves must keep their shapes over training (variable-sized host data belongs in the chunk rows).

`BARRAX_FAULT` (for the crash tests only): `kill-after-save:N` kills the process with SIGKILL right after the
checkpoint of chunk N is written (a kill at a chunk boundary), `kill-during:N` while chunk N is computing, and
`term-after-chunk:N` sends it SIGTERM once chunk N is done (before any checkpoint of it).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._errors import BarraxError

__all__ = [
    "DEFAULT_EVERY",
    "TRAINING_DIR",
    "Checkpointing",
    "Checkpoints",
    "Interval",
    "Terminated",
    "begin",
    "config_diff",
    "fault",
    "interruptible",
    "start_training",
]

TRAINING_DIR = "training"
"""The folder of a run directory that holds its training checkpoints."""

DEFAULT_EVERY = "60s"
"""The default `--checkpoint-every`: a minute of training lost at most, a small cost next to a minute of work."""

_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0}


@dataclass(frozen=True)
class Interval:
    """How often to checkpoint: every `chunks` chunks (updates, epochs or iterations of the method's loop), or at the
    first chunk boundary `seconds` after the last checkpoint."""

    chunks: int | None = None
    seconds: float | None = None

    @classmethod
    def parse(cls, text: str) -> Interval:
        """`"N"` (every N chunks, N >= 1) or `"Xs"`, `"Xm"`, `"Xh"` (seconds, minutes, hours; X > 0).

        Raises:
            BarraxError: anything else, naming the value and what is allowed."""
        text = str(text).strip()
        if re.fullmatch(r"[0-9]+", text) and int(text) >= 1:
            return cls(chunks=int(text))
        m = re.fullmatch(r"([0-9]*\.?[0-9]+)([smh])", text)
        if m and float(m.group(1)) > 0:
            return cls(seconds=float(m.group(1)) * _UNITS[m.group(2)])
        raise BarraxError(
            f"--checkpoint-every {text!r}: expected a number of chunks >= 1 (e.g. 10) or a time > 0 (e.g. 90s, 5m, 1h)"
        )

    def due(self, chunks_since: int, seconds_since: float) -> bool:
        """Whether a checkpoint is due `chunks_since` chunks and `seconds_since` seconds after the last one."""
        if self.chunks is not None:
            return chunks_since >= self.chunks
        return self.seconds is not None and seconds_since >= self.seconds


@dataclass(frozen=True)
class Checkpointing:
    """Where and how often one training loop checkpoints, and whether it resumes.

    Attributes:
        directory: the run's `training/` folder (`OUT/training`).
        every: the checkpoint interval.
        keep: how many of the newest checkpoints to keep (>= 1).
        resume: continue from the newest checkpoint in `directory` if there is one.
    """

    directory: Path
    every: Interval = Interval(seconds=60.0)
    keep: int = 3
    resume: bool = False

    @classmethod
    def of(cls, out: Path | str, every: str = DEFAULT_EVERY, keep: int = 3, resume: bool = False) -> Checkpointing:
        """The checkpointing of the run written to `out` (its `training/` folder), `every` as `Interval.parse` reads it.

        Raises:
            BarraxError: a malformed `every` or `keep` < 1."""
        if keep < 1:
            raise BarraxError(f"--keep-checkpoints {keep}: at least 1 checkpoint must be kept")
        return cls(Path(out) / TRAINING_DIR, Interval.parse(every), keep, resume)

    @property
    def steps_dir(self) -> Path:
        return self.directory / "checkpoints"


def config_diff(saved: Any, now: Any, prefix: str = "") -> list[str]:
    """The fields where two JSON-like records differ, as `field: saved -> now` lines (dotted paths into dicts)."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out: list[str] = []
        for k in sorted(set(saved) | set(now), key=str):
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in saved or k not in now:
                out.append(f"{name}: {saved.get(k, '(absent)')!r} -> {now.get(k, '(absent)')!r}")
            else:
                out += config_diff(saved[k], now[k], name)
        return out
    return [] if saved == now else [f"{prefix or 'record'}: {saved!r} -> {now!r}"]


def begin(writer: Any, spec: Checkpointing | None, method: str, config: Any, seed: int, **extra: Any) -> Checkpointing | None:
    """Start (or, with `spec.resume`, continue) the checkpointed training of a run that `writer` (a `RunWriter`) will
    write: records or checks `run.json` (`start_training`) and has `writer.commit` move `training/` into the run.
    Returns `spec` (None: no checkpoints, nothing done).

    Raises:
        BarraxError: resuming with another method, seed, config or `extra` than the run was started with."""
    if spec is None:
        return None
    from ._config import to_dict

    start_training(spec, {"method": method, "seed": seed, "config": to_dict(config), **extra})
    writer.training = spec.directory
    return spec


def start_training(spec: Checkpointing, record: dict) -> None:
    """Record the run being started (`run.json`; a fresh start removes older checkpoints there), or check that a
    resumed run's record is the same.

    Arguments:
        spec: the run's checkpointing.
        record: JSON-able: the method, seed and whole config (and anything else that must not change on resume).

    Raises:
        BarraxError: resuming with a different record, naming every differing field."""
    from .runs import write_atomic

    path = spec.directory / "run.json"
    if not spec.resume and spec.directory.exists():
        shutil.rmtree(spec.directory)
    if spec.resume and path.is_file():
        try:
            saved = json.loads(path.read_text())
        except ValueError as e:
            raise BarraxError(f"{path} is corrupt ({e}); start over with --overwrite") from None
        now = json.loads(json.dumps(record))
        diff = config_diff(saved, now)
        if diff:
            raise BarraxError(
                f"--resume: {spec.directory.parent} was started with a different config; differing fields (saved -> now): "
                + "; ".join(diff)
                + ". Pass the same options, or --overwrite to start over"
            )
        return
    spec.directory.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(record, indent=2, sort_keys=True) + "\n")


def _encode(value: Any) -> Any:
    """A chunk row's value as JSON, exactly (arrays keep dtype and shape; floats round-trip through repr)."""
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, np.ndarray | np.generic | jax.Array):
        a = np.asarray(value)
        return {"__array__": a.dtype.str, "shape": list(a.shape), "data": a.ravel().tolist()}
    if isinstance(value, list | tuple):
        return [_encode(v) for v in value]
    return value


def _decode(value: Any) -> Any:
    if isinstance(value, dict) and "__array__" in value:
        return np.asarray(value["data"], dtype=np.dtype(value["__array__"])).reshape(value["shape"])
    if isinstance(value, dict):
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def _is_saved_array(x: Any) -> bool:
    return eqx.is_array(x) or isinstance(x, np.ndarray)


def _is_scalar(x: Any) -> bool:
    return isinstance(x, bool | int | float | str) and not isinstance(x, np.generic)


def _placed_like(got: jax.Array, like: jax.Array) -> jax.Array:
    """A restored array placed as `like` is: Orbax's arrays are committed to a device, and a jitted function called
    with committed arrays where the fresh state's are uncommitted misses its cache of executables (compiles again)."""
    if getattr(like, "committed", True):
        return got
    if jnp.issubdtype(got.dtype, jax.dtypes.prng_key):
        data = jnp.asarray(np.asarray(jax.random.key_data(got)))
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(got))
    return jnp.asarray(np.asarray(got))


class Checkpoints:
    """The open checkpoint directory of one training loop (an Orbax `CheckpointManager`); use as a context manager."""

    def __init__(self, spec: Checkpointing):
        import orbax.checkpoint as ocp

        if spec.keep < 1:
            raise BarraxError(f"keep={spec.keep}: at least 1 checkpoint must be kept")
        self.spec, self._ocp = spec, ocp
        options = ocp.CheckpointManagerOptions(max_to_keep=spec.keep, enable_async_checkpointing=False, create=True)
        self.manager = ocp.CheckpointManager(spec.steps_dir.absolute(), options=options)
        self.saved_at, self.saved_time = 0, time.monotonic()

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *_) -> None:
        self.manager.close()

    def latest(self) -> int | None:
        """The number of chunks done at the newest checkpoint, None if there is none."""
        return self.manager.latest_step()

    def due(self, done: int) -> bool:
        return self.spec.every.due(done - self.saved_at, time.monotonic() - self.saved_time)

    def save(self, done: int, state: Any, rows: list[dict]) -> None:
        """Checkpoint `state` and the `rows` of the `done` chunks so far (atomically; the oldest beyond `keep` go)."""
        if done in self.manager.all_steps():
            return
        leaves = jax.tree_util.tree_leaves(state)
        arrays = [x for x in leaves if _is_saved_array(x)]
        host = {"done": done, "scalars": [x for x in leaves if _is_scalar(x)], "rows": _encode(rows)}
        args = self._ocp.args.Composite(arrays=self._ocp.args.StandardSave(arrays), host=self._ocp.args.JsonSave(host))
        self.manager.save(done, args=args)
        self.manager.wait_until_finished()
        self.saved_at, self.saved_time = done, time.monotonic()
        fault("kill-after-save", done)

    def restore(self, like: Any) -> tuple[int, Any, list[dict]]:
        """The newest checkpoint: `(chunks done, state, rows)`, the state in the structure of `like` (a fresh state of
        the same config: its array shapes and dtypes, and its non-array leaves that are not scalars, e.g. functions).

        Raises:
            BarraxError: the checkpoint does not fit `like` (another config or a corrupt checkpoint)."""
        step = self.latest()
        assert step is not None
        leaves, treedef = jax.tree_util.tree_flatten(like)
        want = [self._ocp.utils.to_shape_dtype_struct(x) for x in leaves if _is_saved_array(x)]
        try:
            restored = self.manager.restore(
                step,
                args=self._ocp.args.Composite(arrays=self._ocp.args.StandardRestore(want), host=self._ocp.args.JsonRestore()),
            )
        except Exception as e:  # Orbax raises ValueError, KeyError, FileNotFoundError... for a checkpoint that does not fit
            raise BarraxError(f"{self.spec.steps_dir}/{step} cannot be restored for this config: {e}") from None
        arrays, host = list(restored["arrays"]), restored["host"]
        scalars = list(host["scalars"])
        n_scalars = sum(map(_is_scalar, leaves))
        if len(arrays) != len(want) or len(scalars) != n_scalars:
            raise BarraxError(f"{self.spec.steps_dir}/{step} holds another training state than this config's")
        for got, x in zip(arrays, [x for x in leaves if _is_saved_array(x)], strict=True):
            if np.shape(got) != np.shape(x) or got.dtype != x.dtype:
                raise BarraxError(
                    f"{self.spec.steps_dir}/{step}: an array of shape {np.shape(got)} {got.dtype} where this config has "
                    f"{np.shape(x)} {x.dtype}"
                )
        a, s = iter(arrays), iter(scalars)
        out = [
            (np.asarray(next(a)) if isinstance(x, np.ndarray) else _placed_like(next(a), x))
            if _is_saved_array(x)
            else (type(x)(next(s)) if _is_scalar(x) else x)
            for x in leaves
        ]
        return int(host["done"]), jax.tree_util.tree_unflatten(treedef, out), _decode(host["rows"])


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that the training loop saves its last chunk, as on Ctrl-C."""


@contextmanager
def interruptible() -> Iterator[None]:
    """Turn SIGTERM into `Terminated` while the block runs (main thread only; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum, frame):
        raise Terminated(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def fault(kind: str, chunk: int) -> None:
    """Kill this process (SIGKILL; SIGTERM for `term-...`) if `BARRAX_FAULT` is `kind:chunk` (the crash tests' hook;
    see the module)."""
    spec = os.environ.get("BARRAX_FAULT", "")
    if spec and spec == f"{kind}:{chunk}":
        os.kill(os.getpid(), signal.SIGTERM if kind.startswith("term-") else signal.SIGKILL)
