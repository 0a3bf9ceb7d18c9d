"""The CLI's persistent XLA compilation cache: the same command run twice in fresh processes, cold then warm.

Both runs get the same new, empty cache directory (`JAX_COMPILATION_CACHE_DIR`), so the first compiles everything and
writes it, and the second loads what it can. Their wall times (process start to exit) are compared. The default
command is a one-epoch CRABS run on pendulum-upright at the quick preset with small budgets.
Run: `.venv/bin/python benchmarks/compilation_cache.py [-- barrax args...]`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

DEFAULT = [
    "train", "crabs", "--env", "pendulum-upright", "--preset", "quick", "--epochs", "1",
    "--sac-updates", "200", "--q-warmup", "200", "--barrier.max-iters", "400",
]  # fmt: skip


def timed(args: list[str], cache: str, out: str) -> float:
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "barrax.cli", *args, "--out", out], env=env, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    args = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else DEFAULT
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "xla")
        cold = timed(args, cache, os.path.join(tmp, "cold"))
        warm = timed(args, cache, os.path.join(tmp, "warm"))
        size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(cache) for f in fs)
    print(f"barrax {' '.join(args)}")
    print(f"  cold cache : {cold:7.1f} s")
    print(f"  warm cache : {warm:7.1f} s   ({size / 2**20:.0f} MiB of programs)")
    print(f"  speed-up   : {cold / warm:7.2f}x")


if __name__ == "__main__":
    main()
