"""Episodes of a gymnasium env (a black-box system) with a policy, as flat per-step arrays.

`run_episodes` is the one host loop over `reset` and `step` that evaluation, data collection and the learners on
black-box systems share: one env episode by episode, or several envs in lockstep so the policy is called once per
step on all of them (one batched, jitted call). Every step taken is returned, so callers count every real step
and violation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium
import numpy as np

from .._errors import BarraxError

__all__ = ["GymSteps", "run_episodes"]


class GymSteps(NamedTuple):
    """Every step taken, episode after episode (episode 0's steps in order, then episode 1's, ...): arrays (N, ...).

    `reward` is float64 (the env's rewards, exactly); `per_episode` sums any per-step array over each episode in
    step order, so it equals a running total kept step by step.
    """

    obs: np.ndarray
    """The observation the action was taken in."""
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    """The env's own truncation (a cut by `max_steps` or `total_steps` is not one)."""
    unsafe: np.ndarray
    """`bool(info.get("unsafe", False))`."""
    intervened: np.ndarray
    """`bool(info.get("intervened", False))` (e.g. `barrax.filters.ShieldWrapper`)."""
    nonfinite: np.ndarray
    """Whether `next_obs` has NaN or inf."""
    flag: np.ndarray
    """The policy's own per-step flag when it returns `(action, flag)`, else False."""
    episode: np.ndarray
    """The episode index of each step."""
    t: np.ndarray
    """The step's index within its episode."""
    lengths: np.ndarray
    """(E,) steps per episode."""
    records: list
    """`record(env)` just before each step, one per row (empty without `record`)."""

    def per_episode(self, x: np.ndarray) -> np.ndarray:
        """(E, ...) the sum of per-step `x` (N, ...) over each episode's steps, added in step order (as `np.cumsum`:
        bools and ints count as int64, floats keep their dtype)."""
        x = np.asarray(x)
        dtype = np.cumsum(x[:0], axis=0).dtype
        out = np.zeros((len(self.lengths), *x.shape[1:]), dtype)
        ends = np.cumsum(self.lengths)
        for e, (lo, hi) in enumerate(zip(ends - self.lengths, ends)):
            if hi > lo:
                out[e] = np.cumsum(x[lo:hi], axis=0)[-1]
        return out

    @property
    def returns(self) -> np.ndarray:
        """(E,) undiscounted return of each episode (float64)."""
        return self.per_episode(self.reward)


def _seeds(seed: int | Sequence[int], episodes: int | None) -> Callable[[int], int]:
    if isinstance(seed, (int, np.integer)):
        return lambda e: int(seed) + e
    seeds = [int(s) for s in seed]
    if episodes is not None and episodes != len(seeds):
        raise BarraxError(f"seed has {len(seeds)} per-episode seeds for {episodes} episodes")
    return lambda e: seeds[e]


def run_episodes(
    env: gymnasium.Env | Sequence[gymnasium.Env],
    policy: Callable[[Any, int], Any],
    episodes: int | None = None,
    *,
    seed: int | Sequence[int] = 0,
    max_steps: int | None = None,
    total_steps: int | None = None,
    stop_on_nonfinite: bool = False,
    require_unsafe: bool = False,
    record: Callable[[gymnasium.Env], Any] | None = None,
) -> GymSteps:
    """Run episodes of `policy(obs, t) -> action` (or `(action, flag)`) on a gymnasium env; returns every step.

    Args:
        env: one env, whose episodes run one after another; or a sequence of envs, one episode each, run in
            lockstep: then `policy` gets the stacked observations (B, ...) of all of them (an ended episode's row
            keeps its last observation and its action is ignored) and returns (B, ...) actions (and flags), once
            per step while any episode runs.
        policy: `policy(obs, t)` with the raw observation and the step index `t` within the episode; the action
            (as `np.asarray`) goes to `env.step` and into `GymSteps.action`.
        episodes: how many episodes (one env; a sequence of envs runs `len(env)`); None = as many as
            `seed` lists, or until `total_steps`.
        seed: episode `e` starts with `reset(seed=seed + e)`, or `reset(seed=seed[e])` for a sequence.
        max_steps: cut every episode after this many steps (envs without a time limit of their own).
        total_steps: stop after this many steps in all (one env only); the last episode may be cut short.
        stop_on_nonfinite: also end an episode at a NaN or inf observation.
        require_unsafe: raise unless every step's `info` has `"unsafe"`.
        record: `record(env)` just before each step (e.g. a MuJoCo state), kept in `GymSteps.records`.

    Returns:
        `GymSteps`, the steps in episode order. An episode ends at `terminated` or `truncated`, at `max_steps`,
        or (with `stop_on_nonfinite`) at a non-finite observation.

    Raises:
        BarraxError: no way to know when to stop, a bad count, or `require_unsafe` and an `info` without it.

    Why: the one reset/step loop of every black-box caller, so they all count steps and violations the same way.
    """
    envs, episodes = _plan(env, episodes, seed, max_steps, total_steps)
    stepper = _Stepper(envs, record, require_unsafe, stop_on_nonfinite, max_steps)

    def act(obs, t):
        out = policy(obs, t)
        return (out[0], out[1]) if isinstance(out, tuple) else (out, None)

    if not isinstance(env, gymnasium.Env):
        _lockstep(stepper, act, _seeds(seed, episodes))
    else:
        _one_after_another(stepper, act, _seeds(seed, episodes), episodes, total_steps)
    return _gather(stepper.rows, record is not None)


def _plan(env, episodes, seed, max_steps, total_steps) -> tuple[list[gymnasium.Env], int | None]:
    """The envs to step and the number of episodes (None: until `total_steps`), the arguments checked."""
    if not isinstance(env, gymnasium.Env):
        envs = list(env)
        if episodes is not None and episodes != len(envs):
            raise BarraxError(f"{len(envs)} envs run {len(envs)} lockstep episodes, not episodes={episodes}")
        if total_steps is not None:
            raise BarraxError("total_steps needs one env; lockstep envs run one whole episode each")
        episodes = len(envs)
    elif episodes is None and total_steps is None and isinstance(seed, (int, np.integer)):
        raise BarraxError("run_episodes needs episodes, total_steps or a sequence of seeds to know when to stop")
    else:
        envs = [env]
    if episodes is None and not isinstance(seed, (int, np.integer)):
        episodes = len(seed)
    for name, n in (("episodes", episodes), ("max_steps", max_steps), ("total_steps", total_steps)):
        if n is not None and n < (0 if name == "episodes" else 1):
            raise BarraxError(f"{name} must be >= {0 if name == 'episodes' else 1}, got {n}")
    return envs, episodes


class _Stepper:
    """Steps the envs and keeps one row per step, per episode (`rows[e]`)."""

    def __init__(self, envs, record, require_unsafe: bool, stop_on_nonfinite: bool, max_steps: int | None):
        self.envs, self.record, self.require_unsafe = envs, record, require_unsafe
        self.stop_on_nonfinite, self.max_steps = stop_on_nonfinite, max_steps
        self.rows: list[list[tuple]] = []

    def step(self, i: int, e: int, t: int, obs, action, flag) -> tuple[Any, bool]:
        """Step env `i` in episode `e`; returns the next observation and whether the episode ended."""
        kept = self.record(self.envs[i]) if self.record is not None else None
        nxt, reward, terminated, truncated, info = self.envs[i].step(action)
        nxt = np.array(nxt)  # a copy: an env may reuse its observation buffer
        if self.require_unsafe and "unsafe" not in info:
            raise BarraxError("the env's info has no 'unsafe': wrap it in barrax.envs.SafetyWrapper(env, is_unsafe)")
        nonfinite = not np.all(np.isfinite(nxt))
        unsafe, intervened = bool(info.get("unsafe", False)), bool(info.get("intervened", False))
        row = (obs, action, float(reward), nxt, bool(terminated), bool(truncated), unsafe, intervened, nonfinite, flag, t, kept)
        self.rows[e].append(row)
        cut = self.max_steps is not None and t + 1 >= self.max_steps
        return nxt, bool(terminated or truncated or (self.stop_on_nonfinite and nonfinite) or cut)


def _lockstep(stepper: _Stepper, act, seed_of) -> None:
    """One episode per env, all stepped together: one batched policy call per step while any runs."""
    envs = stepper.envs
    stepper.rows = [[] for _ in envs]
    obs = [np.array(e_.reset(seed=seed_of(i))[0]) for i, e_ in enumerate(envs)]
    alive = np.ones(len(envs), bool)
    t = 0
    while alive.any():
        action, flag = act(np.stack(obs), t)
        action = np.asarray(action)
        flags = np.zeros(len(envs), bool) if flag is None else np.asarray(flag)
        for i in np.flatnonzero(alive):
            obs[i], ended = stepper.step(int(i), int(i), t, obs[i], action[i], bool(flags[i]))
            alive[i] = not ended
        t += 1


def _one_after_another(stepper: _Stepper, act, seed_of, episodes: int | None, total_steps: int | None) -> None:
    """Episodes of the one env in turn, until `episodes` of them or `total_steps` steps in all."""
    taken, e = 0, 0
    while (episodes is None or e < episodes) and (total_steps is None or taken < total_steps):
        stepper.rows.append([])
        obs = np.array(stepper.envs[0].reset(seed=seed_of(e))[0])
        t, ended = 0, False
        while not ended and (total_steps is None or taken < total_steps):
            action, flag = act(obs, t)
            obs, ended = stepper.step(0, e, t, obs, np.asarray(action), bool(flag) if flag is not None else False)
            t, taken = t + 1, taken + 1
        e += 1


def _gather(rows: list[list[tuple]], recorded: bool) -> GymSteps:
    """The per-episode step tuples of `run_episodes` as one `GymSteps`."""
    flat = [r for episode in rows for r in episode]
    lengths = np.asarray([len(episode) for episode in rows], np.int64)
    cols = list(zip(*flat)) if flat else [()] * 12

    def stacked(c) -> np.ndarray:
        return np.stack([np.asarray(x) for x in c]) if c else np.zeros((0,))

    flags = {k: np.asarray(c, bool) for k, c in zip(_FLAGS, cols[4:10])}
    return GymSteps(
        obs=stacked(cols[0]),
        action=stacked(cols[1]),
        reward=np.asarray(cols[2], np.float64),
        next_obs=stacked(cols[3]),
        **flags,
        episode=np.repeat(np.arange(len(rows)), lengths),
        t=np.asarray(cols[10], np.int64),
        lengths=lengths,
        records=list(cols[11]) if recorded else [],
    )


_FLAGS = ("terminated", "truncated", "unsafe", "intervened", "nonfinite", "flag")
