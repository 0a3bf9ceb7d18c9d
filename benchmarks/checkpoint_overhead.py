"""Checkpointing's cost: the same training run without checkpoints, at the default interval, and at every chunk.

For each resumable method (`Method.resumable`: its `train_run` takes `checkpointing`), in one process, the same
config and seed are trained by `train_run` into fresh directories with `checkpointing=None`,
`Checkpointing.of(out, DEFAULT_EVERY)` and `Checkpointing.of(out, "1")` (every chunk), in that order, `--repeats`
times, after one untimed run without checkpoints (so that the programs every arm shares, e.g. the evaluation's,
are compiled before the first timed run); each arm's fastest run counts.

Reported per arm: the training time, wall and this process's CPU time (from the call to the last `progress`
call, which comes after the last chunk and its checkpoint: evaluation and writing the run excluded), each as a
ratio to the run without checkpoints; the number of checkpoints written and the time per save (each
`barrax.checkpoints.Checkpoints.save` that wrote a step, timed around the call); the fraction of the training time
spent checkpointing in the same run (the saves, and opening and closing the Orbax checkpoint directory: a ratio
that the machine's load changes far less than the ratio of two runs); the size of one checkpoint on disk. The
projected overhead at the default interval is the median time per save / the interval: the fraction of every
interval of training spent saving, whatever the run's length. The whole `train_run` is in the JSON (`total_s`).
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
def timed_checkpoints() -> Iterator[dict[str, Any]]:
    """While the block runs: the seconds of every `Checkpoints.save` call that wrote a new step (`save_s`), and of
    opening and closing the checkpoint directory (`open_s`: the Orbax manager's set-up and `close`)."""
    timing: dict[str, Any] = {"save_s": [], "open_s": 0.0}
    save, init, close = Checkpoints.save, Checkpoints.__init__, Checkpoints.__exit__

    def timed_save(self: Checkpoints, done: int, state: Any, rows: list[dict]) -> None:
        new = done not in self.manager.all_steps()
        start = time.perf_counter()
        save(self, done, state, rows)
        if new:
            timing["save_s"].append(time.perf_counter() - start)

    def timed_init(self: Checkpoints, spec: Checkpointing) -> None:
        start = time.perf_counter()
        init(self, spec)
        timing["open_s"] += time.perf_counter() - start

    def timed_close(self: Checkpoints, *exc) -> None:
        start = time.perf_counter()
        close(self, *exc)
        timing["open_s"] += time.perf_counter() - start

    Checkpoints.save, Checkpoints.__init__, Checkpoints.__exit__ = timed_save, timed_init, timed_close
    try:
        yield timing
    finally:
        Checkpoints.save, Checkpoints.__init__, Checkpoints.__exit__ = save, init, close


def size_of(path: Path) -> int:
    """Bytes of every file under `path`."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def one_run(name: str, config: Any, options: dict[str, Any], every: str | None, out: Path) -> dict[str, Any]:
    """Train `name` into `out` with checkpoints `every` (None: none): times, saves and the checkpoint's size."""
    last = [0.0, 0.0]

    def progress(*_):
        last[:] = [time.perf_counter(), time.process_time()]

    ck = {} if every is None else {"checkpointing": Checkpointing.of(out, every)}
    with timed_checkpoints() as timing:
        start, cpu = time.perf_counter(), time.process_time()
        METHODS[name].train_run(config, 0, out, False, progress, **options, **ck)
        total = time.perf_counter() - start
    steps = sorted((out / TRAINING_DIR / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    train = last[0] - start
    return {
        "train_s": train,
        "train_cpu_s": last[1] - cpu,
        "total_s": total,
        "saves": len(timing["save_s"]),
        "save_s": timing["save_s"],
        "open_s": timing["open_s"],
        "checkpointing_fraction": (sum(timing["save_s"]) + timing["open_s"]) / train,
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
        f"  {'arm':12s} {'train s':>8s} {'/ none':>6s} {'train CPU s':>11s} {'/ none':>6s} {'saves':>5s} {'s per save':>10s} "
        f"{'checkpointing / train':>21s} {'MiB per checkpoint':>18s}",
    ]
    for arm, b in m["best"].items():
        per = statistics.median(b["save_s"]) if b["save_s"] else float("nan")
        lines.append(
            f"  {arm:12s} {b['train_s']:8.1f} {b['train_s'] / base['train_s']:6.3f} {b['train_cpu_s']:11.1f} "
            f"{b['train_cpu_s'] / base['train_cpu_s']:6.3f} {b['saves']:5d} {per:10.3f} {b['checkpointing_fraction']:21.2%} "
            f"{b['checkpoint_bytes'] / 2**20:18.2f}"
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
