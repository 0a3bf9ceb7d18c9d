"""examples/double_integrator.py, a user's own system outside the package (issue 45, items 6 and 7): it passes
check_env by import path, its closed-form viable set agrees with the dynamics, and a tiny SVF run through the CLI
loads in a fresh process and filters a random policy."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import barrax

FILE = Path(__file__).parents[2] / "examples" / "double_integrator.py"
ENV_ID = f"{FILE}:make"
# 100k steps (a third of the quick preset; ~35 s): 60k steps gave a filter worse than no filter
TINY_SVF = ["--starts", "default", "--dqn.total-steps", "100000", "--dqn.chunk-steps", "50000"]
TINY_SVF += ["--dqn.learning-starts", "5000", "--eval-episodes", "10", "--coverage-samples", "1000"]
TINY_SVF += ["--sweep-fractions", "0.5"]

spec = importlib.util.spec_from_file_location("double_integrator_example", FILE)
assert spec is not None and spec.loader is not None
di = importlib.util.module_from_spec(spec)
spec.loader.exec_module(di)


def simulate(s, policy, steps=200):
    """Whether each state (n, 2) keeps |x| <= X_MAX for `steps` steps of `policy(x, v) -> u` (float64)."""
    x, v = s[:, 0].copy(), s[:, 1].copy()
    ok = np.abs(x) <= di.X_MAX
    for _ in range(steps):
        x, v = x + di.H * v, v + di.H * policy(x, v)
        ok &= np.abs(x) <= di.X_MAX
    return ok


def witness(d):
    """The docstring's controller toward the wall +-1 that initial motion `d` points at: the largest acceleration
    whose next state's braking peak stays within the wall (brake to the peak, then hold)."""

    def policy(x, v):
        xn, best = d * x + di.H * d * v, np.full_like(x, -di.A)
        for u in (0.0, di.A):
            vn = d * v + di.H * u
            m = np.maximum(np.ceil(vn / (di.H * di.A)), 0)
            best = np.where(xn + di.H * m * vn - di.H**2 * di.A * m * (m - 1) / 2 <= di.X_MAX, u, best)
        return d * best

    return policy


def test_check_env_passes_by_import_path():
    passed = {c.split(":")[0] for c in barrax.envs.check_env(ENV_ID)}  # raises EnvCheckError on any failure
    assert {"spec", "step", "dynamics vmap", "sample_initial", "margin"} <= passed


def test_closed_form_viable_set_agrees_with_the_dynamics():
    s = np.random.default_rng(0).uniform([-1.5, -2.0], [1.5, 2.0], (20_000, 2))
    v = di.viable(s)
    assert 0.4 < v.mean() < 0.5  # measured 0.440; the grid kernel of `barrax verify kernel` gives 0.431
    d = np.where(s[:, 1] < 0, -1.0, 1.0)
    assert simulate(s[v], witness(d[v])).all()  # viable: the witness keeps |x| <= 1 for the horizon
    assert not simulate(s[~v], lambda x, vel: -d[~v] * di.A, steps=60).any()  # not viable: braking leaves
    assert di.viable(np.zeros((3, 2))).all() and not di.viable(np.array([[1.0, 0.1], [0.0, 1.5], [1.2, 0.0]])).any()


def test_tiny_svf_run_by_import_path_loads_in_a_fresh_process_and_filters_a_random_policy(cli, tmp_path):
    out = tmp_path / "di"
    proc = cli("train", "svf", "--env", ENV_ID, "--out", str(out), *TINY_SVF)
    assert proc.returncode == 0 and json.loads((out / "config.json").read_text())["config"]["env"] == ENV_ID
    code = f"""
import json, sys, jax, numpy as np, barrax
from barrax.evaluate import rollout
from barrax.policies import Uniform
sys.path.insert(0, {str(FILE.parent)!r})
from double_integrator import viable
run = barrax.load({str(out)!r})
env = barrax.make(run.env_id)
key = jax.random.key(1)
plain = rollout(env, Uniform(env.action_space), key, 200)
shielded = rollout(env, Uniform(env.action_space), key, 200, run.safety_filter)
s = np.asarray(env.spec.sample_box(jax.random.key(2), 20_000))
cert = np.asarray(run.certificate(s)) >= 0
print(json.dumps({{"env": run.env_id, "plain": float(plain.violations.sum()), "shielded": float(shielded.violations.sum()),
    "certified": float(cert.mean()), "sound": float(viable(s[cert]).mean())}}))
"""
    fresh = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert fresh.returncode == 0, fresh.stderr
    got = json.loads(fresh.stdout.strip().splitlines()[-1])
    print(got)
    assert got["env"] == ENV_ID
    # measured: 166 of 200 random episodes violate, 0 filtered; 6.5 % of the box certified, all of it viable
    assert got["plain"] >= 100
    assert got["shielded"] <= got["plain"] / 4
    assert got["certified"] > 0.02 and got["sound"] >= 0.95
    # the CLI's checks on the same run (by its import-path id)
    assert "violations" in cli("eval", str(out), "--episodes", "20", "--gym-episodes", "0").stdout
    sampled = cli("verify", "sampled", str(out), "--samples", "2000", "--episodes", "10").stdout
    assert "filtered random policy (10 episodes): violations" in sampled
