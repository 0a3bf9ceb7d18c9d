"""Safety-filtered episodes on a black-box system's gymnasium env, and validity on the filtered state distribution.

The SVF filter (paper Section V-A.1): the nominal policy draws a uniform action in [-1, 1]^n; if
Q(x, a_nominal) < R the filter takes the safe actor's action instead. Episodes run in lockstep (one batched,
jitted filter call per time step for all of them), each on its own copy of the real system, up to T = horizon.

Validity (Section V-A.3): on states x of the filtered rollouts, rho(h, x) holds if (i) x unsafe => h(x) < 0
and (ii) h(x) >= 0 => sup_u h(f(x, u)) >= (1 - alpha) h(x), with h(x) = Q(x, pi(x)) - R. The sup is over a
continuous action box, so it is bounded below by the best of a few candidate actions (the actor's, the nominal
one, and uniform draws), each simulated from the saved state of x: the reported validity is conservative (it can
only be too low). The saved state is a MuJoCo env's `qpos`/`qvel`, or, for any other env, a deep copy of the whole
gymnasium env (`copy.deepcopy`; classic-control envs copy in well under a millisecond).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

from .._errors import BarraxError
from ..envs import run_episodes

QFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Q(obs (B, d), actions (B, m)) -> (B,), batched."""
PiFn = Callable[[np.ndarray], np.ndarray]
"""The safe actor: obs (B, d) -> actions (B, m)."""


def _is_mujoco(env) -> bool:
    base = env.unwrapped
    return hasattr(base, "set_state") and hasattr(base, "do_simulation") and hasattr(base, "data")


def _snapshot(env):
    """A copy of `env` to step from later (`validity`); a clear error if it cannot be copied."""
    try:
        return copy.deepcopy(env)
    except Exception as e:
        raise BarraxError(
            f"validity saves each state as a deep copy of a non-MuJoCo env; {type(env.unwrapped).__name__} can't be "
            f"copied ({type(e).__name__}: {e}); pass validity_states=0 to skip validity"
        ) from e


def filtered_episodes(
    make_env: Callable,
    q: QFn,
    pi: PiFn,
    threshold: float,
    episodes: int,
    seed: int,
    *,
    nominal: str = "random",
    keep_states: int = 0,
) -> dict:
    """`episodes` safety-filtered episodes with a uniform-random nominal policy (or `nominal="none"`: the actor alone).

    Returns per-episode `lengths` and `returns` (task reward), `passthrough` (the fraction of all steps that took
    the nominal action), `violations` (falls; at most one per episode), `steps` (real steps), `horizon` (the envs'
    time limit), and, if `keep_states > 0`, up to that many visited states sampled uniformly over steps (`obs`, and
    MuJoCo `qpos`/`qvel`, or else `snapshots`: copies of the env in that state).
    """
    if nominal not in ("random", "none"):
        raise BarraxError(f"nominal must be 'random' or 'none', got {nominal!r}")
    envs = [make_env() for _ in range(episodes)]
    rng = np.random.default_rng(seed)
    high = envs[0].action_space.high

    def policy(obs, _):
        # the whole batch every step (finished episodes' rows are ignored): one shape, one compilation
        obs = obs.astype(np.float32)
        safe = np.asarray(pi(obs))
        if nominal == "none":
            return safe
        a_nom = rng.uniform(-high, high, (episodes, len(high))).astype(np.float32)
        keep = np.asarray(q(obs, a_nom)) >= threshold
        return np.where(keep[:, None], a_nom, safe), keep

    def mujoco_state(env):
        return env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()

    mujoco = _is_mujoco(envs[0])
    reservoir = _Reservoir(keep_states, seed) if keep_states and not mujoco else None
    run = run_episodes(envs, policy, seed=seed, record=(mujoco_state if mujoco else reservoir) if keep_states else None)
    lengths = run.lengths
    returns = run.returns
    violations = run.per_episode(run.unsafe) > 0
    passed = int(run.flag.sum())
    # the visited states in the order they were visited (step by step, then env by env)
    order = np.lexsort((run.episode, run.t)) if keep_states and mujoco else []
    states = [(run.obs[i].astype(np.float32), *run.records[i]) for i in order]
    steps = int(lengths.sum())
    horizon = envs[0].spec.max_episode_steps if envs[0].spec else None
    out = {
        "lengths": lengths.tolist(),
        "returns": returns.tolist(),
        "length_mean": float(lengths.mean()),
        "length_std": float(lengths.std()),
        "return_mean": float(returns.mean()),
        "full_length_fraction": float(np.mean(lengths >= horizon)) if horizon else float("nan"),
        "horizon": horizon,
        "passthrough": passed / max(steps, 1) if nominal == "random" else float("nan"),
        "violations": int(violations.sum()),
        "steps": steps,
    }
    if keep_states and states:
        pick = np.sort(rng.choice(len(states), min(keep_states, len(states)), replace=False))
        out["_states"] = {
            "obs": np.stack([states[i][0] for i in pick]),
            "qpos": np.stack([states[i][1] for i in pick]),
            "qvel": np.stack([states[i][2] for i in pick]),
        }
    elif reservoir is not None and reservoir.kept:
        rows = {visit: i for i, visit in enumerate(run.records) if visit in reservoir.kept}  # visit order = step order
        out["_states"] = {
            "obs": np.stack([run.obs[rows[v]].astype(np.float32) for v in sorted(rows)]),
            "snapshots": [reservoir.kept[v] for v in sorted(rows)],
        }
    return out


