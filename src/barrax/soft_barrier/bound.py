"""Safety-probability bounds of a soft barrier: Theorem 1's eta* and Remark 2's practical lower bound
(Wang et al., ICML'23, Section 3.5), and the Minkowski-enlarged unsafe set S_u + Delta that Remark 2 retrains on.

Theorem 1: a barrier with B >= 0, B >= 1 on S_u, B <= eta* on S_0 and E[B(s(t+1)) | s(t)] <= B(s(t)) on S \\ S_u
gives P(s(t) not in S_u for all t in [0, T] | s(0) in S_0) >= 1 - eta* for the process it was built on (the model,
or the system when the step function is the system's). `eta_star` evaluates the generalisation a sigmoid barrier
needs, computed from samples (sampled estimates, not certified extrema: see its docstring).

Remark 2 (practical bound): sample the model and the system under the final policy, Delta = max_{t, i} |s^i(t) -
s_hat^i(t)|, enlarge S_u by Delta (Minkowski sum), retrain another barrier against S_u + Delta and report
1 - max B over the model trajectories. `practical_bound` does that; the readings it had to choose are listed there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..envs import SafetySpec
from ..envs import sde2d as _sde2d
from .barrier import (
    BarrierConfig,
    SoftBarrier,
    _check_batches,
    _check_step_shapes,
    _next_state_values,
    _rollouts,
    fit_barrier,
    init,
)

# Unsafe sets with a closed-form distance, by the SafetySpec predicate that defines them: (low, high) of a box.
_KNOWN_BOXES: dict[Callable, tuple[tuple[float, ...], tuple[float, ...]]] = {
    _sde2d._is_unsafe: (_sde2d.UNSAFE_LOW, _sde2d.UNSAFE_HIGH),
}


# --- Theorem 1 -------------------------------------------------------------------------------------------------


class EtaStar(NamedTuple):
    """Theorem 1's bound on the probability of reaching S_u within T steps from S_0, and its sampled parts."""

    eta: jax.Array
    """min(1, (b_init_max + horizon * max(slack, 0)) / b_unsafe_min): the unsafe-probability bound."""
    b_init_max: jax.Array
    """max of B over the S_0 samples (eta* of Eq. 1)."""
    b_unsafe_min: jax.Array
    """min of B over the S_u samples (the level c of Lemma 1; Eq. 1 asks for >= 1)."""
    slack: jax.Array
    """max over the S \\ S_u samples of (1/M sum_j B(s'_j) - B(s)) (Eq. 1 asks for <= 0)."""
    horizon: int
    """T, the number of steps the bound covers."""


