"""Algorithm 1's iteration (`certify._chunk`) with and without the chains' density cache, in one process.

The cache skips the MALA chains' re-evaluation on entry when h did not move in the previous iteration (no
counterexample), half of a one-step MALA call. Two regimes on cartpole-move's state box, with the quick preset's
networks and 1,000 chains: `clean` (eps = -100, so no chain is a counterexample and h never moves, as in most of a
cart-pole epoch) and `counterexamples` (eps = 0.01 with an untrained h, so h moves every iteration and the cache
is never used: the two must cost the same). Chunks are timed alternately, so shared cores slow both alike.
Run: `.venv/bin/python benchmarks/certify_iteration.py [--iters 200] [--repeats 5]`.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from barrax.crabs import certify, cotrain, mala
from barrax.crabs.certificate import Barrier
from barrax.envs import make_jax
from barrax.models import ensemble as ens
from barrax.rl import sac


def setup(chains: int):
    cfg = cotrain.preset("quick")
    env = make_jax("cartpole-move")
    spec, keys = env.spec, jax.random.split(jax.random.key(0), 4)
    low, high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
    model = ens.init(keys[0], spec.dim, 1, cfg.model)
    actor = sac.init(keys[1], spec.dim, env.action_space.low, env.action_space.high, cfg.sac).actor
    h = Barrier(spec, env.reset(jax.random.key(0)).s, cfg.barrier.hidden, key=keys[2])
    chains = mala.init(keys[3], low, high, mala.MalaConfig(chains=chains))
    return cfg, h, model, actor, chains, low, high


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chains", type=int, default=1000)
    args = parser.parse_args()
    cfg, h, model, actor, chains, low, high = setup(args.chains)
    params, static = certify._split(h)
    opt_state = certify.optimizer(cfg.barrier.lr, cfg.barrier.weight_decay).init(params)
    pool = (h.s0[None], jnp.zeros(1, bool))
    print(f"{args.chains} chains, {args.iters} iterations per chunk, best of {args.repeats}")
    for regime, eps in (("clean", -100.0), ("counterexamples", 0.01)):
        hyper = dict(certify._hyper(cfg.barrier), eps=jnp.float32(eps))

        def chunk(cache: bool, key, hyper=hyper):
            out = certify._chunk(
                params, static, opt_state, h, model, actor, chains, pool, key, low, high, hyper,
                cfg.barrier.max_counterexamples, cfg.mala, args.iters, cache,
            )  # fmt: skip
            jax.block_until_ready(out)
            return out[3]

        best = {True: float("inf"), False: float("inf")}
        for cache in best:
            counts = chunk(cache, jax.random.key(0))  # compile
        for r in range(args.repeats):
            for cache in best:
                t = time.perf_counter()
                chunk(cache, jax.random.key(r + 1))
                best[cache] = min(best[cache], time.perf_counter() - t)
        per = {c: 1e3 * t / args.iters for c, t in best.items()}
        print(
            f"  {regime:16s} counterexample iterations {int(jnp.sum(counts > 0))}/{args.iters}: "
            f"{per[False]:6.2f} ms -> {per[True]:6.2f} ms per iteration with the cache ({per[False] / per[True]:.2f}x)"
        )


if __name__ == "__main__":
    main()
