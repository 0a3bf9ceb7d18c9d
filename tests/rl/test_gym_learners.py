"""SAC and PPO on black-box gymnasium envs: they learn a simple task, count every real step and violation, and
reject bad configs and spaces."""

import gymnasium
import numpy as np
import pytest

from barrax import BarraxError
from barrax.envs import SafetyWrapper
from barrax.rl import ppo, sac, sac_gym


class Reach(gymnasium.Env):
    """1-D point: x' = x + 0.1 a, reward -|x'|; unsafe (and terminated by `SafetyWrapper`) when |x| > 2; 30 steps."""

    observation_space = gymnasium.spaces.Box(-5.0, 5.0, (1,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1.5, 1.5))
        self.t = 0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x += 0.1 * float(np.clip(action[0], -1, 1))
        self.t += 1
        return np.array([self.x], np.float32), -abs(self.x), False, self.t >= 30, {}


def make_reach():
    return SafetyWrapper(Reach(), lambda obs: abs(float(obs[0])) > 2.0)


def test_sac_gym_learns_and_counts_every_real_step():
    cfg = sac.SACConfig(total_steps=3000, learning_starts=500, buffer_size=3000, actor_hidden=(32, 32), critic_hidden=(64, 64))
    loop = sac_gym.GymLoopConfig(update_every=50, eval_every=1000, eval_episodes=4)
    seen = []
    state, snaps, counts = sac_gym.train(make_reach, cfg, loop, seed=0, on_snapshot=lambda s, c: seen.append(c))
    assert [s.steps for s in snaps] == [1000, 2000, 3000]
    assert counts["train_steps"] == 3000
    assert counts["eval_steps"] == sum(4 * s.mean_length for s in snaps) == 3 * 4 * 30
    assert counts["episodes"] == 100  # 3000 steps of 30-step episodes, none unsafe once learning works
    assert len(seen) == 3 and seen[-1]["eval_steps"] == counts["eval_steps"]
    # the deterministic policy steers to the origin: a random policy's return is about -30 * 0.9
    assert snaps[-1].mean_return > -12, [s.mean_return for s in snaps]
    assert int(state.step) == (3000 - 500) // 50 * 50


class Counting(gymnasium.Wrapper):
    """Counts the steps and the unsafe steps that pass through it, independently of the learner."""

    steps = 0
    unsafe = 0

    def step(self, action):
        out = self.env.step(action)
        Counting.steps += 1
        Counting.unsafe += int(out[4]["unsafe"])
        return out


def test_sac_gym_counts_violations_in_training_and_evaluation():
    cfg = sac.SACConfig(total_steps=600, learning_starts=300, buffer_size=600, actor_hidden=(8,), critic_hidden=(8,))
    loop = sac_gym.GymLoopConfig(update_every=50, eval_every=300, eval_episodes=3)
    Counting.steps = Counting.unsafe = 0

    def make_tight():  # |x| > 1.6 is unsafe: random actions from x0 in [-1.5, 1.5] often leave it
        return Counting(SafetyWrapper(Reach(), lambda obs: abs(float(obs[0])) > 1.6))

    _, _, counts = sac_gym.train(make_tight, cfg, loop, seed=1)
    assert counts["train_steps"] + counts["eval_steps"] == Counting.steps
    assert counts["train_violations"] + counts["eval_violations"] == Counting.unsafe
    assert counts["train_violations"] > 0


def test_sac_gym_rejects_bad_loops():
    cfg = sac.SACConfig(total_steps=100, learning_starts=10, buffer_size=100)
    with pytest.raises(BarraxError, match="update_every"):
        sac_gym.train(make_reach, cfg, sac_gym.GymLoopConfig(update_every=30))
    with pytest.raises(BarraxError, match="Box"):
        sac_gym.train(lambda: gymnasium.make("CartPole-v1"), cfg, sac_gym.GymLoopConfig(update_every=50, eval_every=100))


def test_ppo_learns_the_reach_task_and_counts():
    cfg = ppo.PPOConfig(total_steps=12 * 512, num_steps=512, minibatches=8, hidden=(32, 32))
    policy, counts = ppo.train(make_reach, cfg, seed=0)
    assert counts["steps"] == 12 * 512
    assert counts["violations"] == 0 or counts["violations"] <= counts["episodes"]
    first, last = counts["curve"][0]["return"], counts["curve"][-1]["return"]
    assert last > first + 3, (first, last)
    env = make_reach()
    total = []
    for e in range(5):
        obs, _ = env.reset(seed=100 + e)
        ret, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(np.asarray(policy(obs)))
            ret, done = ret + r, term or trunc
        total.append(ret)
    assert np.mean(total) > -12, total


def test_ppo_config_errors():
    with pytest.raises(BarraxError, match="minibatches"):
        ppo.train(make_reach, ppo.PPOConfig(total_steps=1000, num_steps=100, minibatches=7))
