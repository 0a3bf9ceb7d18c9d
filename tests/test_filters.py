"""Every run type's filter fails closed: a NaN or inf observation, value or nominal action, or an action outside the
action space, is an intervention; the action returned is the action judged; a fallback with no finite in-space
action raises (Python) or returns the space's default, flagged (jitted). Also: the observation and action shapes are
checked against the system, and an empty batch gives an empty result."""

from __future__ import annotations

import re

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import barrax
from barrax import crabs, soft_barrier, svf
from barrax.crabs.certificate import Barrier
from barrax.crabs.run import PretrainRun
from barrax.crabs.trained import CrabsRun
from barrax.envs import Box, Discrete
from barrax.filters import BAD_ACTION, BAD_OBSERVATION, PASSED, REASONS, REJECTED, NextStateShield, ShieldWrapper
from barrax.models import ensemble, neural_sde
from barrax.rl import QNetwork, cql, sac
from barrax.soft_barrier import barrier as soft
from barrax.soft_barrier.trained import SoftBarrierRun
from barrax.svf.offline import OfflineCritic, SvfOfflineRun
from barrax.svf.run import SvfRun

KEY = jax.random.key(0)


def _svf():
    cfg = svf.preset("quick")
    env = barrax.make(cfg.env)
    return SvfRun(None, cfg, QNetwork(env.spec.dim, env.action_space.n, cfg.dqn, key=KEY), 0)


def _pretrain():
    cfg = crabs.PretrainConfig(env="pendulum-upright")
    env = barrax.make(cfg.env)
    return PretrainRun(None, cfg, Barrier(env.spec, env.reset(KEY).s, cfg.hidden, key=KEY), 0)


def _crabs():
    cfg = crabs.preset("quick", "pendulum-upright")
    env = barrax.make(cfg.env)
    h = Barrier(env.spec, env.reset(KEY).s, cfg.barrier.hidden, key=KEY)
    actor = sac.init(KEY, env.spec.dim, env.action_space.low, env.action_space.high, cfg.sac).actor
    return CrabsRun(None, cfg, h, actor, actor, ensemble.init(KEY, env.spec.dim, 1, cfg.model), 0)


def _soft_barrier():
    cfg = soft_barrier.train.preset("quick", "sde2d")
    env = barrax.make(cfg.env)
    policy = soft_barrier.train.init_policy(KEY, env, cfg.policy_activation)
    model = neural_sde.init(KEY, env.spec.dim, 1, cfg.model)
    b = soft.init(KEY, env.spec, cfg.bound_barrier)
    return SoftBarrierRun(None, cfg, policy, model, b, b, 0, {"bound": 0.5})


def _offline():
    cfg = svf.offline.preset("quick", "hopper", "mixed")
    system = barrax.make(cfg.env)
    high = np.full(system.action_dim, system.action_high, np.float32)
    stats = (np.zeros(system.obs_dim, np.float32), np.ones(system.obs_dim, np.float32))
    state = cql.init(KEY, stats, -high, high, cfg.learner)
    return SvfOfflineRun(None, cfg, OfflineCritic(state.critics, state.avg_actor), 0)


BUILDERS = {"svf": _svf, "crabs-pretrain": _pretrain, "crabs": _crabs, "soft-barrier": _soft_barrier, "svf-offline": _offline}
_RUNS: dict = {}


def _run(method: str):
    if method not in _RUNS:
        _RUNS[method] = BUILDERS[method]()
    return _RUNS[method]


def _jit(safety_filter):
    return eqx.filter_jit(safety_filter.__call__)


def _space(run):
    return run.safety_filter.action_space


def _box_obs(run, u: np.ndarray) -> np.ndarray:
    """A state of the run's box (JAX systems) or a plausible observation (MuJoCo) from uniforms u in [0, 1]."""
    system = barrax.make(run.env_id)
    if isinstance(system, barrax.envs.SafeEnv):
        low, high = np.asarray(system.spec.box_low), np.asarray(system.spec.box_high)
        return (low + u * (high - low)).astype(np.float32)
    return (2 * u - 1).astype(np.float32)


_BAD = st.sampled_from([np.nan, np.inf, -np.inf])


