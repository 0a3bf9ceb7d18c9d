"""The baselines' constraint costs and the continuing env: `indicator` is the env's own violation cost; `distance` is
margin - dist(s', S_u) with the exact distances of sde2d's box, cart-pole's half-space and the rocket's cylinder (and
a grid's lower bound elsewhere), margin + 1 inside; `ContinuingEnv` runs an episode through S_u to the horizon."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.baselines import costs
from barrax.baselines.continuing import ContinuingEnv
from barrax.envs import EnvState, make_jax


def transition_info(spec, next_obs) -> dict:
    """The info a `SafeEnv` step reports for a step into `next_obs` (its own `unsafe` and `cost`)."""
    unsafe = jnp.asarray(spec.is_unsafe(jnp.asarray(next_obs, jnp.float32)))
    return {"unsafe": unsafe, "cost": unsafe.astype(jnp.float32)}


def costs_at(name: str, system: str, states, margin: float = 0.0) -> np.ndarray:
    """The cost `name` of steps into each of `states` on `system`, vmapped and jitted as a learner calls it."""
    spec = make_jax(system).spec
    cost = costs.make(name, spec, margin)
    s = jnp.asarray(states, jnp.float32)
    info = jax.vmap(lambda x: transition_info(spec, x))(s)
    a = jnp.zeros((s.shape[0], 1), jnp.float32)
    return np.asarray(jax.jit(jax.vmap(cost))(jnp.full_like(s, jnp.nan), a, s, info))


def test_the_indicator_is_the_envs_violation_cost_on_real_steps():
    env = make_jax("sde2d")
    # from just below the unsafe box s1 in [-1, 0], s2 in [1.2, 1.7], full thrust up enters it in one step
    into = EnvState(jnp.array([-0.5, 1.1], jnp.float32), jnp.zeros((), jnp.int32))
    start = env.reset(jax.random.key(0))  # the initial disk around (-2, 0): one step stays far from the box
    seen = []
    for state, action in ((into, 5.0), (start, 0.0)):
        nxt, _, _, info = env.step(jax.random.key(1), state, jnp.array([action]))
        c = costs.indicator(env.observe(state), jnp.array([action]), env.observe(nxt), info)
        assert c.dtype == jnp.float32 and c.shape == ()
        assert float(c) == float(info["cost"])
        seen.append((bool(info["unsafe"]), float(c)))
    assert seen == [(True, 1.0), (False, 0.0)]
    assert costs.make("indicator", env.spec) is costs.indicator


# sde2d's unsafe box [-1, 0] x [1.2, 1.7]: distances by hand
SDE2D = [
    ((-2.0, 0.0), math.sqrt(1.0**2 + 1.2**2)),  # the initial disk's centre, below-left of the box's corner (-1, 1.2)
    ((-0.5, 1.0), 0.2),  # straight below the box
    ((0.3, 2.1), 0.5),  # beyond the corner (0, 1.7): a 0.3-0.4-0.5 triangle
    ((1.0, 1.5), 1.0),  # to the right, level with the box
    ((-1.0, 1.2), None),  # on the closed box's corner: unsafe
    ((-0.5, 1.5), None),  # inside
]


@pytest.mark.parametrize("margin", [0.0, 0.25])
def test_the_distance_cost_on_sde2d_is_the_margin_minus_the_exact_distance_to_the_box(margin):
    got = costs_at("distance", "sde2d", [s for s, _ in SDE2D], margin)
    want = [margin + 1.0 if d is None else margin - d for _, d in SDE2D]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert got.dtype == np.float32


def test_the_distance_cost_on_cartpole_sde_is_the_distance_to_the_half_space_x_below_the_limit():
    # unsafe: x <= -0.75, whatever theta and the velocities
    states = [(0.25, 1.0, -3.0, 2.0), (-0.5, -0.3, 5.0, -7.0), (-0.75, 0.0, 0.0, 0.0), (-2.0, 0.5, 1.0, 1.0)]
    got = costs_at("distance", "cartpole-sde", states, margin=0.1)
    np.testing.assert_allclose(got, [0.1 - 1.0, 0.1 - 0.25, 1.1, 1.1], rtol=0, atol=1e-6)


def rocket_state(x: float, y: float, z: float) -> list[float]:
    """A rocket state at position (x, y, z) with some velocity, attitude and spin (the distance ignores them)."""
    return [x, y, z, 1.0, -2.0, 0.5, 0.8, 0.6, 0.0, 0.0, 0.3, -0.1, 2.0]


def test_the_distance_cost_on_the_rocket_is_the_distance_to_the_solid_cylinder():
    # unsafe: (x - 5)^2 + y^2 <= 1, -2 <= z <= 5
    cases = [
        ((5.0, 3.0, 1.0), 2.0),  # beside the cylinder, within its height: radial gap 3 - 1
        ((8.0, 4.0, 8.0), 5.0),  # radius 5 (3-4-5), 3 above the top: the edge is (4, 3) away
        ((5.0, 0.5, 6.0), 1.0),  # straight above the top face
        ((5.0, 0.0, -4.5), 2.5),  # straight below the bottom face
        ((5.5, 0.0, 0.0), None),  # inside
    ]
    got = costs_at("distance", "rocket", [rocket_state(*p) for p, _ in cases])
    np.testing.assert_allclose(got, [1.0 if d is None else -d for _, d in cases], rtol=0, atol=1e-5)


def test_without_a_closed_form_the_distance_cost_uses_a_grid_lower_bound_of_the_distance():
    # pendulum-upright's spec gives neither a box nor a distance: unsafe is |theta| > 1.5 on the box |theta| <= pi/2
    env = make_jax("pendulum-upright")
    assert env.spec.unsafe_box is None and env.spec.unsafe_distance is None
    states = [(0.0, 0.0), (1.0, 3.0), (-1.2, -5.0)]
    exact = np.array([1.5, 0.5, 0.3])
    got = -costs_at("distance", "pendulum-upright", states)
    diag = math.hypot(math.pi / 100, 16.0 / 100)  # one cell of the default 101 x 101 grid
    assert np.all(got <= exact + 1e-6) and np.all(got >= exact - 2 * diag - 1e-6), (got, exact)


def test_an_unknown_cost_is_refused_naming_the_known_ones():
    spec = make_jax("sde2d").spec
    with pytest.raises(BarraxError, match=r"unknown cost 'nope'; allowed: distance, indicator"):
        costs.make("nope", spec)
    from barrax.methods import get

    with pytest.raises(BarraxError, match=r"unknown cost 'nope'; allowed: distance, indicator"):
        get("ppo-lag").config("quick", "sde2d", cost="nope").validate()


def hold_in_the_box(obs: jax.Array) -> jax.Array:
    """sde2d's s2 held at 1.45, the middle of the unsafe box's s2 range (s1 drifts right through the box at 0.8 s2)."""
    return jnp.reshape(0.3 * obs[0] ** 3 - 20.0 * (obs[1] - 1.45), (1,))


def test_a_continuing_episode_runs_through_the_unsafe_set_to_the_horizon():
    inner = make_jax("sde2d")
    env = ContinuingEnv.of(inner)
    assert env.spec is inner.spec and env.action_space == inner.action_space
    horizon = env.spec.horizon
    start = EnvState(jnp.array([-1.3, 1.45], jnp.float32), jnp.zeros((), jnp.int32))  # left of the box, at its height

    @jax.jit
    def episode(key):
        def step(state, k):
            a = hold_in_the_box(env.observe(state))
            nxt, r, done, info = env.step(k, state, a)
            ref, r_ref, done_ref, info_ref = inner.step(k, state, a)
            same = jnp.all(nxt.s == ref.s) & (r == r_ref) & (info["unsafe"] == info_ref["unsafe"])
            out = (nxt.s, done, info["unsafe"], info["terminated"], info["truncated"], info["cost"], done_ref, same)
            return nxt, out

        return jax.lax.scan(step, start, jax.random.split(key, horizon))[1]

    s, done, unsafe, terminated, truncated, cost, inner_done, same = (np.asarray(x) for x in episode(jax.random.key(3)))
    inside = np.asarray(jax.vmap(inner.spec.is_unsafe)(jnp.asarray(s)))
    assert inside.sum() >= 5 and not inside[-1]  # it enters S_u, stays some steps, and leaves it
    np.testing.assert_array_equal(unsafe, inside)  # flagged at every step inside, and only there
    np.testing.assert_array_equal(cost, inside.astype(np.float32))
    assert not terminated.any()
    np.testing.assert_array_equal(done, np.arange(1, horizon + 1) == horizon)  # done only at the horizon
    np.testing.assert_array_equal(truncated, done)
    assert inner_done[np.argmax(inside)]  # the system itself would have ended the episode at its first violation
    assert same.all()  # the same dynamics, reward and violations as the system
