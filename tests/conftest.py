import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest  # noqa: E402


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
