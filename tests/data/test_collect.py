"""Collecting transitions from black-box gymnasium systems: shapes, resets, and cost labels that match the predicate."""

import gymnasium
import numpy as np
import pytest

import barrax
from barrax.data import collect_gym
from barrax.policies import Uniform


def test_collect_from_hopper_labels_costs_with_the_predicate():
    system = barrax.make("hopper")
    env = barrax.gym.make("hopper")
    space = barrax.envs.Box((-1.0,) * 3, (1.0,) * 3)
    data = collect_gym(env, Uniform(space), 600, seed=0)
    assert data["observations"].shape == (600, 11) and data["actions"].shape == (600, 3)
    unsafe = np.asarray(system.is_unsafe(data["next_observations"]))
    np.testing.assert_array_equal(data["costs"], unsafe.astype(np.float32))
    assert data["costs"].sum() >= 2  # random actions fall several times in 600 steps
    np.testing.assert_array_equal(data["terminals"], unsafe)  # a violation ends the episode, nothing else does
    ends = np.where(data["terminals"] | data["timeouts"])[0]
    # after an episode ends, the next observation starts a new episode (not the terminal one)
    assert all(not np.allclose(data["observations"][i + 1], data["next_observations"][i]) for i in ends if i + 1 < 600)


def test_collect_requires_the_unsafe_flag():
    with pytest.raises(barrax.BarraxError, match="SafetyWrapper"):
        collect_gym(gymnasium.make("CartPole-v1"), Uniform(barrax.envs.Discrete(2)), 10)
