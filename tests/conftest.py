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
# Cache every program, not only those that compile in over 1 s (jax's default): most of the suite's programs take
# 0.1-0.3 s each (275 of them in the tiny CRABS run), so with the default the other worker compiled them again.
# Measured on tests/crabs with -n 2: 337 s -> 317 s; the whole suite (`.ci/run` on a fresh clone): 1,059 s -> 937 s.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# XLA:CPU's older elemental emitters instead of its MLIR fusion emitters: the same computations, compiled faster. About
# half of the suite's time is XLA compiling. Measured alone on this 2-core machine, nothing else running:
# tests/soft_barrier/test_seeds.py 90 s and 87 s -> 81 s and 80 s (compile 68 -> 59 s); tests/crabs/test_cotrain.py
# 138 s -> 120 s (compile 63 -> 49 s, the rest unchanged); the whole suite (`.ci/run` on a fresh clone): 1,313 s ->
# 1,116 s. A caller's own setting of either flag is kept.
# And LLVM at optimisation level 1 instead of XLA's default 3: the tests' tiny budgets spend more time compiling than
# running. Fresh clone (`.ci/run`, nothing else running): 1,240 s and 1,290 s of tests -> 894 s (user CPU 2,340-2,427
# s -> 1,624 s). Alone: tests/soft_barrier/test_seeds.py 111 s -> 71 s, the execution-bound tests/crabs/test_cotrain.py
# 151 s -> 170 s (level 0: 63 s and 295 s). `make test-slow` keeps level 3: its tests check the presets' quality.
for flag in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=1"):
    if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()

import pytest  # noqa: E402


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller (or a run without xdist) created it
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


def _svf_run(tmp_path_factory, cfg, name):
    import jax

    from barrax import svf
    from barrax.svf.run import save

    result = svf.train(cfg, [0])
    q = result.seed_network(0)
    evaluation = svf.evaluate(cfg, q, jax.random.key(123))
    out = save(tmp_path_factory.mktemp("runs") / name, cfg, q, 0, result.metrics, evaluation, result.wall_time)
    return out, cfg, result, evaluation


@pytest.fixture(scope="session")
def quick_svf_run(tmp_path_factory):
    """One quick-preset SVF training (seed 0) saved as a run: the preset's stated quality (a `slow` test)."""
    from barrax import svf

    return _svf_run(tmp_path_factory, svf.preset("quick"), "svf-quick")


@pytest.fixture(scope="session")
def tiny_svf_run(tmp_path_factory):
    """A tiny SVF training (6k DQN steps, seed 0) saved as a run, for the tests of run mechanics (round trip, corrupt
    files, filter decisions), which hold for any trained critic."""
    from dataclasses import replace

    from barrax import svf

    base = svf.preset("quick")
    cfg = replace(
        base,
        eval_episodes=4,
        coverage_samples=500,
        dqn=replace(base.dqn, total_steps=6_000, learning_starts=1_000, chunk_steps=3_000),
    )
    return _svf_run(tmp_path_factory, cfg, "svf-tiny")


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


@pytest.fixture(scope="session")
def crabs_tiny_config():
    """`(task, variant, epochs=2) -> CrabsConfig`: the quick preset at the tiny budget of `crabs_tiny`. Tests that
    train CRABS use it, so their programs match the fixture's and come from the compilation cache."""
    import dataclasses

    from barrax.crabs import cotrain

    def tiny(task, variant, epochs=None):
        cfg = cotrain.preset("quick")
        return dataclasses.replace(
            cfg,
            env=task,
            variant=variant,
            epochs=epochs or 2,
            init_episodes=8,
            bc_steps=300,
            model_init_steps=300,
            pretrain_iters=200,
            label_steps=200,
            label_samples=2000,
            label_horizon=50,
            barrier=dataclasses.replace(cfg.barrier, max_iters=200, burn_in=100),
            mala=dataclasses.replace(cfg.mala, chains=200),  # 1000: 133 s alone, not 96 s, for the same checks
            sac_updates=200,
            q_warmup=200,
            eval_episodes=2,
            explore_noisy=1,
            explore_uniform=1,
        )

    return tiny


@pytest.fixture(scope="session")
def crabs_tiny(tmp_path_factory, crabs_tiny_config):
    """`crabs-fig2` on pendulum-upright at a tiny CRABS budget (2 epochs), all three variants, seed 0, shared by the
    CRABS loop tests and the experiment's test (group "crabs-tiny"): (output dir, {variant: CrabsResult})."""
    from barrax.crabs import cotrain
    from barrax.experiments import crabs_fig2

    def tiny(preset, task, variant, epochs=None):
        return crabs_tiny_config(task, variant, epochs)

    results, train = {}, cotrain.train

    def recording(cfg, seed=0, progress=None):
        results[cfg.variant] = train(cfg, seed, progress)
        return results[cfg.variant]

    mp = pytest.MonkeyPatch()
    mp.setattr(crabs_fig2, "config_for", tiny)
    mp.setattr(cotrain, "train", recording)
    try:
        out = tmp_path_factory.mktemp("fig2") / "out"
        crabs_fig2.run("quick", out, seeds=1, only=["pendulum-upright", *cotrain.VARIANTS])  # the baselines: tests/baselines
    finally:
        mp.undo()
    return out, results


class OfflineTiny:
    """The offline SVF tests' tiny budget (`offline_tiny`)."""

    def __init__(self, root):
        from barrax.svf import behaviour, datasets

        self.root = root
        sac = behaviour.BehaviourConfig(steps=800, learning_starts=400, eval_every=400, eval_episodes=1)
        self.data = datasets.DataPreset(320, sac)
        """The `quick` data preset of the tests: 320 transitions per kind from an 800-step behaviour SAC."""

    def config(self, cfg, updates: int = 200):
        """`cfg` with the tests' small learners: `updates` updates, 2 checkpoints, 3 evaluation episodes, (where
        `cfg` selects them) 2 selection episodes per candidate, of 3 threshold fractions, and no fallback learner
        (the tests of that feature ask for one)."""
        from dataclasses import replace

        small = {"num_updates": updates, "chunk_updates": updates // 2, "actor_hidden": (32, 32), "critic_hidden": (64, 64)}
        learners = {"cql": replace(cfg.cql, **small), "td3bc": replace(cfg.td3bc, **small)}
        fractions = cfg.threshold_fractions[::3]
        small_eval = {"eval_episodes": 3, "validity_states": 40, "checkpoints": 2}
        selection = {"selection_episodes": 2, "threshold_fractions": fractions, "fallback_learners": ()}
        return replace(cfg, **learners, **small_eval, **selection)

    def patch(self, mp: pytest.MonkeyPatch) -> None:
        """`quick` means `self.data` and `$BARRAX_DATA` is `self.root` (until `mp` is undone)."""
        from barrax.svf import datasets

        mp.setitem(datasets.DATA_PRESETS, "quick", self.data)
        mp.setenv("BARRAX_DATA", str(self.root))


@pytest.fixture(scope="session")
def offline_tiny(tmp_path_factory) -> OfflineTiny:
    """The tiny budget of every offline SVF test (group "svf-offline"), with the four hopper datasets made once under
    its `.root`: the tests share datasets and learner shapes, so their compiled programs are made once as well."""
    from barrax.svf import datasets

    tiny = OfflineTiny(tmp_path_factory.mktemp("offline-data"))
    mp = pytest.MonkeyPatch()
    try:
        tiny.patch(mp)
        datasets.make_dataset("hopper-mixed", "quick", root=tiny.root, log=lambda *a: None)
    finally:
        mp.undo()
    return tiny
