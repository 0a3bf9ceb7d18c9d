"""Sampled certificate checks: coverage and validity(alpha) (SVF paper, Section V-A.3).

These are Monte-Carlo estimates of one-step conditions on sampled states, not proofs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from .._errors import BarraxError
from ..envs import SafeEnv, SafetySpec


def coverage(certificate: Callable, spec: SafetySpec, key: PRNGKeyArray, num: int = 10_000) -> Float[Array, ""]:
    """Fraction of states uniform in the state box with h >= 0."""
    s = spec.sample_box(key, num)
    return jnp.mean(jax.vmap(certificate)(s) >= 0)


def valid_states(certificate: Callable, env: SafeEnv, states: Float[Array, "n d"], alpha: float) -> Bool[Array, " n"]:
    """Per state, whether the CBF conditions hold there under the true dynamics (`rho(h, x)` of the paper).

    rho = (x safe or h(x) < 0) and (h(x) < 0 or max_a h(f(x, a)) >= (1 - alpha) h(x)); the max is over all discrete
    actions, or over a grid of actions for a box.
    """
    actions = env.action_space.candidates()
    h = jax.vmap(certificate)(states)
    unsafe = jax.vmap(env.spec.is_unsafe)(states)
    nxt = jax.vmap(lambda s: jax.vmap(lambda a: env.dynamics(s, a))(actions))(states)
    h_next = jnp.max(jax.vmap(jax.vmap(certificate))(nxt), axis=1)
    outside = h < 0
    return (~unsafe | outside) & (outside | (h_next >= (1 - alpha) * h))


def validity(
    certificate: Callable, env: SafeEnv, states: Float[Array, "n d"], alpha: float, mask: Bool[Array, " n"] | None = None
) -> Float[Array, ""]:
    """Fraction of `states` (those where `mask` holds) that satisfy the CBF conditions, see `valid_states`."""
    ok = valid_states(certificate, env, states, alpha)
    if mask is None:
        return jnp.mean(ok)
    return jnp.sum(ok & mask) / jnp.maximum(jnp.sum(mask), 1)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a proportion k / n (95 % for z = 1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _proportion(k, n) -> dict:
    lo, hi = wilson(int(k), int(n))
    return {"count": int(k), "of": int(n), "fraction": int(k) / max(int(n), 1), "ci95": [lo, hi]}


def sampled_checks(run, key: PRNGKeyArray, alpha: float = 0.9, samples: int = 100_000, episodes: int = 100) -> dict:
    """Coverage and validity(alpha) of a run's certificate on uniform box states and on the state distribution of
    its filter with a uniformly random nominal policy, with counts and Wilson 95 % intervals.

    `run` is anything `barrax.load` returns for a system with JAX dynamics (it needs `.env_id`, `.certificate`,
    `.safety_filter`). Validity here is the paper's rho: some action keeps h(s') >= (1 - alpha) h(s).

    A run on a black-box system (an svf-offline run on a `GymSystem`) has no state box to sample and no dynamics to
    evaluate off its episodes: `box` is None, and coverage and validity are measured on up to `samples` states that
    its filtered episodes on the gymnasium env visit (`svf.offline.filtered_checks`, capped at the run's
    `validity_states`: each state costs a simulator copy per candidate action).
    """
    from ..envs import GymSystem, make, make_jax
    from ..evaluate import rollout
    from ..policies import Uniform

    if isinstance(make(run.env_id), GymSystem):
        return _black_box_checks(run, key, alpha, samples, episodes)
    env = make_jax(run.env_id)
    k_box, k_roll = jax.random.split(key)
    cert = lambda s: run.certificate(s[None])[0]
    box = env.spec.sample_box(k_box, samples)
    h_box = run.certificate(box)
    ok_box = valid_states(cert, env, box, alpha)
    eps = rollout(env, Uniform(env.action_space), k_roll, episodes, safety_filter=run.safety_filter, record_states=True)
    assert eps.states is not None and eps.alive is not None  # record_states=True fills them
    visited = eps.states[eps.alive]
    ok_visit = valid_states(cert, env, visited, alpha)
    h_visit = run.certificate(visited)
    cert_box = h_box >= 0
    return {
        "alpha": alpha,
        "box": {
            "coverage": _proportion(jnp.sum(cert_box), samples),
            "validity": _proportion(jnp.sum(ok_box), samples),
            "validity_on_certified": _proportion(jnp.sum(ok_box & cert_box), jnp.sum(cert_box)),
        },
        "filtered": {
            "episodes": episodes,
            "violations": int(jnp.sum(eps.violations)),
            "coverage": _proportion(jnp.sum(h_visit >= 0), visited.shape[0]),
            "validity": _proportion(jnp.sum(ok_visit), visited.shape[0]),
        },
    }


def _black_box_checks(run, key: PRNGKeyArray, alpha: float, samples: int, episodes: int) -> dict:
    """`sampled_checks` of a run on a black-box system: its filtered episodes and their states only."""
    from ..svf.offline import filtered_checks

    if not hasattr(run, "critic"):
        raise BarraxError(f"sampled checks on a black-box system need an svf-offline run; {run.run_dir} is a {run.method} run")
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    c = filtered_checks(run, seed, alpha, episodes, min(samples, run.config.validity_states))
    return {
        "alpha": alpha,
        "box": None,
        "filtered": {
            "episodes": episodes,
            "violations": c["violations"],
            "coverage": _proportion(c["certified"], c["states"]),
            "validity": _proportion(c["valid"], c["states"]),
        },
    }
