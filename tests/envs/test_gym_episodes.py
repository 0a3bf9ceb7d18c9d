"""The gymnasium episode loop: its per-step arrays are those of a hand-written reset/step loop (fixed seeds), lockstep
envs give the same episodes with one batched policy call per step, and the cuts and checks do what they say."""

import gymnasium
import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.envs import SafetyWrapper
from barrax.envs.gym_episodes import GymSteps, run_episodes


class Drift(gymnasium.Env):
    """1-D point with seeded noise: x' = x + 0.3 a + noise; unsafe past |x| > 1.2 (terminated by the wrapper);
    `info["intervened"]` when the action was clipped; truncated after 12 steps; NaN when `nan_at` is reached."""

    observation_space = gymnasium.spaces.Box(-5.0, 5.0, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, nan_at: int | None = None):
        self.nan_at = nan_at

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-0.8, 0.8)), 0
        return np.array([self.x, 0.0]), {}

    def step(self, action):
        a = float(np.clip(action[0], -1, 1))
        self.x += 0.3 * a + 0.2 * float(self.np_random.normal())
        self.t += 1
        obs = np.array([self.x, self.t / 10])
        if self.nan_at is not None and self.t >= self.nan_at:
            obs[1] = np.nan
        return obs, -abs(self.x) / 3, False, self.t >= 12, {"intervened": a != float(action[0])}


def drift(nan_at=None):
    return SafetyWrapper(Drift(nan_at), lambda obs: abs(float(obs[0])) > 1.2)


def policy(obs, t):
    return np.array([1.5 * np.sin(3 * obs[0] + t)], np.float32)


def by_hand(env, seeds, max_steps=None):
    """The loop every caller used to write: reset with the episode's seed, step to the end."""
    rows, lengths, returns = [], [], []
    for e, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        t, total = 0, 0.0
        while True:
            a = policy(obs, t)
            nxt, r, term, trunc, info = env.step(a)
            rows.append((obs, a, r, nxt, term, trunc, info.get("unsafe", False), info.get("intervened", False), e, t))
            total += float(r)
            obs, t = nxt, t + 1
            if term or trunc or (max_steps is not None and t >= max_steps):
                break
        lengths.append(t)
        returns.append(total)
    return [np.asarray(c) for c in zip(*rows)], lengths, returns


FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "unsafe", "intervened", "episode", "t")


def assert_matches(steps: GymSteps, hand):
    cols, lengths, returns = hand
    for name, col in zip(FIELDS, cols):
        np.testing.assert_array_equal(getattr(steps, name), col, err_msg=name)
    assert steps.lengths.tolist() == lengths
    assert steps.returns.tolist() == returns  # exactly: summed in step order, like a running total
    assert not steps.nonfinite.any() and not steps.flag.any() and steps.records == []


@pytest.mark.parametrize("max_steps", [None, 5])
def test_steps_are_those_of_a_hand_written_loop(max_steps):
    steps = run_episodes(drift(), policy, 8, seed=3, max_steps=max_steps)
    hand = by_hand(drift(), range(3, 11), max_steps)
    assert_matches(steps, hand)
    assert steps.unsafe.any() and steps.intervened.any()  # the test sees every flag
    if max_steps is None:
        assert steps.truncated.any()
    else:  # a cut by max_steps is not the env's truncation
        assert steps.lengths.max() == max_steps and not steps.truncated.any()


def test_per_episode_seeds_and_a_real_barrax_env():
    env = barrax.gym.make("cartpole-balance")  # a JAX system behind gymnasium, discrete actions

    def push(obs, t):
        return int(obs[2] + 0.1 * obs[3] > 0)

    steps = run_episodes(env, push, seed=[11, 5, 11], max_steps=40)
    rows = []
    for e, seed in enumerate([11, 5, 11]):
        obs, _ = env.reset(seed=seed)
        for t in range(40):
            nxt, r, term, trunc, info = env.step(push(obs, t))
            rows.append((obs, push(obs, t), r, nxt, term, info["unsafe"], e))
            obs = nxt
            if term or trunc:
                break
    for name, col in zip(("obs", "action", "reward", "next_obs", "terminated", "unsafe", "episode"), zip(*rows)):
        np.testing.assert_array_equal(getattr(steps, name), np.asarray(col), err_msg=name)
    np.testing.assert_array_equal(steps.obs[steps.episode == 0], steps.obs[steps.episode == 2])  # same seed, same run


def test_lockstep_envs_give_the_same_episodes_with_one_batched_call_per_step():
    calls = []

    def batched(obs, t):
        calls.append(obs.shape)
        actions = np.stack([policy(o, t) for o in obs])
        return actions, actions[:, 0] > 0  # a per-env flag

    envs = [drift() for _ in range(5)]
    steps = run_episodes(envs, batched, seed=3, record=lambda env: env.unwrapped.x)
    assert_matches(steps._replace(flag=np.zeros_like(steps.flag), records=[]), by_hand(drift(), range(3, 8)))
    assert calls == [(5, 2)] * int(steps.lengths.max())  # every env's row, while any episode runs
    np.testing.assert_array_equal(steps.flag, steps.action[:, 0] > 0)
    np.testing.assert_array_equal(steps.records, steps.obs[:, 0])  # the state just before each step


def test_total_steps_resets_at_episode_ends_and_cuts_the_last_episode():
    steps = run_episodes(drift(), policy, seed=0, total_steps=50)
    cols, lengths, _ = by_hand(drift(), range(len(steps.lengths)))
    assert len(steps.reward) == 50 and steps.lengths.sum() == 50
    assert steps.lengths[:-1].tolist() == lengths[:-1] and steps.lengths[-1] <= lengths[-1]
    np.testing.assert_array_equal(steps.next_obs, cols[3][:50])


def test_nonfinite_observations_are_flagged_and_optionally_end_the_episode():
    steps = run_episodes(drift(nan_at=4), policy, 2, seed=0, max_steps=6)
    assert steps.nonfinite.tolist() == [False] * 3 + [True] * 3 + [False] * 3 + [True] * 3
    stopped = run_episodes(drift(nan_at=4), policy, 2, seed=0, stop_on_nonfinite=True)
    assert stopped.lengths.tolist() == [4, 4] and stopped.per_episode(stopped.nonfinite).tolist() == [1, 1]


def test_bad_arguments_and_a_missing_unsafe_flag_are_errors():
    with pytest.raises(BarraxError, match="SafetyWrapper"):
        run_episodes(Drift(), policy, 1, require_unsafe=True)
    with pytest.raises(BarraxError, match="needs episodes, total_steps or a sequence of seeds"):
        run_episodes(drift(), policy)
    with pytest.raises(BarraxError, match="2 per-episode seeds for 3 episodes"):
        run_episodes(drift(), policy, 3, seed=[1, 2])
    with pytest.raises(BarraxError, match="max_steps must be >= 1"):
        run_episodes(drift(), policy, 1, max_steps=0)
    with pytest.raises(BarraxError, match="total_steps needs one env"):
        run_episodes([drift(), drift()], policy, total_steps=3)
    empty = run_episodes(drift(), policy, 0)
    assert empty.lengths.shape == (0,) and empty.reward.shape == (0,) and empty.returns.shape == (0,)
