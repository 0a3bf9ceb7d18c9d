"""Runs: the `Run` base every method's run type extends, and run directories (`config.json`, `metrics.jsonl`,
`checkpoint.eqx`, `eval.json`, figures and `report.md`).

A run is written into a temporary sibling directory and renamed into place when complete, so a crash never
leaves a half-written run and never touches an existing one (a writer killed by a signal leaves its temporary
directory, which the next writer of the same run removes). `barrax.load(run_dir)` restores it.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray, Shaped

from ._batch import over_leading_axes
from ._errors import BarraxError
from .checkpoints import TRAINING_DIR
from .provenance import provenance

FORMAT_VERSION = 1


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write `data` to `path` through a temporary file in the same directory and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_orphans(out: Path) -> None:
    """Remove the partial directories of `out` whose writer process is gone: a writer killed by a signal (SIGTERM,
    SIGKILL) has no chance to clean up after itself. A live writer's directory is left alone."""
    prefix = f".{out.name}.partial."
    for d in out.parent.glob(glob.escape(prefix) + "*"):
        pid = d.name[len(prefix) :].split(".")[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


EVAL_OFFSET = 10_000


def eval_seed(seed: int, stream: int = 0) -> int:
    """The seed of a run's official evaluation: training `seed` + 10,000 (+ 10,000 x `stream` for a second, independent
    evaluation such as the offline actor alone). The CLI, `train_run` and the experiments all use it, so a run has
    one evaluation whoever made it."""
    return seed + EVAL_OFFSET * (1 + stream)


def record(method: str, config, seed: int, **extra: Any) -> dict:
    """A run's `config.json` record: format, method, seed, the whole config (every field), how its system was made
    (`env_source`, see `barrax.envs.registry.source`) and the versions it was made with, plus `extra` (a method's own
    fields); `RunWriter.commit` adds the checkpoints' checksums."""
    import platform

    from . import __version__
    from ._config import to_dict
    from .envs.registry import source

    env = getattr(config, "env", None)
    return {
        "format": FORMAT_VERSION,
        "method": method,
        "seed": seed,
        "config": to_dict(config),
        **({"env_source": source(env)} if isinstance(env, str) else {}),
        **extra,
        "barrax_version": __version__,
        "jax_version": jax.__version__,
        "python": platform.python_version(),
    }


def is_output(path: Path | str) -> bool:
    """Whether `path` is a directory that barrax wrote: a run (its `config.json` record names a method) or an
    experiment report (`results.json` and `report.md`). `--overwrite` replaces only these, or an empty directory."""
    path = Path(path)
    if (path / "results.json").is_file() and (path / "report.md").is_file():
        return True
    try:
        record = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and "method" in record and "format" in record


def is_unfinished(path: Path | str) -> bool:
    """Whether `path` holds a run that started training with checkpoints and was not written yet: a `training/run.json`
    and no `config.json` (`barrax train ... --resume` continues it)."""
    path = Path(path)
    return (path / TRAINING_DIR / "run.json").is_file() and not (path / "config.json").exists()


def check_out(out: Path | str, overwrite: bool = False, resume: bool = False) -> Path:
    """Check, before any work, that a run or report can be written to `out`; returns `out` as a Path.

    Arguments:
        out: the directory to create (or to replace, with `overwrite`).
        overwrite: allow replacing an existing barrax run or report, or an empty directory.
        resume: allow an unfinished run (`is_unfinished`), which the training continues.

    Raises:
        BarraxError: `out` has no name (`''`, `.`, `..`), an ancestor is not a directory or the nearest existing one
            is not writable, or `out` exists and either `overwrite` is False or it is neither a barrax output
            (`is_output`) nor empty. Why: an error after hours of training would lose the run, and a mistyped
            `--out` with `--overwrite` must never delete a user's files.
    """
    out = Path(out)
    if out.name in ("", ".", ".."):
        raise BarraxError(f"--out {str(out)!r} names no new directory ('' and . are the current one); give one, e.g. runs/mine")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise BarraxError(f"cannot write {out}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BarraxError(f"cannot write {out}: {parent} is not writable")
    if resume and out.is_dir() and not out.is_symlink() and is_unfinished(out):
        return out
    if out.exists() or out.is_symlink():
        if is_unfinished(out) and not overwrite:
            raise BarraxError(
                f"{out} holds an unfinished run (training checkpoints in {out / TRAINING_DIR}); pass --resume to continue "
                "it, --overwrite to start over, or choose another --out"
            )
        if not overwrite:
            raise BarraxError(f"{out} already exists; choose another --out or pass --overwrite")
        if not out.is_dir() or out.is_symlink():
            raise BarraxError(
                f"{out} is not a directory; --overwrite replaces only a barrax run or report, or an empty directory"
            )
        if not is_output(out) and not is_unfinished(out) and any(out.iterdir()):
            raise BarraxError(
                f"{out} is not a barrax run or report (no config.json run record, no results.json) and not empty; "
                "--overwrite replaces only those: choose another --out or remove it yourself"
            )
    return out


def _stamp_report(directory: Path, started: float) -> None:
    """Add `provenance(started)` to `directory/results.json` if it is an experiment report's (a JSON object)."""
    path = directory / "results.json"
    if not path.is_file():
        return
    try:
        data = json.loads(path.read_text())
    except ValueError:
        return
    if isinstance(data, dict):
        data["provenance"] = provenance(started)
        write_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


class RunWriter:
    """Collects a run's files in a temporary directory; `commit()` moves it to `out` in one rename.

    Create it before the long work: `out` is checked then (`check_out`). If `out` appears meanwhile (or, with
    `overwrite`, stops being a barrax output), `commit` keeps the finished run as `NAME.unsaved-PID-...` and says so.
    An experiment report's `results.json` gets a `provenance` key at commit (`provenance`, from this writer's opening).
    """

    def __init__(self, out: Path | str, overwrite: bool = False, resume: bool = False):
        self.started = time.time()
        self.out = check_out(out, overwrite, resume)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        _remove_orphans(self.out)
        self.tmp: Path | None = Path(tempfile.mkdtemp(dir=self.out.parent, prefix=f".{self.out.name}.partial.{os.getpid()}."))
        self.overwrite = overwrite
        self.training: Path | None = None
        """The run's training checkpoints (`OUT/training`, set by a training loop that checkpoints): `commit` moves
        them into the run directory."""

    def _open(self) -> Path:
        """The temporary directory. Raises BarraxError once the run was committed (or kept aside)."""
        if self.tmp is None:
            raise BarraxError(f"the run for {self.out} was already committed; open a new RunWriter to write another")
        return self.tmp

    def path(self, name: str) -> Path:
        p = self._open() / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def json(self, name: str, obj: Any) -> None:
        write_atomic(self.path(name), json.dumps(obj, indent=2, sort_keys=True) + "\n")

    def jsonl(self, name: str, rows: list[dict]) -> None:
        write_atomic(self.path(name), "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))

    def text(self, name: str, text: str) -> None:
        write_atomic(self.path(name), text)

    def _seal(self) -> None:
        """Record the sha256 of every `.eqx` file in `config.json` (`checksums`), verified when a run is loaded."""
        tmp = self._open()
        record_path = tmp / "config.json"
        if not record_path.is_file():
            return
        record = json.loads(record_path.read_text())
        record["checksums"] = {str(p.relative_to(tmp)): _sha256(p) for p in sorted(tmp.rglob("*.eqx"))}
        write_atomic(record_path, json.dumps(record, indent=2, sort_keys=True) + "\n")

    def commit(self) -> Path:
        self._seal()
        tmp = self._open()
        _stamp_report(tmp, self.started)
        if self.training is not None and self.training.is_dir():
            os.replace(self.training, tmp / TRAINING_DIR)  # `out` now holds nothing of this run's but an empty folder
        if self.out.exists() or self.out.is_symlink():
            empty = self.out.is_dir() and not self.out.is_symlink() and not any(self.out.iterdir())
            replaceable = empty or (self.overwrite and self.out.is_dir() and is_output(self.out))
            if not replaceable:
                kept = self.out.with_name(f"{self.out.name}.unsaved-{os.getpid()}-{tmp.name.rsplit('.', 1)[-1]}")
                os.replace(tmp, kept)
                self.tmp = None  # nothing left to abort
                raise BarraxError(f"{self.out} appeared while the run was being written; the run is kept in {kept}")
            old = self.out.with_name(f".{self.out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(self.out, old)
            os.replace(tmp, self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, self.out)
        self.tmp = None  # committed: nothing left to abort
        return self.out

    def abort(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is not None:
            self.abort()


def writer(out: Path | str | RunWriter, overwrite: bool = False) -> RunWriter:
    """`out` itself if it is a `RunWriter` (opened before the work, so `out` was checked then), else a new one."""
    return out if isinstance(out, RunWriter) else RunWriter(out, overwrite)


class InPlaceWriter(RunWriter):
    """`RunWriter`'s interface for a directory that grows: every file goes straight into `out` (created if needed),
    each written atomically, and nothing is removed on an error (for experiments that resume, whose finished runs
    must survive an interruption). `commit` adds the report's `provenance`, as `RunWriter.commit` does."""

    def __init__(self, out: Path | str):
        self.started = time.time()
        self.out = self.tmp = Path(out)  # the files' directory is `out` itself
        if self.out.name in ("", ".", ".."):
            raise BarraxError(f"--out {str(out)!r} names no directory; give one, e.g. runs/mine")
        self.out.mkdir(parents=True, exist_ok=True)
        self.overwrite = False

    def commit(self) -> Path:
        _stamp_report(self.out, self.started)
        return self.out

    def abort(self) -> None:
        """Nothing is removed: what was written is kept."""


def seed_runs(
    method: str,
    config: Any,
    seeds: list[int],
    outs: list[Path],
    checkpointing: Any,
    train: Any,
    write: Any,
) -> list[Path]:
    """The runs of several seeds trained in one vmapped program: `train(checkpointing) -> result`, then
    `write(result, i, outs[i])` for each seed whose run is not in `outs[i]` yet; returns the run directories. With
    `checkpointing` (a `barrax.checkpoints.Checkpointing`), its directory holds the group's training state (not moved
    into any run) and `resume` continues it.

    Raises:
        BarraxError: lengths that differ, or a resume with another method, seeds or config."""
    from ._config import to_dict
    from .checkpoints import start_training

    if len(seeds) != len(outs) or not seeds:
        raise BarraxError(f"{len(seeds)} seeds for {len(outs)} run directories: give one directory per seed")
    todo = [i for i, o in enumerate(outs) if not (Path(o) / "config.json").is_file()]
    if todo:
        if checkpointing is not None:
            start_training(checkpointing, {"method": method, "seeds": list(seeds), "config": to_dict(config)})
        result = train(checkpointing)
        for i in todo:
            write(result, i, Path(outs[i]))
    return [Path(o) for o in outs]


def read_record(run_dir: Path | str) -> dict:
    """The parsed `config.json` of a run directory, with clear errors for a missing or corrupt run."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise BarraxError(f"{str(run_dir)!r} is a file, not a run directory")
    if not run_dir.is_dir():
        raise BarraxError(f"run directory {str(run_dir)!r} does not exist")
    cfg = run_dir / "config.json"
    if not cfg.is_file():
        raise BarraxError(f"{str(run_dir)!r} is not a barrax run: it has no config.json")
    try:
        record = json.loads(cfg.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BarraxError(f"{cfg} is corrupt: {e}") from None
    if not isinstance(record, dict) or "method" not in record or "config" not in record:
        raise BarraxError(f"{cfg} is corrupt: expected an object with 'method' and 'config'")
    if record.get("format") != FORMAT_VERSION:
        raise BarraxError(f"{cfg} has format {record.get('format')!r}; this barrax reads format {FORMAT_VERSION}")
    return record


def read_config(run_dir: Path | str, record: dict, cls):
    """The run's config (dataclass `cls`) from its record: every field present and well-typed, and valid.

    Raises:
        BarraxError: a field is unknown, mistyped, missing (a record holds all of them) or out of its range.
    """
    from ._config import from_dict

    config = from_dict(cls, record["config"], f"{run_dir}/config.json:config", complete=True)
    config.validate()
    return config


def read_metrics(run_dir: Path | str) -> list[dict]:
    """The rows of a run's `metrics.jsonl` (empty if there is none)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise BarraxError(f"{path} is corrupt at line {i}: {e}") from None
    return rows


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_checkpoint(run_dir: Path, skeleton, name: str = "checkpoint.eqx"):
    """The run's `name` (an `.eqx` file) deserialised into `skeleton`'s structure.

    Raises:
        BarraxError: the file is missing, does not match the sha256 its run record holds (a changed byte), does not
            match the skeleton (truncated, or another config), or holds NaN or inf weights.
    """
    ckpt = Path(run_dir) / name
    if not ckpt.is_file():
        raise BarraxError(f"{run_dir} has no {name}")
    want = read_record(run_dir).get("checksums", {}).get(name)
    if want is not None and _sha256(ckpt) != want:
        raise BarraxError(f"{ckpt} is corrupt: its sha256 differs from the one in config.json (the file was changed)")
    try:
        model = eqx.tree_deserialise_leaves(ckpt, skeleton)
    except Exception as e:  # equinox raises several types for truncated or mismatched files
        raise BarraxError(f"{ckpt} is corrupt or does not match its config.json: {type(e).__name__}: {e}") from None
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(eqx.filter(model, eqx.is_array))):
        raise BarraxError(f"{ckpt} holds NaN or inf weights")
    return model


def load(run_dir: Path | str):
    """Restore a run: an object with `.certificate(obs)`, `.policy(obs)`, `.filter(key, obs, a)` and `.env_id`."""
    from .envs.registry import check_recipe
    from .methods import get  # the registry imports every method, which import this module

    record = read_record(run_dir)
    method = get(record["method"], "method in config.json")
    env = record["config"].get("env") if isinstance(record["config"], dict) else None
    if isinstance(env, str):  # one clear error if this process cannot make the run's system
        check_recipe(env, record.get("env_source"))
    return method.restore(Path(run_dir), record)


class Run:
    """The base of every method's run: its directory (`run_dir`, None for one made in memory), `metrics`, and what it
    serves: jitted, batched `certificate` and `policy`, and its fail-closed `filter` (`barrax.filters`), each checking
    the observation's shape against the system. Subclasses call `_serve` once their networks are loaded."""

    env_id: str
    run_dir: Path | None

    @property
    def metrics(self) -> list[dict]:
        """The rows of the run's `metrics.jsonl` ([] for a run made in memory)."""
        return read_metrics(self.run_dir) if self.run_dir else []

    def _serve(self, h, policy, safety_filter, obs_dim: int) -> None:
        self.obs_dim = int(obs_dim)
        self._h = jax.jit(over_leading_axes(h))
        self._pi = jax.jit(over_leading_axes(policy))
        self._filter = eqx.filter_jit(safety_filter.__call__)

    def _observations(self, obs, single: bool = False) -> jax.Array:
        """`obs` as float32 of shape (obs_dim,) (`single`) or (..., obs_dim); a `BarraxError` naming both shapes."""
        o = jnp.asarray(obs, jnp.float32)
        d = self.obs_dim
        if (o.shape != (d,)) if single else (o.ndim == 0 or o.shape[-1] != d):
            want = f"({d},)" if single else f"({d},) or a batch (..., {d})"
            raise BarraxError(f"{self.env_id} observations have shape {want}, got shape {o.shape}")
        return o

    def certificate(self, obs: ArrayLike) -> Float[Array, "*batch"]:
        """h(obs) >= 0 means certified safe; batched over leading axes (an empty batch gives an empty result).

        Raises:
            BarraxError: if the last axis of `obs` is not the system's observation size.
        """
        return self._h(self._observations(obs))

    def policy(self, obs: ArrayLike) -> Shaped[Array, "*batch_and_action"]:
        """The run's policy (its action); batched over leading axes.

        Raises:
            BarraxError: if the last axis of `obs` is not the system's observation size.
        """
        return self._pi(self._observations(obs))

    def filter(
        self, key: PRNGKeyArray, obs: ArrayLike, nominal_action: ArrayLike
    ) -> tuple[Shaped[Array, "*action"], dict[str, Array]]:
        """`(action, info)` for one observation: the nominal action unless the run's fail-closed filter rejects it
        (see its `safety_filter` and `barrax.filters`).

        Raises:
            BarraxError: for an observation or action of the wrong shape, or when the fallback has no finite
                in-space action (there is nothing safe to return).
        """
        action, info = self._filter(key, self._observations(obs, single=True), jnp.asarray(nominal_action))
        if bool(info["fallback_failed"]):
            raise BarraxError(f"{self.env_id}: the filter's fallback has no finite in-space action at observation {obs}")
        return action, info
