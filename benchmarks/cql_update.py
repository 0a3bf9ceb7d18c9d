"""CQL update throughput: updates per second of the jitted, scanned CQL update and its achieved GFLOP/s, as a
fraction of this machine's measured float32 matmul throughput.

Walker2d sizes (obs 17, actions 6), the rl-cbf-2 CQL (twin Q 3x256, policy 3x256, 10 sampled actions), batch 256
(`--hidden` and `--batch-size` change the nets and the batch, e.g. for a smoke test).
K updates run in one `lax.scan` (batches drawn inside from a device dataset, as in `cql.train`); the best of
`--repeats` timed runs counts (of `--matmul-repeats`, 10 by default, for the matmuls). FLOPs per update come from
XLA's cost analysis of ONE jitted update (`jax.jit(update).lower(...).compile().cost_analysis()["flops"]`; the
scan's while loop is not multiplied out by XLA, so the single update is analysed and multiplied by K),
cross-checked with an analytic count of the matmuls.
Peak: a jitted 2048x2048 @ 2048x2048 float32 matmul; also a chain of batch-256 x 256x256 matmuls (the shape of the
policy and target passes) and a 7936 x 256 @ 256x256 matmul (the 256 x (1 + 3*10) critic rows of the CQL term).
Every measurement runs on each device in turn (under `jax.default_device`): the first device of the default
platform (`jax.devices()`), and the CPU (`jax.devices("cpu")`) when the default is another platform, or the devices
`--devices` names (e.g. `cpu:0 cpu:1` with `XLA_FLAGS=--xla_force_host_platform_device_count=2`); a last table puts
each variant's time per update on every device next to the CPU's of the same run.
Run: `.venv/bin/python benchmarks/cql_update.py [--updates 20] [--repeats 3] [--devices gpu cpu]`.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from barrax.rl import _offline, cql

OBS, ACT, N_DATA = 17, 6, 100_000


def best_time(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile and warm up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def matmul_gflops(m: int, k: int, n: int, chain: int, repeats: int) -> float:
    """GFLOP/s of `chain` dependent (m, k) @ (k, n) float32 matmuls (k == n for a chain) in one jitted call."""
    x = jax.random.normal(jax.random.key(0), (m, k), jnp.float32)
    w = jax.random.normal(jax.random.key(1), (chain, k, n), jnp.float32) / np.sqrt(k)

    @jax.jit
    def run(x, w):
        for i in range(chain):
            x = x @ w[i]
        return x

    return 2.0 * m * k * n * chain / best_time(run, x, w, repeats=repeats) / 1e9


def dataset(key) -> dict[str, jax.Array]:
    k = jax.random.split(key, 5)
    return {
        "obs": jax.random.normal(k[0], (N_DATA, OBS)),
        "action": jax.random.uniform(k[1], (N_DATA, ACT), minval=-1.0, maxval=1.0),
        "reward": (jax.random.uniform(k[2], (N_DATA,)) > 0.05).astype(jnp.float32),
        "next_obs": jax.random.normal(k[3], (N_DATA, OBS)),
        "done": jax.random.bernoulli(k[4], 0.05, (N_DATA,)),
    }


def analytic_flops(cfg: cql.CQLConfig) -> float:
    """Matmul FLOPs of one update (2 m k n per matmul; backward = 2x forward), ignoring elementwise work."""

    def net(sizes):  # forward FLOPs per row
        return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    b, n = cfg.batch_size, cfg.n_actions
    critic = 2 * net([OBS + ACT, *cfg.critic_hidden, 1])  # twin, per row
    actor = net([OBS, *cfg.actor_hidden, 2 * ACT])
    flops = 3 * critic * b * (1 + 3 * n)  # the critic loss on the data and 3n sampled actions, forward + backward
    flops += 3 * actor * b + 2 * critic * b  # actor loss: actor fwd+bwd, critic fwd + input gradient
    flops += actor * 2 * b + critic * b  # the policy at s (repeats share it: vmap keeps it unbatched) and s'; target
    return float(flops)


def bench_update(cfg: cql.CQLConfig, data, updates: int, repeats: int) -> dict[str, float]:
    state = cql.init(jax.random.key(0), data, -1.0, 1.0, cfg)

    def one(s, data, k):  # the dataset is an argument, not a constant baked into the program
        k_batch, k_update = jax.random.split(k)
        return cql.update(s, _offline.sample(data, k_batch, cfg.batch_size), k_update, cfg)

    @eqx.filter_jit
    def scanned(s, data, key):
        s, m = jax.lax.scan(lambda s_, k: one(s_, data, k), s, jax.random.split(key, updates))
        return s, m["critic_loss"][-1]

    cost = jax.jit(one).lower(state, data, jax.random.key(1)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    xla_flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    seconds = best_time(scanned, state, data, jax.random.key(2), repeats=repeats)
    per_second = updates / seconds
    flops = xla_flops if np.isfinite(xla_flops) and xla_flops > 0 else analytic_flops(cfg)
    return {
        "updates_per_s": per_second,
        "ms_per_update": 1e3 / per_second,
        "xla_gflop": xla_flops / 1e9,
        "analytic_gflop": analytic_flops(cfg) / 1e9,
        "gflops": flops * per_second / 1e9,
    }


def default_devices() -> list[jax.Device]:
    """The first device of the default platform, then the first CPU if the default platform is another one."""
    first = jax.devices()[0]
    return [first] if first.platform == "cpu" else [first, jax.devices("cpu")[0]]


def device(name: str) -> jax.Device:
    """`platform` or `platform:index` (e.g. `gpu`, `cpu:1`) as a JAX device."""
    platform, _, index = name.partition(":")
    return jax.devices(platform)[int(index or 0)]


def widths(hidden: tuple[int, ...]) -> str:
    """`(256, 256, 256)` as `3x256`, `(64, 32)` as `64-32`."""
    return f"{len(hidden)}x{hidden[0]}" if len(set(hidden)) == 1 else "-".join(map(str, hidden))


def on_device(dev: jax.Device, variants, args) -> dict[str, dict[str, float]]:
    """The matmul peaks and every variant's update measured on `dev`, printed; returns each variant's figures."""
    reps = args.matmul_repeats
    with jax.default_device(dev):
        peak = matmul_gflops(2048, 2048, 2048, 1, reps)
        chain256 = matmul_gflops(256, 256, 256, 8, reps)
        cql_rows = matmul_gflops(256 * 31, 256, 256, 4, reps)
        print(f"\n{dev.platform}:{dev.id} ({dev.device_kind}): float32 matmul throughput (jitted, best of {reps})")
        print(f"  2048x2048 @ 2048x2048           {peak:8.1f} GFLOP/s  (the peak used below)")
        print(f"  256x256 @ 256x256, chain of 8   {chain256:8.1f} GFLOP/s  ({chain256 / peak:5.1%} of peak)")
        print(f"  7936x256 @ 256x256, chain of 4  {cql_rows:8.1f} GFLOP/s  ({cql_rows / peak:5.1%} of peak)")
        data = _offline.to_device(dataset(jax.random.key(0)))
        c = variants[0][1]
        nets = f"Q {widths(c.critic_hidden)} twin, policy {widths(c.actor_hidden)}"
        print(f"CQL update, obs {OBS}, act {ACT}, {nets}, {c.n_actions} actions, batch {c.batch_size}; scan of K={args.updates}")
        head = f"{'variant':42s} {'updates/s':>10s} {'ms/update':>10s} {'GFLOP/upd (XLA / analytic)':>27s}"
        print(f"{head} {'GFLOP/s':>8s} {'of peak':>8s}")
        results = {}
        for name, cfg in variants:
            r = results[name] = bench_update(cfg, data, args.updates, args.repeats)
            gf = f"{r['xla_gflop']:.2f} / {r['analytic_gflop']:.2f}"
            print(
                f"{name:42s} {r['updates_per_s']:10.1f} {r['ms_per_update']:10.1f} {gf:>27s} {r['gflops']:8.1f} "
                f"{r['gflops'] / peak:8.1%}"
            )
    return results


def comparison(results: dict[str, dict[str, dict[str, float]]]) -> str:
    """Each variant's ms per update on every device, and the first CPU device's time / this device's."""
    cpu = next((d for d in results if d.startswith("cpu:")), None)
    lines = [f"{'variant':42s} {'device':8s} {'ms/update':>10s} {'speed-up vs CPU':>16s}"]
    for name in next(iter(results.values())):
        for dev, per_variant in results.items():
            ms = per_variant[name]["ms_per_update"]
            ratio = "-" if cpu is None else f"{results[cpu][name]['ms_per_update'] / ms:.2f}x"
            lines.append(f"{name:42s} {dev:8s} {ms:10.2f} {ratio:>16s}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=20, help="updates per timed scan (K)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--matmul-repeats", type=int, default=10, help="timed calls of each matmul (best counts)")
    parser.add_argument("--no-variants", action="store_true", help="only the default update (no fused / batch 1024)")
    parser.add_argument("--devices", nargs="+", help="devices as platform:index (default: the default one and the CPU)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256], help="hidden widths of Q and policy")
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()
    devices = [device(d) for d in args.devices] if args.devices else default_devices()
    print(
        f"jax {jax.__version__}, devices {[str(d) for d in jax.devices()]}, {os.cpu_count()} CPUs, load average {os.getloadavg()}"
    )
    hidden = tuple(args.hidden)
    base = cql.CQLConfig(actor_hidden=hidden, critic_hidden=hidden, batch_size=args.batch_size)
    variants = [("default (twin critics one after the other)", base)]
    if not args.no_variants:
        variants += [
            ("fused twin critics (vmap, stacked params)", replace(base, fused_critics=True)),
            (f"default critics, batch {4 * base.batch_size}", replace(base, batch_size=4 * base.batch_size)),
        ]
    results = {f"{d.platform}:{d.id}": on_device(d, variants, args) for d in devices}
    print("\nCQL update per device (speed-up: the first CPU device's time per update / this one's)")
    print(comparison(results))


if __name__ == "__main__":
    main()