class _Reservoir:
    """A uniform sample of at most `size` of the visited states of a non-MuJoCo env, as env copies (reservoir
    sampling, Vitter's Algorithm R): called on each env before its step, it returns the visit's index and keeps a copy
    of the env only when the visit enters the sample, so at most `size` copies are held, not one per step."""

    def __init__(self, size: int, seed: int):
        self.size, self.seen, self.kept = size, 0, {}
        self.rng = np.random.default_rng([seed, 1])  # its own stream: the nominal actions do not depend on it
        self._slots: list[int] = []

    def __call__(self, env) -> int:
        visit, self.seen = self.seen, self.seen + 1
        if len(self._slots) < self.size:
            self._slots.append(visit)
            self.kept[visit] = _snapshot(env)
        else:
            j = int(self.rng.integers(0, visit + 1))
            if j < self.size:
                del self.kept[self._slots[j]]
                self._slots[j] = visit
                self.kept[visit] = _snapshot(env)
        return visit


def validity(
    make_env: Callable,
    q: QFn,
    pi: PiFn,
    threshold: float,
    is_unsafe: Callable,
    states: dict,
    alpha: float,
    candidates: int = 8,
    seed: int = 0,
) -> dict:
    """The fraction of `states` (from `filtered_episodes(keep_states=...)`) where the CBF conditions hold.

    h(x) = Q(x, pi(x)) - R; sup_u h(f(x, u)) is bounded below by the best of pi(x) and `candidates` uniform
    actions, each simulated one step from x's saved state (MuJoCo `qpos`/`qvel`, or a `snapshots` copy of the env).
    Also returns `certified` (the share with h >= 0), and the counts `valid` and `certified_count` of the `states`.
    """
    if not 0 < alpha <= 1:
        raise BarraxError(f"alpha must be in (0, 1], got {alpha}")
    env = make_env()
    env.reset(seed=seed)
    obs = states["obs"]
    n = len(obs)
    rng = np.random.default_rng(seed)
    high = env.action_space.high
    h = np.asarray(q(obs, np.asarray(pi(obs)))) - threshold
    acts = [np.asarray(pi(obs))] + [rng.uniform(-high, high, (n, len(high))).astype(np.float32) for _ in range(candidates)]
    nxt = np.zeros((len(acts), n, obs.shape[1]), np.float32)
    for k, a in enumerate(acts):
        for i in range(n):
            nxt[k, i] = _step_from(env, states, i, a[i])
    env.close()
    flat = nxt.reshape(-1, obs.shape[1])
    h_next = np.asarray(q(flat, np.asarray(pi(flat)))).reshape(len(acts), n) - threshold
    best = h_next.max(axis=0)
    unsafe = np.asarray(is_unsafe(obs))
    outside = h < 0
    ok = (~unsafe | outside) & (outside | (best >= (1 - alpha) * h))
    return {
        "validity": float(ok.mean()),
        "certified": float((~outside).mean()),
        "states": int(n),
        "candidates": candidates + 1,
        "valid": int(ok.sum()),
        "certified_count": int((~outside).sum()),
    }


def _step_from(env, states: dict, i: int, action: np.ndarray) -> np.ndarray:
    """The observation one step of `action` after saved state `i`: set on `env`'s MuJoCo model, or stepped on a fresh
    copy of the state's env snapshot."""
    if "qpos" in states:
        base = env.unwrapped
        if not _is_mujoco(env):
            raise BarraxError(f"states saved as qpos/qvel need a MuJoCo gymnasium env; got {type(base).__name__}")
        base.set_state(states["qpos"][i], states["qvel"][i])
        base.do_simulation(action, base.frame_skip)
        return base._get_obs()
    if "snapshots" not in states:
        raise BarraxError(f"validity needs saved states (qpos/qvel or snapshots); got keys {', '.join(states)}")
    return np.asarray(copy.deepcopy(states["snapshots"][i]).step(action)[0], np.float32)
