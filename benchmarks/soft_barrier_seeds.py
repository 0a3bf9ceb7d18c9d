"""Soft barriers (Algorithm 1): the training loop vmapped over seeds against the same seeds one after another.

Both arms run `soft_barrier.train.train_seeds` on the quick preset of a system with a short final evaluation
(`final_*`, `bound_*`, `eval_episodes` shrunk: the evaluation is per seed in both arms and is not what is compared):
one call with all seeds (the loop's iteration is one vmapped, jitted body) and one call per seed. Each arm is run
once to compile and then timed; the loop's wall time (`evaluation["train_time"]`) is compared.
Run: `.venv/bin/python benchmarks/soft_barrier_seeds.py [--env sde2d] [--seeds 3] [--iterations 3]`.
"""

from __future__ import annotations

import argparse
import dataclasses

from barrax.soft_barrier import train as sbt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="sde2d", choices=sbt.SYSTEMS)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=3)
    args = ap.parse_args()
    base = sbt.preset("quick", args.env)
    cfg = sbt.preset(
        "quick",
        args.env,
        iterations=args.iterations,
        final_episodes=8,
        final_model_steps=20,
        bound_trajectories=20,
        eval_episodes=20,
        bound_barrier=dataclasses.replace(base.bound_barrier, steps=20, rollouts=8),
    )
    seeds = tuple(range(args.seeds))

    def together() -> float:
        return sbt.train_seeds(cfg, seeds)[0].evaluation["train_time"]

    def apart() -> float:
        return sum(sbt.train_seeds(cfg, (s,))[0].evaluation["train_time"] for s in seeds)

    together(), apart()  # compile both bodies
    t_together, t_apart = together(), apart()
    print(f"{args.env}, quick, {args.iterations} iterations, {args.seeds} seeds: loop wall time")
    print(f"  vmapped over seeds : {t_together:7.1f} s")
    print(f"  one seed at a time : {t_apart:7.1f} s")
    print(f"  speed-up           : {t_apart / t_together:7.2f}x")


if __name__ == "__main__":
    main()