@st.composite
def _case(draw, method: str):
    """(obs, nominal action): either may carry NaN/inf entries, the action may be outside the space."""
    run = _run(method)
    space = _space(run)
    u = np.asarray(draw(st.lists(st.floats(0, 1), min_size=run.obs_dim, max_size=run.obs_dim)))
    obs = _box_obs(run, u)
    for i in draw(st.lists(st.integers(0, run.obs_dim - 1), max_size=2)):
        obs[i] = draw(_BAD)
    if isinstance(space, Discrete):
        action = draw(st.one_of(st.integers(-3, space.n + 3), st.floats(-3, space.n + 3), _BAD, st.sampled_from([0.0, 1.0])))
        return obs, np.asarray(action, np.float32 if isinstance(action, float) else np.int32)
    low, high = np.asarray(space.low), np.asarray(space.high)
    v = np.asarray(draw(st.lists(st.floats(-1.5, 1.5), min_size=len(low), max_size=len(low))), np.float32)
    action = (low + (v + 1) / 2 * (high - low)).astype(np.float32)  # beyond the box when |v| > 1
    for i in draw(st.lists(st.integers(0, len(low) - 1), max_size=1)):
        action[i] = draw(st.one_of(_BAD, st.sampled_from([1e6, -1e6])))
    return obs, action


def _valid(space, action) -> bool:
    a = np.asarray(action, np.float64)
    if isinstance(space, Discrete):
        return bool(np.isfinite(a) and a == np.round(a) and 0 <= a < space.n)
    return bool(np.all(np.isfinite(a)) and np.all(a >= space.low) and np.all(a <= space.high))


def _check(method: str, obs: np.ndarray, action: np.ndarray) -> None:
    run = _run(method)
    space = _space(run)
    jitted_action, info = _jit(run.safety_filter)(KEY, jnp.asarray(obs), jnp.asarray(action))
    reason, value = int(info["reason"]), float(info["value"])
    bad_obs, bad_action = not np.all(np.isfinite(obs)), not _valid(space, action)
    assert bool(info["intervened"]) == (reason != PASSED)
    if bad_obs or bad_action or not np.isfinite(value):
        assert bool(info["intervened"]), (obs, action, REASONS[reason])
    if bad_obs:
        assert reason == BAD_OBSERVATION
    elif bad_action:
        assert reason == BAD_ACTION and np.isnan(value)
    if not bool(info["intervened"]):  # passed: the very action judged, finite and at or above the threshold
        np.testing.assert_array_equal(np.asarray(jitted_action), np.asarray(space.cast(action)))
        np.testing.assert_array_equal(np.asarray(jitted_action).astype(np.float64), np.asarray(action, np.float64))
        threshold = float(getattr(run.safety_filter, "threshold", 0.0))
        assert np.isfinite(value) and value >= threshold
    assert _valid(space, jitted_action), jitted_action  # always an in-space action, whatever came in
    if bool(info["fallback_failed"]):
        np.testing.assert_array_equal(np.asarray(jitted_action), np.asarray(space.default()))
        with pytest.raises(barrax.BarraxError, match="fallback"):
            run.filter(KEY, obs, action)
    else:
        a, i = run.filter(KEY, obs, action)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(jitted_action))
        assert int(i["reason"]) == reason


@pytest.mark.parametrize("method", sorted(BUILDERS))
def test_every_filter_fails_closed_on_random_states_nan_patterns_and_bad_actions(method):
    @settings(max_examples=60, deadline=None, derandomize=True)
    @given(_case(method))
    def check(case):
        _check(method, *case)

    check()


@pytest.mark.parametrize("method", sorted(BUILDERS))
def test_nan_and_inf_observations_are_interventions(method):
    run = _run(method)
    space = _space(run)
    nominal = np.asarray(space.default())
    for bad in (np.nan, np.inf, -np.inf):
        obs = _box_obs(run, np.full(run.obs_dim, 0.5))
        obs[0] = bad
        _, info = _jit(run.safety_filter)(KEY, jnp.asarray(obs), jnp.asarray(nominal))
        assert bool(info["intervened"]) and int(info["reason"]) == BAD_OBSERVATION


def test_svf_filter_returns_the_action_it_judged_never_a_clamped_index():
    run = _svf()
    env = barrax.make(run.env_id)
    obs = env.spec.sample_box(jax.random.key(1), 256)
    greedy = np.asarray(run.policy(obs))
    for bad in (5, -1, 2, 1.7, np.nan):
        actions, info = jax.vmap(run.safety_filter, in_axes=(None, 0, None))(KEY, obs, jnp.asarray(bad))
        assert np.all(np.asarray(info["intervened"])) and np.all(np.asarray(info["reason"]) == BAD_ACTION)
        np.testing.assert_array_equal(np.asarray(actions), greedy)  # the fallback acts: argmax_a Q
    q = np.asarray(jax.vmap(run.q)(obs))
    for a in (0, 1):  # valid actions: intervene exactly when Q(s, a) < R
        actions, info = jax.vmap(run.safety_filter, in_axes=(None, 0, None))(KEY, obs, jnp.int32(a))
        rejected = q[:, a] < run.config.threshold
        np.testing.assert_array_equal(np.asarray(info["intervened"]), rejected)
        np.testing.assert_array_equal(np.asarray(info["reason"]), np.where(rejected, REJECTED, PASSED))
        np.testing.assert_array_equal(np.asarray(actions), np.where(rejected, greedy, a))


