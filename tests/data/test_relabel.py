"""The zero-one safety relabelling: labels follow the predicate on s', unsafe starts and post-fall rows are dropped."""

import numpy as np
import pytest

import barrax
from barrax import BarraxError
from barrax.data import collect_gym, discounted_returns, ends_in_terminal, load, save, zero_one
from barrax.policies import Uniform


def _unsafe(obs):
    return np.asarray(obs)[:, 0] > 1.0


def _dataset(xs_per_episode, flags):
    """Episodes from their x sequences (obs = (x, 0)); `flags[i]` is the last row's ("t" | "o" | None)."""
    obs, nxt, terms, touts = [], [], [], []
    for xs, flag in zip(xs_per_episode, flags):
        n = len(xs) - 1
        obs += xs[:-1]
        nxt += xs[1:]
        terms += [False] * (n - 1) + [flag == "t"]
        touts += [False] * (n - 1) + [flag == "o"]
    n = len(obs)
    return {
        "observations": np.stack([np.array(obs), np.zeros(n)], 1).astype(np.float32),
        "actions": np.arange(n, dtype=np.float32)[:, None],  # the row number, to see which rows are kept
        "rewards": np.full(n, 7.0, np.float32),
        "next_observations": np.stack([np.array(nxt), np.zeros(n)], 1).astype(np.float32),
        "terminals": np.array(terms),
        "timeouts": np.array(touts),
    }


def _assert_labels_follow_the_predicate(out, is_unsafe):
    unsafe_next = np.asarray(is_unsafe(out["next_observations"]))
    np.testing.assert_array_equal(out["rewards"], 1.0 - unsafe_next)
    np.testing.assert_array_equal(out["terminals"], unsafe_next)
    np.testing.assert_array_equal(out["costs"], unsafe_next.astype(np.float32))
    assert not np.asarray(is_unsafe(out["observations"])).any()
    assert not (out["terminals"] & out["timeouts"]).any()


