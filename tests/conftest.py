import os
import shutil
import subprocess
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent XLA compilation cache per test session, shared by the xdist workers (they inherit the controller's
# environment): a computation compiled by one worker, or again after a test's jax.clear_caches(), is loaded from
# disk instead of compiled again. Set before anything imports jax; a cache dir set by the caller is kept.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="barrax-xla-cache-")

import pytest  # noqa: E402


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller (or a run without xdist) created it
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.fixture(scope="session")
def quick_svf_run(tmp_path_factory):
    """One quick-preset SVF training (seed 0) saved as a run, shared by the tests that need a trained certificate."""
    import jax

    from barrax import svf
    from barrax.svf.run import save

    cfg = svf.preset("quick")
    result = svf.train(cfg, [0])
    q = result.seed_network(0)
    evaluation = svf.evaluate(cfg, q, jax.random.key(123))
    out = save(tmp_path_factory.mktemp("runs") / "svf-quick", cfg, q, 0, result.metrics, evaluation, result.wall_time)
    return out, cfg, result, evaluation


def _run_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """`barrax ARGS` in this process (`barrax.cli.main`; what `python -m barrax.cli` runs, without a new interpreter
    and its jax import per call), with its exit status, stdout and stderr."""
    import contextlib
    import io

    from barrax.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as e:  # argument parsing and --help exit
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    result = subprocess.CompletedProcess(["barrax", *args], code, out.getvalue(), err.getvalue())
    if check:
        assert result.returncode == 0, result.stderr
    return result


@pytest.fixture
def cli():
    """Run a `barrax` command in-process: `cli("train", "svf", "--help", check=True)` -> a CompletedProcess."""
    return _run_cli


@pytest.fixture(scope="session")
def sde2d_tiny() -> dict:
    """Overrides of `soft_barrier.train.preset("quick", "sde2d")` for a tiny run (2 iterations, small fits). The
    soft-barrier tests share them, so a body compiled for one is reused by the others (the jit cache in a worker,
    the persistent cache across workers)."""
    import dataclasses

    from barrax.soft_barrier import train as sbt

    base = sbt.preset("quick", "sde2d")
    return {
        "iterations": 2,
        "real_episodes": 4,
        "policy_steps": 2,
        "policy_rollouts": 8,
        "final_episodes": 4,
        "final_model_steps": 50,
        "bound_trajectories": 20,
        "eval_episodes": 20,
        "model": dataclasses.replace(base.model, steps=20),
        "barrier": dataclasses.replace(base.barrier, steps=10, rollouts=4),
        "bound_barrier": dataclasses.replace(base.bound_barrier, steps=20, rollouts=4),
    }
