"""Algorithm 1 vmapped over seeds (`soft_barrier.train.train_seeds`): each seed gets what `train` gives it alone;
the device transition buffer matches the host one."""

import jax
import numpy as np
import pytest

from barrax import BarraxError
from barrax.soft_barrier import train as sbt

pytestmark = pytest.mark.xdist_group("sde2d-tiny")  # with tests/experiments/test_softbarrier.py: shared compiles


def _tiny(overrides):
    return sbt.preset("quick", "sde2d", **overrides)


def test_vmapped_seeds_get_what_each_seed_gets_alone(sde2d_tiny):
    cfg = _tiny(sde2d_tiny)
    together = sbt.train_seeds(cfg, (0, 1))
    alone = sbt.train(cfg, 1)
    assert [r.evaluation["seeds_together"] for r in together] == [2, 2]
    a, b = together[1].metrics, alone.metrics
    assert a[0]["real_steps"] == b[0]["real_steps"] and a[0]["unsafe_trajectories"] == b[0]["unsafe_trajectories"]
    for ra, rb in zip(a, b):
        for k in ("model_nll", "barrier_loss", "j_hat", "eta", "train_return", "b_init_max"):
            assert ra[k] == pytest.approx(rb[k], rel=1e-3, abs=1e-5), k
    np.testing.assert_allclose(together[1].policy.gain, alone.policy.gain, rtol=1e-3, atol=1e-6)
    # two seeds are two different runs
    assert together[0].metrics[-1]["j_hat"] != pytest.approx(together[1].metrics[-1]["j_hat"], rel=1e-3)
    assert together[1].evaluation["real_episodes"] == alone.evaluation["real_episodes"]


def test_bad_seeds_are_refused(sde2d_tiny):
    for bad in ((), (-1,), (0.5,), (True,)):
        with pytest.raises(BarraxError, match="seeds"):
            sbt.train_seeds(_tiny(sde2d_tiny), bad)


def test_device_buffer_appends_the_taken_steps_in_order_like_the_host_buffer():
    rng = np.random.default_rng(0)
    episodes = {
        "obs": rng.normal(size=(3, 5, 2)).astype(np.float32),
        "action": rng.normal(size=(3, 5, 1)).astype(np.float32),
        "next_obs": rng.normal(size=(3, 5, 2)).astype(np.float32),
        "alive": np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], bool),
    }
    host = sbt.Buffer(20, 2, 1)
    host.add(episodes)
    host.add(episodes)
    dev = {k: jax.numpy.zeros_like(v) for k, v in host.data.items()}
    size = jax.numpy.zeros((), jax.numpy.int32)
    for _ in range(2):
        dev, size = sbt._buffer_add(dev, size, {k: jax.numpy.asarray(v) for k, v in episodes.items()})
    assert int(size) == host.size == 18
    for k in host.data:
        np.testing.assert_array_equal(np.asarray(dev[k]), host.data[k])
