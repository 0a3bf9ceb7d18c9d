"""Transition collection from any gymnasium env with `info["unsafe"]` (black-box systems), as D4RL-style arrays."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError


def collect_gym(env, policy: Callable, num_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`num_steps` transitions of `policy(key, obs, t)` on `env`, resetting at episode ends.

    Returns the D4RL keys `observations`, `actions`, `rewards`, `next_observations`, `terminals` (a violation or the
    env's own termination), `timeouts` (truncation) and DSRL's `costs` (1.0 on the transition that enters the unsafe
    set). Counts: `steps` = num_steps real steps; violations = `costs.sum()`.
    """
    if num_steps < 1:
        raise BarraxError(f"num_steps must be >= 1, got {num_steps}")
    rows = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "costs")}
    key = jax.random.key(seed)
    obs, _ = env.reset(seed=seed)
    t, episode = 0, 0
    for _ in range(num_steps):
        key, k = jax.random.split(key)
        action = np.asarray(policy(k, jnp.asarray(obs), t))
        nxt, reward, terminated, truncated, info = env.step(action)
        if "unsafe" not in info:
            raise BarraxError("the env's info has no 'unsafe': wrap it in barrax.envs.SafetyWrapper(env, is_unsafe)")
        for name, value in zip(rows, (obs, action, reward, nxt, terminated, truncated, float(info["unsafe"]))):
            rows[name].append(value)
        obs, t = nxt, t + 1
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
            t = 0
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["observations"] = out["observations"].astype(np.float32)
    out["next_observations"] = out["next_observations"].astype(np.float32)
    out["rewards"] = out["rewards"].astype(np.float32)
    out["costs"] = out["costs"].astype(np.float32)
    out["terminals"] = out["terminals"].astype(bool)
    out["timeouts"] = out["timeouts"].astype(bool)
    return out