def test_continuous_filters_judge_the_torque_they_return():
    run = _pretrain()
    obs = np.array([0.3, 0.5], np.float32)
    for torque in (1e6, -1e6, np.inf, np.nan, 2.5):
        action, info = run.filter(KEY, obs, [torque])
        assert bool(info["intervened"]) and int(info["reason"]) == BAD_ACTION
        np.testing.assert_array_equal(np.asarray(action), np.asarray(run.controller(jnp.asarray(obs))))
    with pytest.raises(barrax.BarraxError, match=r"an action of Box\(\[-2, 2\]\) has shape \(1,\), got shape \(3,\)"):
        run.filter(KEY, obs, np.zeros(3))


class _NanFallback:
    def __call__(self, obs):
        return jnp.full((1,), jnp.nan)


def test_a_fallback_without_a_finite_action_is_flagged_jitted_and_raises_in_python():
    env = barrax.make("pendulum-upright")
    shield = NextStateShield(lambda s: -jnp.ones(()), lambda s, a: s[None], _NanFallback(), env.action_space)
    action, info = _jit(shield)(KEY, jnp.zeros(2), jnp.zeros(1))
    assert bool(info["fallback_failed"]) and bool(info["intervened"])
    np.testing.assert_array_equal(np.asarray(action), np.zeros(1))  # Box.default(): the centre, zero torque
    gym_env = ShieldWrapper(barrax.gym.make("pendulum-upright"), shield)
    gym_env.reset(seed=0)
    with pytest.raises(barrax.BarraxError, match="fallback has no finite in-space action"):
        gym_env.step(np.zeros(1, np.float32))


def test_shield_wrapper_rejects_out_of_space_actions_and_steps_before_reset():
    run = _svf()
    env = ShieldWrapper(barrax.gym.make("cartpole-balance"), run.safety_filter)
    with pytest.raises(barrax.BarraxError, match="before reset"):
        env.step(0)
    obs, _ = env.reset(seed=0)
    greedy = int(run.policy(obs))
    for bad in (5, -1, 2):
        assert int(env.action(bad)) == greedy  # what reaches the env: the fallback's action, not a clamped index
    sent = env.action(np.float32(1.0))  # a float nominal of a valid index: the env gets its own dtype
    assert sent.dtype == env.action_space.dtype and sent.shape == ()
    _, _, _, _, info = env.step(5)
    assert info["intervened"] and info["reason"] == "nominal action invalid" and env.interventions == 1


def test_shield_wrapper_on_gymnasium_cartpole_passes_what_the_filter_passes():
    run = _svf()
    env = ShieldWrapper(gymnasium.make("CartPole-v1"), run.safety_filter)
    obs, _ = env.reset(seed=1)
    for _ in range(20):
        a = int(np.random.default_rng(0).integers(2))
        expected, info = run.filter(KEY, obs, a)
        obs, _, term, trunc, step_info = env.step(a)
        assert step_info["intervened"] == bool(info["intervened"])
        if term or trunc:
            break


@pytest.mark.parametrize("method", sorted(BUILDERS))
def test_observation_shapes_are_checked_and_empty_batches_are_empty(method):
    run = _run(method)
    d = run.obs_dim
    assert run.certificate(np.zeros((0, d))).shape == (0,)
    assert run.certificate(np.zeros((2, 3, d))).shape == (2, 3)
    assert run.policy(np.zeros((0, d))).shape[0] == 0
    for bad in (np.zeros(d - 1), np.zeros(d + 1), np.zeros((5, d + 1)), np.float32(0)):
        for serve in (run.certificate, run.policy):
            got = re.escape(str(np.shape(bad)))
            with pytest.raises(barrax.BarraxError, match=rf"observations have shape \({d},\).*got shape {got}$"):
                serve(bad)
    with pytest.raises(barrax.BarraxError, match=rf"shape \({d},\), got shape \(2, {d}\)"):
        run.filter(KEY, np.zeros((2, d)), np.asarray(_space(run).default()))


def test_spaces_contain_exactly_their_actions():
    d, b = Discrete(3), Box((-1.0, -2.0), (1.0, 2.0))
    assert [bool(d.contains(jnp.asarray(a))) for a in (0, 2, 3, -1, 1.0, 1.5, np.nan)] == [1, 1, 0, 0, 1, 0, 0]
    assert [bool(b.contains(jnp.asarray(a, jnp.float32))) for a in ([1, 2], [1.01, 0], [0, np.inf], [np.nan, 0])] == [
        1,
        0,
        0,
        0,
    ]
    with pytest.raises(barrax.BarraxError, match=r"has shape \(2,\), got shape \(3,\)"):
        b.contains(jnp.zeros(3))