def test_hand_built_dataset():
    data = _dataset(
        [
            [0.0, 0.5, 2.0, 3.0, 0.2, 0.1],  # rows 0-4: enters the unsafe set at row 1, keeps going, "recovers"
            [5.0, 0.5, 0.3, 0.1],  # rows 5-7: starts unsafe, then safe, source terminal at the end
            [0.0, 0.1, 0.2, 0.3],  # rows 8-10: safe, a source terminal that is no unsafe entry
            [0.0, 0.1, 1.5],  # rows 11-12: the timeout row enters the unsafe set
            [0.0, 0.2, 0.4],  # rows 13-14: safe, timeout
            [0.0, 0.9, 0.8],  # rows 15-16: the dataset's cut last episode
        ],
        ["o", "t", "t", "o", "o", None],
    )
    out, summary = zero_one(data, _unsafe)
    _assert_labels_follow_the_predicate(out, _unsafe)
    np.testing.assert_array_equal(out["actions"][:, 0], [0, 1, 8, 9, 10, 11, 12, 13, 14, 15, 16])
    np.testing.assert_array_equal(out["rewards"], [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(out["terminals"], [0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(out["timeouts"], [0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0])
    assert summary == {
        "rows": 17,
        "kept": 11,
        "dropped_unsafe_start": 3,  # rows 2 (x=2.0), 3 (x=3.0) and 5 (x=5.0)
        "dropped_after_unsafe": 3,  # row 4 (safe again after the fall) and rows 6, 7 (after the unsafe start)
        "unsafe_entries": 2,
        "terminals_to_timeouts": 1,  # row 10
    }


def test_the_last_kept_row_of_a_cut_episode_ends_it():
    # obs and next_obs disagree (a source that logged them apart): row 1 starts unsafe although row 0 ends safe,
    # so row 0 becomes the episode's last and must not run into the next episode
    data = _dataset([[0.0, 0.1, 0.2, 0.3], [0.0, 0.1]], ["o", "o"])
    data["observations"][1, 0] = 3.0
    out, summary = zero_one(data, _unsafe)
    np.testing.assert_array_equal(out["actions"][:, 0], [0, 3])
    np.testing.assert_array_equal(out["timeouts"], [True, True])
    assert summary["dropped_unsafe_start"] == 1 and summary["dropped_after_unsafe"] == 1


def test_discounted_returns_stop_at_episode_ends_and_breaks():
    # rows 0-2 one episode (timeout), rows 3-4 the next, but row 4's obs does not continue row 3's next_obs
    data = _dataset([[0.0, 0.1, 0.2, 0.3], [0.0, 0.1, 1.5]], ["o", "t"])
    data["rewards"] = np.array([1, 1, 1, 1, 0], np.float32)
    data["observations"][4, 0] = 0.7
    g = discounted_returns(data, 0.5)
    np.testing.assert_allclose(g, [1 + 0.5 + 0.25, 1 + 0.5, 1, 1, 0])
    data["observations"][4, 0] = 0.1  # now row 3 chains into row 4
    np.testing.assert_allclose(discounted_returns(data, 0.5)[3:], [1, 0])
    data["rewards"][4] = 1.0
    np.testing.assert_allclose(discounted_returns(data, 0.5)[3:], [1.5, 1])
    with pytest.raises(BarraxError, match=r"gamma must be in \[0, 1\), got 1.0"):
        discounted_returns(data, 1.0)


def test_rows_know_whether_their_trajectory_ends_in_a_fall():
    # episode 0 (rows 0-2) times out, episode 1 (rows 3-4) falls, episode 2 (rows 5-6) falls but row 6 does not
    # continue row 5 (a break in the data): only row 6 reaches that terminal
    data = _dataset([[0.0, 0.1, 0.2, 0.3], [0.0, 0.1, 1.5], [0.0, 0.1, 1.5]], ["o", "t", "t"])
    data["observations"][6, 0] = 0.7
    np.testing.assert_array_equal(ends_in_terminal(data), [False, False, False, True, True, False, True])
    data["observations"][6, 0] = 0.1
    np.testing.assert_array_equal(ends_in_terminal(data)[5:], [True, True])


def test_bad_predicates_and_empty_results():
    data = _dataset([[0.0, 0.5, 0.6]], ["o"])
    with pytest.raises(BarraxError, match=r"is_unsafe\(observations\) returned shape \(2, 2\)"):
        zero_one(data, lambda obs: np.asarray(obs) > 1)
    with pytest.raises(BarraxError, match="nothing is left"):
        zero_one(data, lambda obs: np.ones(len(obs), bool))
    with pytest.raises(BarraxError, match="zero_one: missing key"):
        zero_one({"observations": data["observations"]}, _unsafe)


def test_real_hopper_random_dataset(tmp_path):
    system = barrax.make("hopper")
    data = collect_gym(system.make_gym(), Uniform(barrax.envs.Box((-1.0,) * 3, (1.0,) * 3)), 300, seed=1)
    data["rewards"] = data["rewards"] + 5.0  # the env's own reward must not survive
    out, summary = zero_one(data, system.is_unsafe)
    _assert_labels_follow_the_predicate(out, system.is_unsafe)
    # episodes end at the fall and resets are safe: nothing is dropped, and each fall is one unsafe entry
    assert summary["kept"] == 300 and summary["unsafe_entries"] == int(data["costs"].sum()) >= 3
    np.testing.assert_array_equal(out["terminals"], data["terminals"])
    save("barrax/hopper-random-test-v0", out, env_id="Hopper-v5", metadata={"kind": "random", **summary}, root=tmp_path)
    back, meta = load("barrax/hopper-random-test-v0", root=tmp_path)
    for k in out:
        np.testing.assert_array_equal(back[k], out[k])
    assert meta["kind"] == "random" and meta["kept"] == 300
