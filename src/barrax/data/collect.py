"""Transition collection from any gymnasium env with `info["unsafe"]` (black-box systems), as D4RL-style arrays, and
a user's policy on a black-box system collected into a Minari dataset (`collect_dataset`, `barrax data collect`)."""

from __future__ import annotations

import re
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from .._imports import import_callable
from ..envs import run_episodes


def collect_gym(env, policy: Callable, num_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`num_steps` transitions of `policy(key, obs, t)` on `env`, resetting at episode ends.

    Returns the D4RL keys `observations`, `actions`, `rewards`, `next_observations`, `terminals` (a violation or the
    env's own termination), `timeouts` (truncation) and DSRL's `costs` (1.0 on the transition that enters the unsafe
    set). Counts: `steps` = num_steps real steps; violations = `costs.sum()`.
    """
    if num_steps < 1:
        raise BarraxError(f"num_steps must be >= 1, got {num_steps}")
    key = jax.random.key(seed)

    def act(obs, t):
        nonlocal key
        key, k = jax.random.split(key)
        return policy(k, jnp.asarray(obs), t)

    steps = run_episodes(env, act, seed=seed, total_steps=num_steps, require_unsafe=True)
    return {
        "observations": steps.obs.astype(np.float32),
        "actions": steps.action,
        "rewards": steps.reward.astype(np.float32),
        "next_observations": steps.next_obs.astype(np.float32),
        "terminals": steps.terminated,
        "timeouts": steps.truncated,
        "costs": steps.unsafe.astype(np.float32),
    }


# --- a user's policy on a black-box system, as a Minari dataset (`barrax data collect`) ---------------------------

RANDOM = "random"
"""The policy name of uniformly random actions in the system's action box."""
ACTION_TOLERANCE = 1e-6
"""How far outside the action box a policy's action may be (float rounding) before it is an error."""


def load_policy(spec: str) -> Callable:
    """The policy `spec` names: an import path `module:fn` or `path/to/file.py:fn` of a callable obs -> action.

    Raises:
        BarraxError: `spec` is not `target:attr`, the module or file does not import, or the attribute is missing or
            not callable.
    """
    target, _, attr = spec.rpartition(":")
    if not target or not attr:
        raise BarraxError(f"policy {spec!r}: expected {RANDOM!r} or an import path module:fn or path/to/file.py:fn")
    return import_callable(spec, "policy")


def _checked(policy: Callable, spec: str, high: np.ndarray) -> Callable:
    """`policy(obs) -> action` as `run_episodes` calls it, raising on an action of the wrong shape, NaN or outside the
    box [-high, high] (naming the step and the observation)."""

    def act(obs, t):
        try:
            out = policy(obs)
        except Exception as e:
            raise BarraxError(f"policy {spec!r} raised {type(e).__name__} at step {t} (obs {obs.tolist()}): {e}") from e
        a = np.asarray(out)
        if a.shape != high.shape or a.dtype.kind not in "biuf":
            raise BarraxError(
                f"policy {spec!r} returned {out!r:.60} (shape {a.shape}, dtype {a.dtype}) at step {t} (obs "
                f"{obs.tolist()}); expected a float array of shape {high.shape}, the system's action"
            )
        if not np.isfinite(a).all():
            raise BarraxError(f"policy {spec!r} returned {a.tolist()} at step {t} (obs {obs.tolist()}); expected finite values")
        if np.any(np.abs(a) > high + ACTION_TOLERANCE):
            raise BarraxError(
                f"policy {spec!r} returned {a.tolist()} at step {t} (obs {obs.tolist()}); expected actions in "
                f"[-{high[0]:g}, {high[0]:g}]^{len(high)}, the system's action box"
            )
        return a.astype(np.float32)

    return act


def collect_episodes(system, policy: str | Callable, episodes: int, seed: int = 0) -> tuple[dict[str, np.ndarray], dict]:
    """`episodes` whole episodes of `policy` on the black-box `system` (a `GymSystem`), as D4RL arrays with `costs`.

    Args:
        system: the `GymSystem`; every episode is `system.make_gym()`'s, starting at `reset(seed=seed + e)`.
        policy: `"random"` (uniform actions in the system's box, drawn from `seed`), an import path
            (`module:fn`, `path/to/file.py:fn`) or a callable obs -> action.
        episodes: how many episodes (each until a violation or the horizon).
        seed: the episodes' reset seeds (and the random policy's).

    Returns:
        `(arrays, counts)`: the arrays of `collect_gym`, and `steps` (every real step), `violations` (transitions
        entering the unsafe set, at most one per episode), `episodes`, `return_mean`.

    Raises:
        BarraxError: a bad count, a policy that does not import, or an action of the wrong shape, NaN or outside the
            action box (naming the step and observation); nothing is kept.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise BarraxError(f"episodes must be an integer >= 1, got {episodes!r}")
    high = np.full(system.action_dim, system.action_high, np.float64)
    if policy == RANDOM:
        rng = np.random.default_rng(seed)
        fn: Callable = lambda obs: rng.uniform(-high, high)  # noqa: E731
    else:
        fn = load_policy(policy) if isinstance(policy, str) else policy
    name = policy if isinstance(policy, str) else getattr(policy, "__name__", type(policy).__name__)
    env = system.make_gym()
    try:
        steps = run_episodes(env, _checked(fn, name, high), episodes, seed=seed, require_unsafe=True)
    finally:
        env.close()
    arrays = {
        "observations": steps.obs.astype(np.float32),
        "actions": steps.action.astype(np.float32),
        "rewards": steps.reward.astype(np.float32),
        "next_observations": steps.next_obs.astype(np.float32),
        "terminals": steps.terminated,
        "timeouts": steps.truncated,
        "costs": steps.unsafe.astype(np.float32),
    }
    counts = {
        "steps": int(steps.lengths.sum()),
        "violations": int(steps.unsafe.sum()),
        "episodes": episodes,
        "return_mean": float(steps.returns.mean()),
    }
    return arrays, counts


def _slug(text: str) -> str:
    """`text` as a Minari id part: letters, digits, '-' and '_' only."""
    return re.sub(r"[^-\w]+", "-", text).strip("-") or "policy"


def default_dataset_id(system_id: str, policy: str, episodes: int, seed: int) -> str:
    """`barrax/<system>-<policy>-e<episodes>-s<seed>-v0`: the policy named by its function (or `random`)."""
    name = policy.rpartition(":")[2] if policy != RANDOM else RANDOM
    return f"barrax/{_slug(system_id)}-{_slug(name)}-e{episodes}-s{seed}-v0"


def collect_dataset(
    env_id: str,
    policy: str,
    episodes: int,
    *,
    seed: int = 0,
    name: str | None = None,
    root=None,
    overwrite: bool = False,
) -> tuple[str, dict]:
    """Collect `episodes` of `policy` on the black-box system `env_id` and save them as a Minari dataset.

    Args:
        env_id: any id `barrax.make` takes whose system is a `GymSystem` (shipped, registered or an import path).
        policy: `"random"` or an import path of a callable obs -> action (see `collect_episodes`).
        episodes: whole episodes to collect.
        seed: reset seeds (and the random policy's).
        name: the dataset id (default `default_dataset_id`).
        root: the dataset store (default `data.offline.data_dir()`).
        overwrite: replace an existing dataset of that id.

    Returns:
        `(dataset_id, metadata)`; the metadata (also stored with the dataset) holds the env id, the policy, every
        count of `collect_episodes` and the collection time.

    Raises:
        BarraxError: an unknown env or one that is not a black-box system, a bad policy or count, an existing dataset
            without `overwrite`, or a bad id; checked before anything is written, and a dataset is written whole or not
            at all (`data.offline.save`).
    """
    import time
    from pathlib import Path

    from ..envs import make_gym_system
    from . import offline

    system = make_gym_system(env_id)
    did = name or default_dataset_id(system.id, policy, episodes, seed)
    offline.check_id(did)
    store = Path(root).expanduser() if root is not None else offline.data_dir()
    if store.joinpath(*did.split("/")).exists() and not overwrite:
        raise BarraxError(f"dataset {did!r} already exists under {store}; pass --overwrite to replace it or --name another id")
    start = time.perf_counter()
    arrays, counts = collect_episodes(system, policy, episodes, seed)
    meta = {
        "kind": "collected",
        "env": env_id,
        "system": system.id,
        "gym_id": system.gym_id,
        "policy": policy,
        "seed": seed,
        **counts,
        "collect_wall_s": time.perf_counter() - start,
    }
    offline.save(did, arrays, env_id=system.gym_id, metadata=meta, root=store, overwrite=overwrite)
    return did, meta