def eta_bound(b_init_max: Any, b_unsafe_min: Any, slack: Any, horizon: int) -> jax.Array:
    """eta = min(1, (eta* + T max(eps, 0)) / c) with eta* = max_{S_0} B, c = min_{S_u} B, eps the supermartingale slack.

    With the paper's constraints (c >= 1, eps <= 0) this is Theorem 1's eta*. A sigmoid barrier has c < 1, and
    Lemma 1 (Prajna et al.) is used with that c: P(sup_t B(s(t)) >= c) <= B(s(0)) / c. A positive slack eps
    (E[B(s')] <= B(s) + eps on S \\ S_u) is Kushner's c-martingale: the stopped process has
    E[B(s(T ^ tau))] <= B(s(0)) + T eps, hence P(reach S_u within T) <= (B(s(0)) + T eps) / c.
    Increasing in b_init_max, slack and horizon; decreasing in b_unsafe_min.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 0:
        raise BarraxError(f"horizon must be an integer >= 0 (steps), got {horizon!r}")
    b0, bu, eps = (jnp.asarray(x, jnp.float32) for x in (b_init_max, b_unsafe_min, slack))
    raw = (b0 + horizon * jnp.maximum(eps, 0.0)) / bu
    return jnp.where(bu > 0, jnp.clip(raw, 0.0, 1.0), 1.0)


def eta_star(
    B: Callable,
    model_or_step: Any,
    policy: Callable,
    s_init: jax.Array,
    s_unsafe: jax.Array,
    s_decrease: jax.Array,
    key: jax.Array,
    *,
    horizon: int,
    n_next: int = 64,
) -> EtaStar:
    """Theorem 1 from samples: P(s(t) in S_u for some t in [0, T] | s(0) in S_0) <= eta (see `eta_bound`).

        eta* ~ max_i B(s_init_i),  c ~ min_i B(s_unsafe_i),  eps ~ max_i (1/M sum_j B(s'_ij) - B(s_decrease_i)),

    s'_ij, j = 1..M = `n_next`, draws of the next state under the policy through `model_or_step` (the model: a
    bound for the model, Theorem 1; the true system: a bound for the system). These are **sampled estimates**,
    not certified extrema: the max over S_0, the min over S_u and the max over S \\ S_u are taken over the given
    finite samples only, and each conditional expectation is a Monte Carlo mean of M draws (its noise makes the
    max over states biased upwards, which errs on the safe side, but no sample proves the supremum). `s_decrease`
    should cover the states the process can visit outside S_u before T (e.g. model-rollout states not in S_u).
    """
    if isinstance(n_next, bool) or not isinstance(n_next, int) or n_next < 1:
        raise BarraxError(f"n_next must be an integer >= 1, got {n_next!r}")
    s_init, s_unsafe, s_decrease = _check_batches(s_init, s_unsafe, s_decrease)
    _check_step_shapes(model_or_step, policy, s_decrease[0])
    b0, bu, eps = _eta_parts(B, model_or_step, policy, s_init, s_unsafe, s_decrease, key, n_next)
    return EtaStar(eta_bound(b0, bu, eps, horizon), b0, bu, eps, horizon)


@eqx.filter_jit
def _eta_parts(B, model_or_step, policy, s_init, s_unsafe, s_decrease, key, n_next):
    increase = jnp.mean(_next_state_values(B, model_or_step, policy, s_decrease, key, n_next), axis=1)
    increase = increase - jax.vmap(B)(s_decrease)
    return jnp.max(jax.vmap(B)(s_init)), jnp.min(jax.vmap(B)(s_unsafe)), jnp.max(increase)


# --- the enlarged unsafe set S_u + Delta -----------------------------------------------------------------------


def _rounding(delta: jax.Array) -> jax.Array:
    """A float32 rounding allowance added to delta (conservative: it can only enlarge the set)."""
    return 1e-6 * (1.0 + delta)


class BoxEnlargement(eqx.Module):
    """S_u + Delta for a closed box S_u = [low, high]: dist(s, S_u) = |max(low - s, 0, s - high)|_2 <= delta."""

    low: jax.Array
    high: jax.Array
    delta: jax.Array

    def distance(self, s: jax.Array) -> jax.Array:
        """The exact Euclidean distance from `s` to the box (0 on it)."""
        gap = jnp.maximum(jnp.maximum(self.low - s, s - self.high), 0.0)
        return jnp.sqrt(jnp.sum(gap**2, axis=-1))

    def __call__(self, s: jax.Array) -> jax.Array:
        return self.distance(jnp.asarray(s, jnp.float32)) <= self.delta + _rounding(self.delta)


class DistanceEnlargement(eqx.Module):
    """S_u + Delta from a user-given distance (or lower bound on the distance) to S_u: `distance_fn(s) <= delta`."""

    distance_fn: Callable = eqx.field(static=True)
    delta: jax.Array

    def distance(self, s: jax.Array) -> jax.Array:
        return self.distance_fn(s)

    def __call__(self, s: jax.Array) -> jax.Array:
        return self.distance_fn(jnp.asarray(s, jnp.float32)) <= self.delta + _rounding(self.delta)


class GridEnlargement(eqx.Module):
    """A sampled over-approximation of S_u + Delta: min_p |s - p|_2 - diag <= delta, p the unsafe nodes of a grid
    on the state box, diag the diagonal of one grid cell.

    Contains every s within delta of a point u of S_u whose grid cell has an unsafe vertex v:
    |s - v| <= |s - u| + |u - v| <= delta + diag. That holds for all of S_u inside the state box unless S_u has
    parts thinner than a cell that fall between the nodes (no sampling of a black-box predicate can see those), and
    it says nothing of S_u outside the box. It may also contain points up to delta + diag from S_u.
    """

    points: jax.Array
    diag: jax.Array
    delta: jax.Array

    def distance(self, s: jax.Array) -> jax.Array:
        """A lower bound on the distance from `s` to S_u (under the class's assumption): min_p |s - p| - diag."""
        return jnp.sqrt(jnp.min(jnp.sum((self.points - s) ** 2, axis=-1))) - self.diag

    def __call__(self, s: jax.Array) -> jax.Array:
        return self.distance(jnp.asarray(s, jnp.float32)) <= self.delta + _rounding(self.delta)


def enlarged_unsafe(
    spec: SafetySpec,
    delta: float | jax.Array,
    *,
    box: tuple[Sequence[float], Sequence[float]] | None = None,
    distance: Callable[[jax.Array], jax.Array] | None = None,
    resolution: float | Sequence[float] | None = None,
    max_nodes: int = 2**20,
) -> BoxEnlargement | DistanceEnlargement | GridEnlargement:
    """The predicate "dist(s, S_u) <= delta" (Euclidean), the Minkowski sum S_u + B(0, delta) of Remark 2.

    Closed form when the unsafe set is a known box (`box=(low, high)`, or the spec is `sde2d`'s) or a distance
    function is given (`distance(s)`: the distance to S_u, or a lower bound of it, which only enlarges the set).
    Otherwise a sampled conservative version (`GridEnlargement`): `spec.is_unsafe` on a grid over the state box
    with spacing <= `resolution` per coordinate (default 1/100 of the box width), inflated by a cell diagonal; see
    that class for what it guarantees. The grid has at most `max_nodes` nodes (else `BarraxError`: pass `box`,
    `distance` or a coarser resolution). The result is an Equinox module whose `delta` is an array, so a new delta
    does not retrace `fit_barrier`. Containment is up to a float32 rounding allowance of 1e-6 (1 + delta), added.
    """
    try:
        if isinstance(delta, (bool, str)):
            raise TypeError
        d = float(delta)
    except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
        raise BarraxError(f"delta must be a concrete number >= 0, got {delta!r}") from None
    if not (d >= 0 and math.isfinite(d)):
        raise BarraxError(f"delta must be a finite number >= 0, got {d}")
    delta = jnp.asarray(d, jnp.float32)
    if distance is not None and box is not None:
        raise BarraxError("give at most one of box= and distance=")
    if distance is not None:
        return DistanceEnlargement(distance, delta)
    if box is None:
        box = _KNOWN_BOXES.get(spec.is_unsafe)
    if box is not None:
        low, high = (jnp.asarray(x, jnp.float32) for x in box)
        if low.shape != (spec.dim,) or high.shape != (spec.dim,) or not bool(jnp.all(high >= low)):
            raise BarraxError(f"box must be (low, high) with {spec.dim} coordinates each and high >= low, got {box!r}")
        return BoxEnlargement(low, high, delta)
    return _grid_enlargement(spec, delta, resolution, max_nodes)


def _grid_enlargement(spec, delta, resolution, max_nodes) -> GridEnlargement:
    low, high = np.asarray(spec.box_low, np.float64), np.asarray(spec.box_high, np.float64)
    res = (high - low) / 100 if resolution is None else np.broadcast_to(np.asarray(resolution, np.float64), low.shape)
    if not np.all(res > 0) or not np.all(np.isfinite(res)):
        raise BarraxError(f"resolution must be > 0 in every coordinate, got {resolution!r}")
    counts = np.ceil((high - low) / res).astype(np.int64) + 1
    total = int(np.prod(counts))
    if total > max_nodes:
        raise BarraxError(
            f"a grid of spacing {res.tolist()} on the state box has {total} nodes > max_nodes={max_nodes}; pass box= "
            "or distance= (closed forms), a coarser resolution, or a larger max_nodes"
        )
    h = (high - low) / (counts - 1)
    is_unsafe = jax.jit(jax.vmap(spec.is_unsafe))
    found = []
    chunk = 1 << 16
    for start in range(0, total, chunk):
        idx = np.unravel_index(np.arange(start, min(start + chunk, total)), tuple(counts))
        nodes = (low + h * np.stack(idx, axis=-1)).astype(np.float32)
        found.append(nodes[np.asarray(is_unsafe(jnp.asarray(nodes)))])
    points = np.concatenate(found)
    if points.shape[0] == 0:
        raise BarraxError(
            f"no node of the {total}-node grid on the state box is unsafe; pass box= or distance=, or a finer resolution"
        )
    return GridEnlargement(jnp.asarray(points), jnp.asarray(np.sqrt(np.sum(h**2)), jnp.float32), delta)


# --- Remark 2 --------------------------------------------------------------------------------------------------


class PracticalBound(NamedTuple):
    """Remark 2's practical safety-probability lower bound and what it was built from."""

    bound: float
    """1 - max B over all states of the model trajectories (the reported lower bound of the safe probability)."""
    delta: float
    """max over pairs i and steps t of |s^i(t) - s_hat^i(t)|_2, system against model."""
    b_max: float
    """max B over the model trajectories (so bound = 1 - b_max)."""
    barrier: SoftBarrier
    """The barrier retrained against S_u + delta."""
    unsafe: Callable
    """The enlarged unsafe set S_u + delta (a predicate)."""
    metrics: dict
    """The retraining's `fit_barrier` metrics."""


def paired_deviation(
    model: Any, system: Any, policy: Callable, s0: jax.Array, key: jax.Array, horizon: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(Delta, model trajectories, system trajectories): pairs from the same initial states `s0` (n, d) with
    independent noise, Delta = max_{i, t} |s^i(t) - s_hat^i(t)|_2 over t in [0, horizon]. Trajectories are (n, T + 1, d).
    """
    s0 = jnp.asarray(s0, jnp.float32)
    if s0.ndim != 2 or s0.shape[0] < 1:
        raise BarraxError(f"s0 has shape {s0.shape}; expected (n, d) with n >= 1")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise BarraxError(f"horizon must be an integer >= 1, got {horizon!r}")
    _check_step_shapes(model, policy, s0[0])
    _check_step_shapes(system, policy, s0[0])
    return _paired(model, system, policy, s0, key, horizon)


@eqx.filter_jit
def _paired(model, system, policy, s0, key, horizon):
    k_model, k_system = jax.random.split(key)
    model_traj = _rollouts(model, policy, s0, k_model, horizon)
    system_traj = _rollouts(system, policy, s0, k_system, horizon)
    delta = jnp.max(jnp.sqrt(jnp.sum((model_traj - system_traj) ** 2, axis=-1)))
    return delta, model_traj, system_traj


def practical_bound(
    model: Any,
    system: Any,
    policy: Callable,
    spec: SafetySpec,
    key: jax.Array,
    cfg: BarrierConfig,
    *,
    n_trajectories: int = 500,
    horizon: int | None = None,
    barrier: SoftBarrier | None = None,
    box: tuple[Sequence[float], Sequence[float]] | None = None,
    distance: Callable[[jax.Array], jax.Array] | None = None,
    resolution: float | Sequence[float] | None = None,
) -> PracticalBound:
    """Remark 2: bound = 1 - max_{i, t} B(s_hat^i(t)) for a barrier retrained against S_u + Delta.

    1. `n_trajectories` initial states from `spec.sample_initial`; from each, one trajectory of `horizon` steps
       (default `spec.horizon`, the T of Theorem 1) through the model and one through the system, same policy.
    2. Delta = max_{t in [0, T], i} |s^i(t) - s_hat^i(t)|_2.
    3. S_u' = S_u + Delta (`enlarged_unsafe`, with `box` / `distance` / `resolution` passed on).
    4. Another barrier (fresh from `init`, or `barrier` to warm-start) fitted by `fit_barrier` on the model
       against S_u' (its supermartingale states are model rollouts outside S_u', its unsafe states are uniform
       state-box draws in S_u': the part of S_u' outside the state box is not trained on).
    5. bound = 1 - max B over every state of the model trajectories of step 1.

    Readings chosen where Remark 2 is silent, each the conservative one (a larger Delta or a larger max B):
    - Pairs share the initial state but not the noise. The environment is unknown, so its noise cannot be
      replayed in the model (nor has it the model's parametrisation); with independent noise Delta also contains
      the two processes' own spread, so it stays > 0 even for a perfect model.
    - |.| is the Euclidean norm of the whole state difference (raw state units), and S_u + Delta uses the
      Euclidean ball; the max runs over all i and all t in [0, T], trajectories not stopped at S_u.
    - "another" barrier: a fresh initialisation unless `barrier` is given.
    - The max of B runs over all states of all model trajectories, t = 0 included: so bound <= 1 - max_{sampled
      S_0} B, the zero-slack, c = 1 value of Theorem 1 on the same initial states.
    Remark 2 is a heuristic, not a theorem: the bound holds for the system only insofar as the retrained barrier
    is a supermartingale and Delta covers the model error (both are checked on samples only).
    """
    if isinstance(n_trajectories, bool) or not isinstance(n_trajectories, int) or n_trajectories < 1:
        raise BarraxError(f"n_trajectories must be an integer >= 1, got {n_trajectories!r}")
    horizon = spec.horizon if horizon is None else horizon
    cfg.validate()
    k_init, k_pair, k_barrier, k_fit = jax.random.split(key, 4)
    s0 = jax.vmap(spec.sample_initial)(jax.random.split(k_init, n_trajectories))
    delta, model_traj, _ = paired_deviation(model, system, policy, s0, k_pair, horizon)
    unsafe = enlarged_unsafe(spec, delta, box=box, distance=distance, resolution=resolution)
    if barrier is None:
        barrier = init(k_barrier, spec, cfg)
    barrier, metrics = fit_barrier(barrier, model, policy, spec, k_fit, cfg, unsafe=unsafe)
    b_max = float(_max_on(barrier, model_traj))
    return PracticalBound(1.0 - b_max, float(delta), b_max, barrier, unsafe, metrics)


@eqx.filter_jit
def _max_on(B, trajectories):
    return jnp.max(jax.vmap(jax.vmap(B))(trajectories))
