"""Where, how and with what an experiment report was made: `provenance`, the `provenance` key of its `results.json`
(`barrax.runs.RunWriter` stamps it at commit; `scripts/results_pages.py` heads each results page with it)."""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import jax

HERE = Path(__file__).resolve().parent
"""The barrax package directory: the checkout whose commit a report states."""


def provenance(started: float, finished: float | None = None) -> dict:
    """Where, how and with what an experiment report was made.

    `started` and `finished` are `time.time()` values (`finished` defaults to now). Never raises: a field that cannot
    be read is None. The keys (all always present):

    - `barrax_version`, `jax_version`, `python`: versions.
    - `git`: `{"commit": HEAD, "dirty": bool}` of the checkout holding this barrax package (`git rev-parse HEAD` and
      `git status --porcelain` run in its directory; dirty counts untracked, non-ignored files too), or None when
      the package is not in a git checkout or git is missing.
    - `command`: the command line, `sys.argv` shell-quoted and joined, its program shown as `barrax` when it is the
      barrax CLI (`barrax` or `python -m barrax`), else by its base name (e.g. `pytest` in a test).
    - `hardware`: `machine` (platform), `cpu_model` (/proc/cpuinfo `model name`), `cpu_count` (logical CPUs),
      `cpus_usable` (those this process may run on, e.g. 1 under `taskset -c 0`), `memory_total_bytes`
      (/proc/meminfo `MemTotal`), `jax_backend` and `jax_devices` (the sorted distinct device kinds).
    - `started`, `finished`: UTC ISO 8601 times; `wall_time_s`: finished - started, seconds.
    """
    from . import __version__

    finished = time.time() if finished is None else finished
    return {
        "barrax_version": __version__,
        "jax_version": jax.__version__,
        "python": platform.python_version(),
        "git": _git_state(),
        "command": _command(),
        "hardware": _hardware(),
        "started": _iso(started),
        "finished": _iso(finished),
        "wall_time_s": round(finished - started, 3),
    }


def _git(*args: str) -> str | None:
    """`git ARGS` run in the package's directory: its stdout, or None if git fails or is missing."""
    try:
        done = subprocess.run(["git", *args], cwd=HERE, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def _git_state() -> dict | None:
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return None
    status = _git("status", "--porcelain")
    return {"commit": commit.strip(), "dirty": bool(status and status.strip())}


def _command() -> str:
    """`sys.argv` shell-quoted, its program shown as `barrax` for the barrax CLI."""
    program = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    if program == "barrax" or (program == "__main__.py" and Path(sys.argv[0]).resolve().parent == HERE):
        program = "barrax"
    argv = [program, *sys.argv[1:]] if not program.startswith("-") else ["python", *sys.argv]  # python -c / -m
    return shlex.join(argv)


def _proc_field(path: str, key: str) -> str | None:
    """The value of `key: value` in a /proc file, or None."""
    try:
        for line in Path(path).read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == key:
                return value.strip()
    except OSError:
        pass
    return None


def _hardware() -> dict:
    mem = _proc_field("/proc/meminfo", "MemTotal")  # "16314744 kB"
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    try:
        backend, kinds = jax.default_backend(), sorted({d.device_kind for d in jax.devices()})
    except Exception:  # provenance never fails a finished report
        backend, kinds = None, None
    return {
        "machine": platform.machine() or None,
        "cpu_model": _proc_field("/proc/cpuinfo", "model name"),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "memory_total_bytes": int(mem.split()[0]) * 1024 if mem and mem.split()[0].isdigit() else None,
        "jax_backend": backend,
        "jax_devices": kinds,
    }


def _iso(t: float) -> str:
    return datetime.datetime.fromtimestamp(t, datetime.UTC).isoformat(timespec="seconds")


__all__ = ["provenance"]
