"""Real-system episodes for CRABS: the jitted JAX runner and the black-box gymnasium runner agree on what they count."""

import jax
import jax.numpy as jnp
import numpy as np

from barrax.crabs import explore
from barrax.crabs.controllers import safe_controller
from barrax.envs import make, make_jax


def _controller(env_id):
    c = safe_controller(env_id)
    return lambda key, params, s: (c(s), jnp.zeros((), bool))


def _push(key, params, s):
    return jnp.full((1,), 3.0), jnp.ones((), bool)


def test_black_box_episodes_track_the_jax_twin_and_count_steps():
    gym_env = make("cartpole-move-mujoco").make_gym()
    bb = explore.gym_episodes(gym_env, _controller("cartpole-move-mujoco"), None, jax.random.key(0), 2, 60)
    jx = explore.episodes(make_jax("cartpole-move"), _controller("cartpole-move"), None, jax.random.key(0), 2, 60)
    assert int(bb.steps) == int(jx.steps) == 120 and int(bb.violations) == 0
    # both start at rest at the origin; the LQR keeps both near it, and the JAX twin tracks MuJoCo
    np.testing.assert_allclose(np.asarray(bb.obs), np.asarray(jx.obs), atol=2e-3)
    np.testing.assert_allclose(np.asarray(bb.reward), np.asarray(jx.reward), atol=1e-4)


def test_black_box_violation_ends_the_episode_and_is_counted_once():
    gym_env = make("cartpole-move-mujoco").make_gym()
    tr = explore.gym_episodes(gym_env, _push, None, jax.random.key(1), 3, 200)
    alive, term = np.asarray(tr.alive), np.asarray(tr.terminated)
    assert int(tr.violations) == 3  # full force tips the pole past 0.2 rad in every episode
    for e in range(3):
        t_end = int(alive[e].sum()) - 1
        assert term[e, t_end] and not term[e, :t_end].any() and not alive[e, t_end + 1 :].any()
        assert float(tr.reward[e, t_end]) == -30.0
        assert abs(float(tr.next_obs[e, t_end, 1])) > 0.2 or abs(float(tr.next_obs[e, t_end, 0])) > 0.9
    assert np.asarray(tr.flag)[alive].all()
