"""examples/noisy_point.py, a user's own stochastic system made with `from_function` (issue 45, kind (c)): it passes
`barrax check-env` by import path, its closed-form viable set agrees with the noise-free dynamics under the docstring's
witness controller, a random policy is unsafe as often as the docstring says, and a malformed variant fails the check."""

import importlib.util
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax.envs import box_obstacle_margin, registry
from barrax.envs.function import StochasticFunctionEnv

ROOT = Path(__file__).parents[2]
FILE = ROOT / "examples" / "noisy_point.py"

spec = importlib.util.spec_from_file_location("noisy_point_example", FILE)
assert spec is not None and spec.loader is not None
npt = importlib.util.module_from_spec(spec)
spec.loader.exec_module(npt)


@pytest.fixture
def clean_registry(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTERED", {})
    monkeypatch.setattr(registry, "_CACHE", dict(registry._CACHE))


def test_check_env_by_import_path_through_the_cli_exits_0():
    cmd = [sys.executable, "-m", "barrax", "check-env", "examples/noisy_point.py:make"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "11 checks passed" in proc.stdout and "margin" in proc.stdout


def test_it_is_a_from_function_system_with_the_disk_geometry():
    env = npt.make()
    assert isinstance(env, StochasticFunctionEnv) and env.noise_dim == 2 and env.spec.unsafe_box is None
    s = jnp.array([[0.0, 0.0], [0.3, 0.4], [0.3, 0.41], [1.5, 0.0]])
    np.testing.assert_array_equal(jax.vmap(env.spec.is_unsafe)(s), [True, True, False, False])
    np.testing.assert_allclose(jax.vmap(env.spec.unsafe_distance)(s), [0, 0, math.hypot(0.3, 0.41) - 0.5, 1.0], atol=1e-6)


def test_closed_form_viable_set_agrees_with_the_noise_free_dynamics_under_the_witness():
    env = npt.make()
    s = np.asarray(env.spec.sample_box(jax.random.key(0), 20_000))
    v = npt.viable(s)
    assert abs(v.mean() - (1 - math.pi * npt.R**2 / 20.0)) < 0.01  # the disk is pi R^2 of the 5 x 4 box
    unsafe = np.asarray(jax.vmap(env.spec.is_unsafe)(jnp.asarray(s)))
    np.testing.assert_array_equal(unsafe, ~v)  # not viable = unsafe at step 0
    step, is_unsafe = jax.jit(jax.vmap(env.dynamics)), jax.jit(jax.vmap(env.spec.is_unsafe))
    x, ever = jnp.asarray(s[v]), np.zeros(int(v.sum()), bool)
    start = np.asarray(jax.vmap(env.spec.sample_initial)(jax.random.split(jax.random.key(1), 500)))
    y, closest = jnp.asarray(start), np.full(len(start), np.inf)
    for _ in range(env.spec.horizon):
        x = step(x, jnp.asarray(npt.witness(np.asarray(x)), jnp.float32))
        y = step(y, jnp.asarray(npt.witness(np.asarray(y)), jnp.float32))
        ever |= np.asarray(is_unsafe(x)) | np.asarray(is_unsafe(y)).any()
        closest = np.minimum(closest, np.linalg.norm(np.asarray(y) - np.asarray(npt.GOAL), axis=-1))
    assert not ever.any()  # viable: the witness keeps every sampled state safe for the horizon
    # and it is not the trivial a = 0: from the initial set it goes around the disk and passes the goal within a step
    assert closest.max() <= npt.H * npt.SPEED


def test_a_random_policy_is_unsafe_as_often_as_the_docstring_claims():
    claim = f"enters the disk in {npt.RANDOM_UNSAFE} of {npt.EPISODES} episodes"
    assert claim in " ".join(npt.__doc__.split())
    p, n = npt.RANDOM_UNSAFE / npt.EPISODES, 2000
    got = npt.random_violations(n, seed=1) / n  # other episodes than the claim's (seed 0)
    # 3 standard errors of the difference of two binomial estimates (the claim's and this one's): about 0.048
    tolerance = 3 * math.sqrt(p * (1 - p) * (1 / npt.EPISODES + 1 / n))
    assert abs(got - p) <= tolerance, (got, p, tolerance)


def test_a_variant_whose_margin_uses_the_diameter_fails_check_env(cli, clean_registry):
    env = npt.make()
    wrong = lambda s: box_obstacle_margin(npt.distance_to_centre(s)[None], (-2 * npt.R,), (2 * npt.R,))  # noqa: E731
    registry.register("noisy-point-bad-margin", lambda: replace(env, spec=replace(env.spec, margin=wrong)))
    proc = cli("check-env", "noisy-point-bad-margin", check=False)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert "margin: spec.margin(s) =" in out and "> 1 on a safe state (is_unsafe False)" in out, out
