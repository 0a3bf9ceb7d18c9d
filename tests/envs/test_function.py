"""`barrax.envs.function.from_function` (issue 45, kind (c)): a system from plain functions steps exactly like the
hand-written `SafeEnv` subclass with the same functions, deterministic and stochastic; it is hashable, jittable and
vmappable, passes `check_env`, and each bad argument gets a `BarraxError` naming it."""

import math
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from barrax import BarraxError
from barrax.envs import Box, Discrete, SafeEnv, SafetySpec, check_env, interval_barrier
from barrax.envs._base import EulerMaruyamaStep  # the mixin the shipped SDE systems use (not re-exported)
from barrax.envs.function import FunctionEnv, StochasticFunctionEnv, from_function
from barrax.evaluate import rollout
from barrax.policies import Uniform

DT, NOISE = 0.1, 0.3
EPISODES = 16


def drift(s, a):
    return jnp.stack([s[0] + DT * s[1], s[1] + DT * jnp.clip(jnp.reshape(a, (-1,))[0], -1.0, 1.0)])


def discrete_drift(s, a):
    return drift(s, jnp.where(a == 1, 1.0, -1.0))


def diffusion(s):
    return jnp.array([[0.0], [NOISE]], jnp.float32) * (1 + 0.1 * s[0])  # multiplicative: G depends on s


def speed_penalty(s, a, s_next):
    return -jnp.abs(s_next[1])


def spec() -> SafetySpec:
    return SafetySpec(
        state_names=("x", "v"),
        is_unsafe=lambda s: jnp.abs(s[0]) > 1.0,
        margin=lambda s: interval_barrier(s[0], -1.0, 1.0),
        sample_initial=lambda key: jax.random.uniform(key, (2,), jnp.float32, -0.3, 0.3),
        box_low=(-1.5, -2.0),
        box_high=(1.5, 2.0),
        horizon=40,
        dt=DT,
        initial_set="x, v ~ U(-0.3, 0.3)",
        unsafe_set="|x| > 1",
        unsafe_coords=(0,),
    )


SPEC = spec()
ACTIONS = Box((-1.0,), (1.0,))
UNBOUNDED = Box((-math.inf,) * 2, (math.inf,) * 2)


@dataclass(frozen=True)
class HandWritten(SafeEnv):
    def dynamics(self, s, a):
        return drift(s, a)

    def reward(self, s, a, s_next):
        return speed_penalty(s, a, s_next)


@dataclass(frozen=True)
class HandWrittenNoisy(EulerMaruyamaStep, HandWritten):
    dt: float = DT

    def diffusion(self, s):
        return diffusion(s)


def made(**kwargs) -> FunctionEnv:
    return from_function(drift, SPEC, id="slider", action_space=ACTIONS, **({"reward": speed_penalty} | kwargs))


def trajectories(env: SafeEnv, seed: int = 0):
    ep = rollout(env, Uniform(env.action_space), jax.random.key(seed), EPISODES, record_states=True)
    return np.asarray(ep.states), np.asarray(ep.ret), np.asarray(ep.length), np.asarray(ep.violations)


@pytest.mark.parametrize("noisy", [False, True], ids=["deterministic", "stochastic"])
def test_steps_like_the_hand_written_subclass_under_the_same_keys(noisy):
    hand = (HandWrittenNoisy if noisy else HandWritten)("slider", SPEC, ACTIONS, UNBOUNDED)
    env = made(diffusion=diffusion) if noisy else made()
    assert isinstance(env, StochasticFunctionEnv) is noisy
    ours, theirs = trajectories(env), trajectories(hand)
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)
    assert 0 < theirs[3].sum() < EPISODES  # some episodes end in a violation, so termination is compared too
    if noisy:  # the noise is really there: the same actions without it give other states
        assert not np.array_equal(ours[0], trajectories(made())[0])


def test_the_stochastic_step_is_drift_plus_sqrt_dt_diffusion_times_xi():
    env = made(diffusion=diffusion)
    s, a, xi = jnp.array([0.4, -0.5]), jnp.array([0.7]), jnp.array([1.3])
    state = env.reset(jax.random.key(0))._replace(s=s)
    expected = drift(s, a) + math.sqrt(DT) * diffusion(s) @ xi
    np.testing.assert_allclose(env.step_with_noise(state, a, xi)[0].s, expected, rtol=1e-6)
    assert env.noise_dim == 1 and env.dt == DT


