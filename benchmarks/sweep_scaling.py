"""Sweep scaling: the wall time of a `barrax sweep` on a local Ray against the same cells run one after the other.

Both run the same grid (svf on cartpole-balance, 2 values of `dqn.total_steps` x 2 seeds by default) in fresh
directories, in this one invocation: first each cell as its own `barrax train` process, one after the other (what a
user does without a sweep), then the sweep (one Ray task per cell, `--cpus-per-task` each). Prints both wall times
and their ratio (the issue's bar: the sweep within 1.2x of the sequential cells on this machine's 2 cores).
Run: `.venv/bin/python benchmarks/sweep_scaling.py [--steps 20000 40000] [--seeds 0 1]`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def barrax(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "barrax", *args], check=True, capture_output=True, text=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, nargs="+", default=[20_000, 40_000], help="dqn.total_steps values")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--cpus-per-task", type=float, default=1.0)
    a = p.parse_args()
    common = ["--set", "dqn.learning_starts=1000", "--set", "eval_episodes=20", "--set", "coverage_samples=2000"]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for steps in a.steps:
            for seed in a.seeds:
                out = Path(tmp) / "sequential" / f"{steps}-{seed}"
                flags = ["--dqn.total-steps", str(steps), "--dqn.learning-starts", "1000", "--eval-episodes", "20"]
                barrax("train", "svf", "--seed", str(seed), *flags, "--coverage-samples", "2000", "--out", str(out))
        sequential = time.perf_counter() - t0
        t0 = time.perf_counter()
        grid = ["--set", "dqn.total_steps=" + ",".join(map(str, a.steps)), *common]
        seeds = ["--seeds", *map(str, a.seeds)]
        barrax("sweep", "svf", *seeds, *grid, "--cpus-per-task", str(a.cpus_per_task), "--out", str(Path(tmp) / "sweep"))
        swept = time.perf_counter() - t0
        record = json.loads((Path(tmp) / "sweep" / "sweep.json").read_text())
    cells = len(a.steps) * len(a.seeds)
    print(f"{cells} svf cells (total_steps {a.steps}, seeds {a.seeds}); Ray {record['executor']['ray_version']}, ", end="")
    print(f"resources {record['executor']['resources'].get('CPU')} CPUs, {a.cpus_per_task} per task")
    print(f"one after the other (barrax train each): {sequential:8.1f} s")
    print(f"barrax sweep (local Ray):                {swept:8.1f} s")
    print(f"ratio sweep / sequential:                {swept / sequential:8.2f}")


if __name__ == "__main__":
    main()
