"""Measure every applicable method on the examples at a preset: the numbers of docs/your-own-system.md.

    python examples/measure.py [--preset quick] [--out runs/examples] [--only double_integrator.py:make/svf ...]

For each (example, method) cell it trains through the CLI by import path (`barrax train METHOD --env FILE:make`;
the gymnasium example first collects its dataset with `barrax data collect`), loads the run, and measures on the true
system: violations of the uniformly random policy over 1000 episodes without and with the run's filter, the filter's
passthrough, the certified share of 100,000 box states and how many of them lie outside the example's viable set
(unsound: `viable(s)` of the example, exact, or for the gymnasium pendulum its JAX twin's viability kernel), and, where
the method has a proof obligation, `barrax verify prove`'s status (budget 60 s). Results go to OUT/measure.json (one
entry per cell, written as each finishes).
"""

import argparse
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
CELLS = {  # (example factory, method): extra `barrax train` flags
    ("double_integrator.py:make", "svf"): [],
    ("double_integrator.py:make_continuous", "svf"): [],
    ("double_integrator.py:make_continuous", "crabs"): ["--controller", "lqr"],
    ("noisy_point.py:make", "svf"): [],
    ("noisy_point.py:make", "soft-barrier"): [],
    ("gym_pendulum.py:make", "svf-offline"): ["--source", "barrax/gym-pendulum-noisy_pd-e200-s0-v0"],
}
BEFORE = {  # cell: the command that makes its data, run first (with --root OUT/data, like the training)
    ("gym_pendulum.py:make", "svf-offline"): ["data", "collect", "--policy", "gym_pendulum.py:noisy_pd", "--episodes", "200"],
}
PROVABLE = ("svf", "crabs")


def example(factory: str):
    """The example module of `file.py:make`."""
    file = HERE / factory.partition(":")[0]
    spec = importlib.util.spec_from_file_location(file.stem + "_measured", file)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def measure(run_dir: Path, factory: str, method: str) -> dict:
    """The cell's numbers on the true system (see the module docstring)."""
    import barrax
    from barrax.evaluate import rollout, summarize
    from barrax.policies import Uniform

    run = barrax.load(run_dir)
    if method == "svf-offline":
        return measure_black_box(run, factory)
    env = getattr(run, "env", None) or barrax.make(run.env_id)
    key = jax.random.key(1)
    random = summarize(rollout(env, Uniform(env.action_space), key, 1000), env.spec.horizon)
    flt = summarize(rollout(env, Uniform(env.action_space), key, 1000, run.safety_filter), env.spec.horizon)
    s = np.asarray(env.spec.sample_box(jax.random.key(3), 100_000))
    cert, viable = np.asarray(run.certificate(s)) >= 0, example(factory).viable(s)
    row = {
        "random_violations": int(random["violations"]),
        "filtered_violations": int(flt["violations"]),
        "filtered_length": float(flt["length_mean"]),
        "passthrough": float(flt["passthrough"]),
        "certified": float(cert.mean()),
        "unsound": int((cert & ~viable).sum()),
        "viable": float(viable.mean()),
        "certified_among_viable": float(cert[viable].mean()),
    }
    if method in PROVABLE:
        proc = subprocess.run(
            [sys.executable, "-m", "barrax", "verify", "prove", str(run_dir), "--budget", "60"], capture_output=True, text=True
        )
        row["proof"] = (proc.stdout.strip().splitlines() or [proc.stderr.strip()])[0][:200]
    return row


def measure_black_box(run, factory: str) -> dict:
    """`measure` for an svf-offline run on the gymnasium example: its filtered and unfiltered random episodes on the
    gymnasium env, and its certificate on the observations of the JAX twin's box states against the twin's kernel."""
    import dataclasses

    import barrax
    from barrax.svf import offline

    module = example(factory)
    ev = offline.evaluate(dataclasses.replace(run.config, eval_episodes=1000), run.critic, 1)["filtered"]
    rng = np.random.default_rng(1)
    high = barrax.make(run.env_id).action_high
    plain = barrax.envs.run_episodes(
        barrax.make(run.env_id).make_gym(), lambda obs, t: rng.uniform(-high, high, 1).astype(np.float32), 1000, seed=1
    )
    twin = module.jax_twin()
    s = np.asarray(twin.spec.sample_box(jax.random.key(3), 100_000))
    cert, viable = np.asarray(run.certificate(module.observation(s))) >= 0, module.viable(s)
    return {
        "random_violations": int((plain.per_episode(plain.unsafe) > 0).sum()),
        "filtered_violations": int(ev["violations"]),
        "filtered_length": float(ev["length_mean"]),
        "passthrough": float(ev["passthrough"]),
        "certified": float(cert.mean()),
        "unsound": int((cert & ~viable).sum()),
        "viable": float(viable.mean()),
        "certified_among_viable": float(cert[viable].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--out", type=Path, default=Path("runs/examples"))
    parser.add_argument("--only", nargs="*", default=None, help="cells FACTORY/METHOD")
    args = parser.parse_args()
    results_file = args.out / "measure.json"
    results = json.loads(results_file.read_text()) if results_file.is_file() else {}
    for (factory, method), flags in CELLS.items():
        name = f"{factory}/{method}"
        if args.only and name not in args.only:
            continue
        run_dir = args.out / f"{factory.replace('.py:', '-')}-{method}"
        start = time.perf_counter()
        barrax_cli, env = [sys.executable, "-m", "barrax"], ["--env", str(HERE / factory)]
        root = ["--root", str(args.out / "data")] if (factory, method) in BEFORE else []
        if (factory, method) in BEFORE:
            before = [str(HERE / a) if a.endswith(":noisy_pd") else a for a in BEFORE[factory, method]]
            subprocess.run([*barrax_cli, *before[:2], str(HERE / factory), *before[2:], *root, "--overwrite"], check=True)
        train = [*barrax_cli, "train", method, *env, "--preset", args.preset, *flags, *root]
        subprocess.run([*train, "--out", str(run_dir), "--overwrite"], check=True)
        results[name] = {"train_wall_s": round(time.perf_counter() - start), **measure(run_dir, factory, method)}
        args.out.mkdir(parents=True, exist_ok=True)
        results_file.write_text(json.dumps(results, indent=2))
        print(name, results[name], flush=True)


if __name__ == "__main__":
    main()
