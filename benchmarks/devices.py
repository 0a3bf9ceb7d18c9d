"""Any device: one training run per method on every platform JAX offers, wall times and the ratio to the CPU.

For each registered method (`barrax.methods.METHODS`) and each device, the method's `train_run` writes a run into a
temporary directory under `jax.default_device(device)`, so every array the run creates and every program it runs
lands on that device. The wall time is the whole `train_run`: compiling, training, evaluating, writing the run (a
program compiled for one device is compiled again for the next). The `arrays on` column lists the devices that the
returned run's arrays live on, as a check that the run stayed where it was put.

Devices: the first device of the default platform (`jax.devices()`), and the CPU (`jax.devices("cpu")`) when the
default is another platform; `--devices` names others, e.g. `cpu:0 cpu:1` with
`XLA_FLAGS=--xla_force_host_platform_device_count=2`. Budgets: `quick` is each method's quick preset (minutes per
method on 2 cores); `tiny` is seconds per method, a smoke test of the script. svf-offline's dataset is made before
any timing (the user's data cache for `quick`, the temporary directory for `tiny`): collecting it is gymnasium's
MuJoCo on the host, whatever the device.
Run: `.venv/bin/python benchmarks/devices.py [--methods svf crabs] [--budget quick] [--out devices.json]`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import jax

from barrax.methods import METHODS

TINY: dict[str, dict[str, Any]] = {
    "svf": {
        "dqn": {"total_steps": 6_000, "learning_starts": 1_000, "chunk_steps": 3_000},
        "eval_episodes": 4,
        "coverage_samples": 500,
    },
    "crabs-pretrain": {"steps": 200, "samples": 2_000},
    "crabs": {
        "epochs": 1,
        "init_episodes": 8,
        "bc_steps": 300,
        "model_init_steps": 300,
        "pretrain_iters": 200,
        "label_steps": 200,
        "label_samples": 2_000,
        "label_horizon": 50,
        "barrier": {"max_iters": 200, "burn_in": 100},
        "mala": {"chains": 200},
        "sac_updates": 200,
        "q_warmup": 200,
        "eval_episodes": 2,
        "explore_noisy": 1,
        "explore_uniform": 1,
    },
    "soft-barrier": {
        "iterations": 2,
        "real_episodes": 4,
        "policy_steps": 2,
        "policy_rollouts": 8,
        "final_episodes": 4,
        "final_model_steps": 50,
        "bound_trajectories": 20,
        "eval_episodes": 20,
        "model": {"steps": 20},
        "barrier": {"steps": 10, "rollouts": 4},
        "bound_barrier": {"steps": 20, "rollouts": 4},
    },
    "svf-offline": {
        "cql": {"num_updates": 200, "chunk_updates": 100, "actor_hidden": (32, 32), "critic_hidden": (64, 64)},
        "eval_episodes": 3,
        "validity_states": 40,
        "checkpoints": 2,
    },
}
"""Each method's changes to its quick preset for the `tiny` budget (the test suite's tiny budgets)."""

TINY_DATASET_SIZE = 300
"""Transitions per kind of svf-offline's dataset at the `tiny` budget."""


def default_devices() -> list[jax.Device]:
    """The first device of the default platform, then the first CPU if the default platform is another one."""
    first = jax.devices()[0]
    return [first] if first.platform == "cpu" else [first, jax.devices("cpu")[0]]


def device(name: str) -> jax.Device:
    """`platform` or `platform:index` (e.g. `gpu`, `cpu:1`) as a JAX device."""
    platform, _, index = name.partition(":")
    return jax.devices(platform)[int(index or 0)]


def config_and_options(name: str, budget: str, data: Path) -> tuple[Any, dict[str, Any]]:
    """The config `name` trains at `budget`, and the extra `train_run` keywords (svf-offline's dataset root)."""
    method = METHODS[name]
    preset = "quick" if "quick" in method.presets else None
    config = method.config(preset, None, **(TINY.get(name, {}) if budget == "tiny" else {}))
    if name != "svf-offline":
        return config, {}
    from dataclasses import replace

    from barrax.svf import datasets

    root = data if budget == "tiny" else None
    size = TINY_DATASET_SIZE if budget == "tiny" else None
    did = datasets.make_dataset(f"{config.env}-{config.dataset}", config.data_preset, size=size, root=root, log=lambda *a: None)
    return replace(config, source=did), {"root": root}


def array_devices(run: Any) -> str:
    """The devices of the arrays the run object holds, e.g. `cpu:0` ('-' if it holds none)."""
    leaves = jax.tree.leaves(vars(run))
    found = {f"{d.platform}:{d.id}" for x in leaves if isinstance(x, jax.Array) for d in x.devices()}
    return " ".join(sorted(found)) or "-"


def timed_run(name: str, config: Any, options: dict[str, Any], dev: jax.Device, out: Path) -> dict[str, Any]:
    """Train `name` once on `dev` into `out`: the wall time, this process's CPU time (every thread's; a device's own
    time is not in it) and where the run's arrays are."""
    with jax.default_device(dev):
        start, cpu = time.perf_counter(), time.process_time()
        run, _ = METHODS[name].train_run(config, 0, out, False, None, **options)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    where = {"device": f"{dev.platform}:{dev.id}", "kind": dev.device_kind, "on": array_devices(run)}
    return {"method": name, **where, "seconds": seconds, "cpu_seconds": cpu}


def with_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each row with `speedup` = the same method's wall time on the first CPU device / this row's (None without one)."""
    cpu = {}
    for r in rows:
        if r["device"].startswith("cpu:"):
            cpu.setdefault(r["method"], r["seconds"])
    return [dict(r, speedup=cpu[r["method"]] / r["seconds"] if r["method"] in cpu else None) for r in rows]


def table(rows: list[dict[str, Any]]) -> str:
    """The rows as a text table: wall time, process CPU time, speed-up (the CPU device's wall time / this one's), and
    where the arrays were."""
    head = f"{'method':16s} {'device':8s} {'kind':20s} {'wall s':>8s} {'CPU time s':>10s} {'speed-up vs CPU':>15s}  arrays on"
    lines = [head]
    for r in rows:
        ratio = "-" if r["speedup"] is None else f"{r['speedup']:.2f}x"
        lines.append(
            f"{r['method']:16s} {r['device']:8s} {r['kind'][:20]:20s} {r['seconds']:8.1f} {r['cpu_seconds']:10.1f} "
            f"{ratio:>15s}  {r['on']}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--budget", choices=("tiny", "quick"), default="quick")
    parser.add_argument("--devices", nargs="+", help="devices as platform:index (default: the default one and the CPU)")
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args()
    devices = [device(d) for d in args.devices] if args.devices else default_devices()
    print(f"jax {jax.__version__}, devices {[str(d) for d in jax.devices()]}, {os.cpu_count()} CPUs, budget {args.budget}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.methods:
            config, options = config_and_options(name, args.budget, Path(tmp) / "data")
            for dev in devices:
                rows.append(timed_run(name, config, options, dev, Path(tmp) / f"{name}-{dev.platform}{dev.id}"))
                print(f"{name} on {rows[-1]['device']}: {rows[-1]['seconds']:.1f} s", file=sys.stderr, flush=True)
    rows = with_ratios(rows)
    print(table(rows))
    if args.out:
        args.out.write_text(json.dumps({"budget": args.budget, "jax": jax.__version__, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
