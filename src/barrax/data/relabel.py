"""Relabelling offline datasets for safe value functions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._errors import BarraxError
from .offline import check_arrays


def _predicate(is_unsafe: Callable, obs: np.ndarray, what: str) -> np.ndarray:
    out = np.asarray(is_unsafe(obs))
    if out.shape != (len(obs),) or out.dtype.kind not in "biuf":
        raise BarraxError(
            f"zero_one: is_unsafe({what}) returned shape {out.shape} dtype {out.dtype}; expected ({len(obs)},) bool"
        )
    return out.astype(bool)


def zero_one(arrays, is_unsafe: Callable) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The zero-one safety relabelling of Safe Value Functions (Theorem IV.1), on s' rather than s.

    `is_unsafe` maps a batch of observations (N, obs_dim) to (N,) bools (numpy or jax arrays). For each kept row:
    - `rewards` = 1 - unsafe(next_obs) and `terminals` = unsafe(next_obs): the transition that enters the unsafe set
      carries reward 0 and ends the episode; `costs` = unsafe(next_obs) as float32;
    - `timeouts` = the source episode ended there (a timeout, or a source terminal that is not an unsafe entry, which
      becomes a truncation), or later rows of its episode were dropped, and it is not an unsafe entry.
    Dropped rows: those whose start obs is already unsafe (they can't occur in the safe-terminated MDP), and those
    that come after an unsafe observation within the same source episode (a source that kept going after a fall).
    The source's own terminals and rewards are not reused.

    Returns `(arrays, summary)`; summary counts `rows` (input), `kept`, `dropped_unsafe_start`, `dropped_after_unsafe`
    (safe start, but after an unsafe observation in the episode), `unsafe_entries` (kept rows with terminals) and
    `terminals_to_timeouts` (source terminals that did not enter the unsafe set).
    """
    data = check_arrays(arrays, "zero_one")
    n = len(data["rewards"])
    unsafe_start = _predicate(is_unsafe, data["observations"], "observations")
    unsafe_next = _predicate(is_unsafe, data["next_observations"], "next_observations")
    ends = data["terminals"] | data["timeouts"]
    episode = np.concatenate([[0], np.cumsum(ends)[:-1]])
    first = np.flatnonzero(np.concatenate([[True], episode[1:] != episode[:-1]]))  # first row of each episode
    flag = (unsafe_start | unsafe_next).astype(np.int64)
    seen = np.cumsum(flag) - flag  # unsafe observations in rows strictly before, from the dataset's start
    after_unsafe = seen - seen[first][episode] > 0  # ... within the same episode
    keep = ~unsafe_start & ~after_unsafe
    # the last kept row of an episode whose later rows were dropped is where that episode now ends
    last_kept = np.zeros(n, bool)
    kept_rows = np.flatnonzero(keep)
    if len(kept_rows):
        is_last = np.concatenate([episode[kept_rows][1:] != episode[kept_rows][:-1], [True]])
        last_kept[kept_rows[is_last]] = True
    truncated_here = last_kept & (np.concatenate([episode[1:] == episode[:-1], [False]]))
    out = {
        "observations": data["observations"][keep],
        "actions": data["actions"][keep],
        "rewards": (1.0 - unsafe_next[keep]).astype(np.float32),
        "next_observations": data["next_observations"][keep],
        "terminals": unsafe_next[keep],
        "timeouts": ((ends | truncated_here) & ~unsafe_next)[keep],
        "costs": unsafe_next[keep].astype(np.float32),
    }
    summary = {
        "rows": n,
        "kept": int(keep.sum()),
        "dropped_unsafe_start": int(unsafe_start.sum()),
        "dropped_after_unsafe": int((~unsafe_start & after_unsafe).sum()),
        "unsafe_entries": int(out["terminals"].sum()),
        "terminals_to_timeouts": int((data["terminals"] & ~unsafe_next & keep).sum()),
    }
    if not keep.any():
        raise BarraxError(f"zero_one: every one of the {n} rows starts unsafe or follows an unsafe observation; nothing is left")
    return out, summary


def discounted_returns(arrays, gamma: float) -> np.ndarray:
    """The discounted return of each row's own trajectory in the dataset, sum_k gamma^k r_{t+k}, to its episode's end.

    An episode ends at a terminal or a timeout, at the last row, and wherever `next_observations[t]` is not
    `observations[t + 1]` (rows that do not continue each other are never chained). Nothing is bootstrapped past a
    timeout. With rewards >= 0 (the zero-one safety reward) and deterministic dynamics, the return of the recorded
    action sequence from (s_t, a_t) is a lower bound on the optimal Q*(s_t, a_t): the learners' `mc_lower_bound`.
    """
    if not 0 <= gamma < 1:
        raise BarraxError(f"discounted_returns: gamma must be in [0, 1), got {gamma!r}")
    data = check_arrays(arrays, "discounted_returns")
    rewards = data["rewards"].astype(np.float64)
    n = len(rewards)
    chained = _chained(data)
    out = np.empty(n, np.float64)
    g = 0.0
    for t in range(n - 1, -1, -1):  # 1M rows: 0.5 s measured; a scan buys nothing at this size
        g = rewards[t] + (gamma * g if chained[t] else 0.0)
        out[t] = g
    return out.astype(np.float32)


def _chained(data) -> np.ndarray:
    """Whether row t's trajectory continues at row t + 1 (`discounted_returns`' episodes)."""
    chained = ~(data["terminals"] | data["timeouts"])
    chained[-1] = False
    chained[:-1] &= np.all(data["next_observations"][:-1] == data["observations"][1:], axis=1)
    return chained


def ends_in_terminal(arrays) -> np.ndarray:
    """Whether each row's own trajectory (as `discounted_returns` chains them) ends at a terminal: for the zero-one
    relabelling, a fall, so its discounted return is the behaviour policy's exact value rather than a lower bound."""
    data = check_arrays(arrays, "ends_in_terminal")
    chained, terminals = _chained(data), data["terminals"].astype(bool)
    out = np.empty(len(terminals), bool)
    last = False
    for t in range(len(terminals) - 1, -1, -1):
        last = bool(terminals[t]) or (bool(chained[t]) and last)
        out[t] = last
    return out


__all__ = ["discounted_returns", "ends_in_terminal", "zero_one"]
