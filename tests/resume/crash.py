"""The crash tests' tools: train a run in a subprocess killed with SIGKILL at chosen points (`BARRAX_FAULT`), resume
it until it finishes, and compare it with an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from barrax.checkpoints import Checkpointing, Checkpoints
from barrax.runs import is_unfinished

KILLS = ("kill-after-save:1", "kill-during:2")
"""A kill at a chunk boundary (right after chunk 1's checkpoint), then one while chunk 2 computes (chunk 1 resumed)."""


def barrax(*args: str, fault: str | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    """`python -m barrax ARGS` in a subprocess (with `BARRAX_FAULT=fault`)."""
    env = dict(os.environ)
    env.pop("BARRAX_FAULT", None)
    if fault:
        env["BARRAX_FAULT"] = fault
    return subprocess.run([sys.executable, "-m", "barrax", *args], capture_output=True, text=True, timeout=timeout, env=env)


def killed_and_resumed(args: list[str], out: Path, kills: tuple[str, ...] = KILLS) -> list[int]:
    """Train `barrax train ARGS --out OUT --resume --checkpoint-every 1`, killed by each of `kills` in turn and
    resumed, then resumed to the end. Returns the newest checkpoint's chunk count after each kill."""
    args = [*args, "--out", str(out), "--resume", "--checkpoint-every", "1"]
    at = []
    for fault in kills:
        proc = barrax(*args, fault=fault)
        assert proc.returncode == -signal.SIGKILL, (fault, proc.returncode, proc.stderr[-3000:])
        assert is_unfinished(out) and not (out / "config.json").exists()
        at.append(latest(out))
    proc = barrax(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return at


def latest(out: Path) -> int | None:
    with Checkpoints(Checkpointing.of(out)) as ck:
        return ck.latest()


def final_arrays(out: Path) -> list[np.ndarray]:
    """Every array of the run's final training checkpoint (its Orbax step directory), read without a skeleton."""
    import orbax.checkpoint as ocp

    step = latest(out)
    assert step is not None
    path = (out / "training" / "checkpoints" / str(step) / "arrays").absolute()
    tree = ocp.StandardCheckpointer().restore(path)
    leaves = [tree[k] for k in sorted(tree, key=int)] if isinstance(tree, dict) else list(tree)
    import jax

    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x) for x in leaves]


def assert_same_run(a: Path, b: Path) -> None:
    """`eval.json` identical, and the final checkpoints' arrays bit-identical."""
    assert json.loads((a / "eval.json").read_text()) == json.loads((b / "eval.json").read_text())
    xs, ys = final_arrays(a), final_arrays(b)
    assert len(xs) == len(ys) and len(xs) > 0
    for x, y in zip(xs, ys, strict=True):
        np.testing.assert_array_equal(x, y)
