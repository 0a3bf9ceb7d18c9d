"""Checkpointing's cost: the same training run without checkpoints, at the default interval, and at every chunk.

For each resumable method (`Method.resumable`: its `train_run` takes `checkpointing`), in one process, the same
config and seed are trained by `train_run` into fresh directories with `checkpointing=None`,
`Checkpointing.of(out, DEFAULT_EVERY)` and `Checkpointing.of(out, "1")` (every chunk), in that order, `--repeats`
times, after one untimed run without checkpoints (so that the programs every arm shares, e.g. the evaluation's,
are compiled before the first timed run); each arm's fastest run counts.

Reported per arm: the training time (from the call to the last `progress` call, which comes after the last chunk
and its checkpoint: evaluation and writing the run excluded), the whole `train_run`, both as ratios to the run
without checkpoints, the number of checkpoints written, the time per save (each `barrax.checkpoints.Checkpoints.save`
that wrote a step, timed around the call) and the size of one checkpoint on disk. The projected overhead at the
default interval is the time per save / the interval: the fraction of every interval of training spent saving,
whatever the run's length.
Run: `nice -n 10 taskset -c 1 .venv/bin/python benchmarks/checkpoint_overhead.py [--methods svf] [--budget quick]`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from devices import config_and_options

from barrax.checkpoints import DEFAULT_EVERY, TRAINING_DIR, Checkpointing, Checkpoints, Interval
from barrax.methods import METHODS

ARMS = {"none": None, "default": DEFAULT_EVERY, "every chunk": "1"}
"""The arms: no checkpoints, the default `--checkpoint-every`, and a checkpoint after every chunk."""


@contextmanager
def timed_saves() -> Iterator[list[float]]:
    """While the block runs, the seconds of every `Checkpoints.save` call that wrote a new step."""
    seconds: list[float] = []
    original = Checkpoints.save

    def save(self: Checkpoints, done: int, state: Any, rows: list[dict]) -> None:
        new = done not in self.manager.all_steps()
        start = time.perf_counter()
        original(self, done, state, rows)
        if new:
            seconds.append(time.perf_counter() - start)

    Checkpoints.save = save
    try:
        yield seconds
    finally:
        Checkpoints.save = original


def size_of(path: Path) -> int:
    """Bytes of every file under `path`."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def one_run(name: str, config: Any, options: dict[str, Any], every: str | None, out: Path) -> dict[str, Any]:
    """Train `name` into `out` with checkpoints `every` (None: none): times, saves and the checkpoint's size."""
    last = [0.0]

    def progress(*_):
        last[0] = time.perf_counter()

    ck = None if every is None else {"checkpointing": Checkpointing.of(out, every)}
    with timed_saves() as saves:
        start = time.perf_counter()
        METHODS[name].train_run(config, 0, out, False, progress, **options, **(ck or {}))
        total = time.perf_counter() - start
    steps = sorted((out / TRAINING_DIR / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    return {
        "train_s": last[0] - start,
        "total_s": total,
        "saves": len(saves),
        "save_s": saves,
        "checkpoint_bytes": size_of(steps[-1]) if steps else 0,
    }


def measure(name: str, budget: str, repeats: int, tmp: Path) -> dict[str, Any]:
    """Every arm `repeats` times for method `name` (arms interleaved); the fastest run of each arm and all times."""
    config, options = config_and_options(name, budget, tmp / "data")
    one_run(name, config, options, None, tmp / f"{name}-warm-up")  # the programs every arm shares, compiled once
    runs: dict[str, list[dict[str, Any]]] = {arm: [] for arm in ARMS}
    for r in range(repeats):
        for arm, every in ARMS.items():
            runs[arm].append(one_run(name, config, options, every, tmp / f"{name}-{arm.replace(' ', '-')}-{r}"))
    best = {arm: min(rs, key=lambda x: x["train_s"]) for arm, rs in runs.items()}
    save_s = [s for rs in runs.values() for x in rs for s in x["save_s"]]
    per_save = statistics.median(save_s) if save_s else float("nan")
    interval = Interval.parse(DEFAULT_EVERY)
    if interval.seconds is not None:
        projected = per_save / interval.seconds
    else:  # an interval in chunks: a chunk's time from the run with a checkpoint after each one
        every = best["every chunk"]
        projected = per_save / (interval.chunks or 1) / (every["train_s"] / max(every["saves"], 1))
    return {
        "method": name,
        "budget": budget,
        "best": best,
        "all": runs,
        "median_save_s": per_save,
        "projected_overhead": projected,
    }


def report(m: dict[str, Any]) -> str:
    """One method's figures as text."""
    base = m["best"]["none"]
    lines = [
        f"{m['method']} ({m['budget']}), fastest of {len(m['all']['none'])} per arm",
        f"  {'arm':12s} {'train s':>9s} {'/ none':>7s} {'train_run s':>12s} {'/ none':>7s} {'saves':>6s} {'s per save':>11s} "
        f"{'MiB per checkpoint':>19s}",
    ]
    for arm, b in m["best"].items():
        per = statistics.median(b["save_s"]) if b["save_s"] else float("nan")
        lines.append(
            f"  {arm:12s} {b['train_s']:9.1f} {b['train_s'] / base['train_s']:7.3f} {b['total_s']:12.1f} "
            f"{b['total_s'] / base['total_s']:7.3f} {b['saves']:6d} {per:11.3f} {b['checkpoint_bytes'] / 2**20:19.2f}"
        )
    lines.append(
        f"  projected overhead at the default interval ({DEFAULT_EVERY}): {m['median_save_s']:.3f} s per save / interval "
        f"= {m['projected_overhead']:.2%}"
    )
    return "\n".join(lines)


def main() -> None:
    resumable = [name for name, m in METHODS.items() if m.resumable]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=resumable, choices=resumable)
    parser.add_argument("--budget", choices=("tiny", "quick"), default="quick")
    parser.add_argument("--repeats", type=int, default=1, help="runs of every arm (interleaved); the fastest counts")
    parser.add_argument("--out", type=Path, help="also write every measurement as JSON here")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.methods:
            results.append(measure(name, args.budget, args.repeats, Path(tmp)))
            print(report(results[-1]), flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
