"""Collecting transitions from black-box gymnasium systems: shapes, resets, and cost labels that match the predicate."""

import re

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


def _slider_system():
    """Pendulum-v1 near upright, unsafe beyond 0.3 rad: a cheap black-box system for collection tests."""
    return barrax.envs.GymSystem(
        "slider-test", "Pendulum-v1", lambda o: np.asarray(o)[..., 0] < np.cos(0.3), 50, 0.05, 3, 1, "|theta| > 0.3",
        action_high=2.0, reset_options=(("x_init", 0.1), ("y_init", 0.1)),
    )  # fmt: skip


def test_collect_episodes_counts_every_step_and_violation_of_a_callable_policy():
    system = _slider_system()
    calls = []

    def push(obs):
        calls.append(np.asarray(obs).copy())
        return np.full(1, 2.0 if obs[1] >= 0 else -2.0)  # away from upright: every episode falls

    arrays, counts = barrax.data.collect_episodes(system, push, 4, seed=0)
    assert counts["steps"] == len(arrays["rewards"]) == len(calls) and counts["episodes"] == 4
    assert counts["violations"] == 4 == int(arrays["terminals"].sum()) == int(arrays["costs"].sum())
    np.testing.assert_array_equal(arrays["observations"], np.stack(calls).astype(np.float32))
    np.testing.assert_array_equal(arrays["actions"][:, 0], np.where(arrays["observations"][:, 1] >= 0, 2.0, -2.0))
    safe, counts = barrax.data.collect_episodes(system, lambda obs: np.zeros(1), 2, seed=0)
    assert counts["steps"] <= 2 * system.horizon and int(safe["timeouts"].sum()) + counts["violations"] == 2


def test_collect_episodes_random_is_seeded_and_inside_the_action_box():
    system = _slider_system()
    a, _ = barrax.data.collect_episodes(system, "random", 3, seed=1)
    b, _ = barrax.data.collect_episodes(system, "random", 3, seed=1)
    np.testing.assert_array_equal(a["actions"], b["actions"])
    assert np.abs(a["actions"]).max() <= 2.0 and np.abs(a["actions"]).max() > 1.0


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros((1, 1)), "shape (1, 1)"),
        (np.array([np.inf]), "expected finite values"),
        (np.array([2.5]), "the system's action box"),
        ("left", "expected a float array of shape (1,)"),
    ],
)
def test_collect_dataset_rejects_bad_actions_and_writes_nothing(tmp_path, monkeypatch, action, message):
    system = _slider_system()
    barrax.envs.register("slider-test", lambda: system, overwrite=True)
    monkeypatch.setattr(barrax.data.collect, "load_policy", lambda spec: lambda obs: action)
    try:
        with pytest.raises(barrax.BarraxError, match=re.escape(message)) as e:
            barrax.data.collect_dataset("slider-test", "my.module:fn", 2, root=tmp_path)
        assert "at step 0 (obs [" in str(e.value)
    finally:
        barrax.envs.unregister("slider-test")
    assert not list(tmp_path.rglob("*"))


def test_collect_dataset_writes_a_dataset_and_refuses_to_overwrite_it(tmp_path):
    barrax.envs.register("slider-test", _slider_system, overwrite=True)
    try:
        did, meta = barrax.data.collect_dataset("slider-test", "random", 3, seed=2, root=tmp_path)
        assert did == "barrax/slider-test-random-e3-s2-v0"
        arrays, stored = barrax.data.load(did, root=tmp_path)
        assert stored["steps"] == meta["steps"] == len(arrays["rewards"]) and stored["policy"] == "random"
        with pytest.raises(barrax.BarraxError, match="already exists"):
            barrax.data.collect_dataset("slider-test", "random", 3, seed=2, root=tmp_path)
        with pytest.raises(barrax.BarraxError, match="bad dataset id"):
            barrax.data.collect_dataset("slider-test", "random", 3, name="no version", root=tmp_path)
    finally:
        barrax.envs.unregister("slider-test")


def test_load_policy_names_what_is_wrong(tmp_path):
    file = tmp_path / "pol.py"
    file.write_text("import numpy as np\nX = 3\ndef act(obs):\n    return np.zeros(1)\n")
    assert barrax.data.load_policy(f"{file}:act")(np.zeros(3)).shape == (1,)
    for spec, message in (
        (f"{file}:nope", "has no attribute 'nope'"),
        (f"{file}:X", "is not callable"),
        ("no_such_module_xyz:fn", "module 'no_such_module_xyz' not found"),
        ("just-a-name", "expected 'random' or an import path"),
    ):
        with pytest.raises(barrax.BarraxError, match=re.escape(message)):
            barrax.data.load_policy(spec)