def test_jit_with_the_env_static_compiles_once_for_equal_envs_and_vmaps():
    one, two = made(diffusion=diffusion), made(diffusion=diffusion)
    assert one == two and hash(one) == hash(two) and one is not two
    assert made() != one and made(diffusion=lambda s: diffusion(s)) != one  # other functions: another system

    step = jax.jit(lambda env, key, state, a: env.step(key, state, a), static_argnums=0)
    state = one.reset(jax.random.key(1))
    first = step(one, jax.random.key(2), state, jnp.array([0.5]))
    second = step(two, jax.random.key(2), state, jnp.array([0.5]))
    assert step._cache_size() == 1
    np.testing.assert_array_equal(first[0].s, second[0].s)
    keys = jax.random.split(jax.random.key(3), 5)
    states = jax.vmap(one.reset)(keys)
    nxt, r, done, info = jax.vmap(one.step)(keys, states, jnp.zeros((5, 1)))
    assert nxt.s.shape == (5, 2) and r.shape == (5,) and info["unsafe"].dtype == jnp.bool_


@pytest.mark.parametrize("noisy", [False, True], ids=["deterministic", "stochastic"])
def test_check_env_passes(noisy):
    env = made(diffusion=diffusion) if noisy else made()
    passed = {p.split(":")[0] for p in check_env(env, samples=32)}
    assert {"spec", "step", "action_space", "dynamics jit", "dynamics vmap", "sample_initial", "margin"} <= passed


def test_defaults_zero_reward_unbounded_observations_and_the_violation_reward():
    env = from_function(discrete_drift, SPEC, id="rail", action_space=Discrete(2))
    assert env.observation_space == UNBOUNDED and env.description == "0 per step (no task reward)"
    state = env.reset(jax.random.key(0))._replace(s=jnp.array([0.0, 1.0]))
    assert float(env.step(jax.random.key(0), state, jnp.int32(1))[1]) == 0.0
    edge = state._replace(s=jnp.array([0.99, 1.0]))
    harsh = replace(env, violation_reward=-30.0)
    _, r, done, info = harsh.step(jax.random.key(0), edge, jnp.int32(1))
    assert bool(info["unsafe"]) and bool(done) and float(r) == -30.0
    assert from_function(discrete_drift, SPEC, id="rail", action_space=Discrete(2), description="mine").description == "mine"


def bad(**change):
    kwargs = {"dynamics": drift, "spec": SPEC, "id": "slider", "action_space": ACTIONS} | change
    with pytest.raises(BarraxError) as e:
        from_function(kwargs.pop("dynamics"), kwargs.pop("spec"), **kwargs)
    return str(e.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"dynamics": "s + a"}, "dynamics must be a function of JAX arrays, got str"),
        ({"spec": {"horizon": 40}}, "spec must be a barrax.envs.SafetySpec, got dict"),
        ({"id": ""}, "id must be a non-empty string, got ''"),
        ({"id": 3}, "id must be a non-empty string, got 3"),
        ({"action_space": (-1.0, 1.0)}, "action_space must be barrax.envs.Box or barrax.envs.Discrete, got tuple"),
        ({"reward": 1.0}, "reward must be None or a function of JAX arrays, got float"),
        ({"diffusion": 0.2}, "diffusion must be None or a function of JAX arrays, got float"),
        ({"observation_space": Box((-1.0,), (1.0,))}, "observation_space must be None or a Box of shape (2,)"),
        ({"observation_space": Discrete(2)}, "observation_space must be None or a Box of shape (2,), the state's, got Discrete"),
        ({"description": None}, "description must be a string, got NoneType"),
        ({"violation_reward": math.nan}, "violation_reward must be None or a finite number, got nan"),
        ({"violation_reward": True}, "violation_reward must be None or a finite number, got True"),
        ({"dynamics": lambda s, a: jnp.concatenate([s, a])}, "dynamics(s, a) has shape (3,); expected (2,)"),
        ({"reward": lambda s, a, s_next: s_next}, "reward(s, a, s_next) has shape (2,); expected (), a scalar"),
        ({"diffusion": lambda s: NOISE * jnp.ones(2)}, "diffusion(s) has shape (2,); expected (2, m)"),
        ({"diffusion": lambda s: jnp.zeros((3, 1))}, "diffusion(s) has shape (3, 1); expected (2, m)"),
        ({"dynamics": lambda s, a: s if s[0] > 0 else -s}, "dynamics(s, a) raised TracerBoolConversionError when traced"),
        ({"dynamics": lambda s, a: (s, s)}, "dynamics(s, a) returned tuple; expected a JAX array"),
    ],
)
def test_each_bad_argument_gets_an_error_naming_it(change, message):
    assert message in bad(**change)
