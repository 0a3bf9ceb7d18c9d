"""Safety-probability bounds of a soft barrier: Theorem 1's eta* and Remark 2's practical lower bound
(Wang et al., ICML'23, Section 3.5), and the Minkowski-enlarged unsafe set S_u + Delta that Remark 2 retrains on.

Theorem 1: a barrier with B >= 0, B >= 1 on S_u, B <= eta* on S_0 and E[B(s(t+1)) | s(t)] <= B(s(t)) on S \\ S_u
gives P(s(t) not in S_u for all t in [0, T] | s(0) in S_0) >= 1 - eta* for the process it was built on (the model,
or the system when the step function is the system's). `eta_star` evaluates the generalisation a sigmoid barrier
needs, computed from samples (sampled estimates, not certified extrema: see its docstring).

Remark 2 (practical bound): sample the model and the system under the final policy, Delta = max_{t, i} |s^i(t) -
s_hat^i(t)|, enlarge S_u by Delta (Minkowski sum), retrain another barrier against S_u + Delta and report
1 - max B over the model trajectories. `practical_bound` does that, with model and system paired by common random
numbers (`paired_deviation`); the readings it had to choose are listed there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol, TypeGuard

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..envs import EnvState, SafeEnv, SafetySpec
from ..models.neural_sde import GaussianTransition, NeuralSDE
from .barrier import (
    BarrierConfig,
    SoftBarrier,
    _check_batches,
    _check_step_shapes,
    _next_state_values,
    fit_barrier,
    init,
)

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
    if distance is None and box is None:
        distance = spec.unsafe_distance
    if distance is not None:
        return DistanceEnlargement(distance, delta)
    if box is None:
        box = spec.unsafe_box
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
    """1 - min(1, (b_max + slack_total) / b_unsafe_min): the reported lower bound of the safe probability (see
    `practical_bound`)."""
    delta: float
    """max over pairs i and steps t of |s^i(t) - s_hat^i(t)|_2, system against model, same Brownian increments, over
    the coordinates S_u depends on (`coords`); the enlargement radius."""
    delta_state: float
    """The same max over the whole state (equal to `delta` when S_u depends on every coordinate)."""
    b_max: float
    """max B over the model trajectories."""
    b_unsafe_min: float
    """c: min B over sampled states of S_u + delta (Lemma 1's level; the paper assumes B >= 1 there): the model
    trajectories' states with their unsafe coordinates (`coords`) replaced by uniform draws in S_u + delta, or
    uniform state-box draws in S_u + delta when the coordinates are not known."""
    b_unsafe_min_box: float
    """min B over the uniform state-box draws in S_u + delta (a diagnostic when `coords` is known)."""
    slack: float
    """max over the model-trajectory states outside S_u + delta of (1/M sum_j B(s'_j) - B(s)): the sampled
    supermartingale violation (Eq. 1 asks for <= 0), the largest of the per-step slacks eps_t."""
    slack_total: float
    """sum over t < T of max(eps_t, 0), eps_t that max over the trajectories' states at step t: what is added to
    b_max (<= T max(slack, 0), the time-constant reading)."""
    barrier: SoftBarrier
    """The barrier retrained against S_u + delta."""
    unsafe: Callable
    """The enlarged unsafe set S_u + delta (a predicate)."""
    metrics: dict
    """The retraining's `fit_barrier` metrics."""


class _NoiseReplay(Protocol):
    """What the common-random-number coupling needs of a system: barrax's SDE systems (`EulerMaruyamaStep`)."""

    @property
    def noise_dim(self) -> int: ...

    def step_with_noise(
        self, state: EnvState, action: jax.Array, xi: jax.Array
    ) -> tuple[EnvState, jax.Array, jax.Array, dict]: ...


def _replays_noise(env: object) -> TypeGuard[_NoiseReplay]:
    return hasattr(env, "step_with_noise")


def paired_deviation(
    model: Any,
    system: Any,
    policy: Callable,
    s0: jax.Array,
    key: jax.Array,
    horizon: int,
    coords: Sequence[int] | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(Delta, model trajectories, system trajectories) from the same initial states `s0` (n, d), each pair driven
    by the **same Brownian increments** (common random numbers); trajectories are (n, T + 1, d) and
    Delta = max_{i, t} |s^i(t) - s_hat^i(t)|_2 over t in [0, horizon] (over the state coordinates `coords` only, if
    given; default all).

    Coupling: at every step one standard-normal xi (the system's m-dim increment, `system.step_with_noise`) drives
    the system; a `NeuralSDE` model gets, per state coordinate k, z_k = (G xi)_k / |G_k,:| (G = the system's
    `diffusion`, row k; the standardised system noise on coordinate k, so z_k = xi_j when coordinate k carries noise
    j alone, as on every barrax system) and an independent N(0, 1) on coordinates without system noise, then steps
    by `step_with_noise` (its fitted Gaussian transition; a `GaussianTransition` likewise). A `SafeEnv` model
    with the same noise dimension gets xi.
    Delta is then the pathwise model error under a synchronous coupling: 0 for a perfect model at any noise level,
    growing with drift and diffusion errors, instead of mostly the two processes' own spread (with independent
    noise Delta > 0 even for a perfect model: 0.47 on `sde2d`). It needs a simulator whose noise can be replayed
    (a barrax SDE system); it is not available for a black-box environment.
    """
    s0 = jnp.asarray(s0, jnp.float32)
    if s0.ndim != 2 or s0.shape[0] < 1:
        raise BarraxError(f"s0 has shape {s0.shape}; expected (n, d) with n >= 1")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise BarraxError(f"horizon must be an integer >= 1, got {horizon!r}")
    if not isinstance(system, SafeEnv) or not _replays_noise(system):
        raise BarraxError(
            f"the system must be a barrax SDE system with step_with_noise (common random numbers), got {type(system).__name__}"
        )
    if isinstance(model, SafeEnv):
        if not _replays_noise(model) or model.noise_dim != system.noise_dim:
            raise BarraxError("a SafeEnv model must have step_with_noise and the system's noise dimension")
    elif not isinstance(model, (NeuralSDE, GaussianTransition)):
        raise BarraxError(f"the model must be a NeuralSDE or a barrax SDE system, got {type(model).__name__}")
    _check_step_shapes(model, policy, s0[0])
    _check_step_shapes(system, policy, s0[0])
    dim = s0.shape[1]
    coords = tuple(range(dim)) if coords is None else tuple(coords)
    if not coords or not all(isinstance(c, int) and 0 <= c < dim for c in coords):
        raise BarraxError(f"coords must be state indices in [0, {dim}), got {coords!r}")
    delta, model_traj, system_traj = _paired(model, system, policy, s0, key, horizon)
    gap = (model_traj - system_traj)[..., jnp.asarray(coords)]
    return jnp.max(jnp.sqrt(jnp.sum(gap**2, axis=-1))), model_traj, system_traj


def _coupled_step(model, system, policy, key, s_model, s_system):
    xi_key, extra_key = jax.random.split(key)
    xi = jax.random.normal(xi_key, (system.noise_dim,), jnp.float32)
    zero = jnp.zeros((), jnp.int32)
    nxt_system = system.step_with_noise(EnvState(s_system, zero), policy(s_system), xi)[0].s
    if isinstance(model, GaussianTransition):
        model = model.model
    if isinstance(model, NeuralSDE):
        g = system.diffusion(s_system)
        row = jnp.linalg.norm(g, axis=1)
        extra = jax.random.normal(extra_key, row.shape, jnp.float32)
        z = jnp.where(row > 0, (g @ xi) / jnp.where(row > 0, row, 1.0), extra)
        nxt_model = model.step_with_noise(s_model, policy(s_model), z)
    else:
        nxt_model = model.step_with_noise(EnvState(s_model, zero), policy(s_model), xi)[0].s
    return nxt_model, nxt_system


@eqx.filter_jit
def _paired(model, system, policy, s0, key, horizon):
    def one(k, s):
        def body(carry, kt):
            nxt = _coupled_step(model, system, policy, kt, *carry)
            return nxt, nxt

        _, (m, y) = jax.lax.scan(body, (s, s), jax.random.split(k, horizon))
        return jnp.concatenate([s[None], m]), jnp.concatenate([s[None], y])

    model_traj, system_traj = jax.vmap(one)(jax.random.split(key, s0.shape[0]), s0)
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
    unsafe_samples: int = 65536,
    coords: Sequence[int] | None = None,
    n_next: int = 256,
) -> PracticalBound:
    """Remark 2: bound = 1 - max_{i, t} B(s_hat^i(t)) / c for a barrier retrained against S_u + Delta.

    1. `n_trajectories` initial states from `spec.sample_initial`; from each, one trajectory of `horizon` steps
       (default `spec.horizon`, the T of Theorem 1) through the model and one through the system, same policy and
       the same Brownian increments (`paired_deviation`).
    2. Delta = max_{t in [0, T], i} |s^i(t) - s_hat^i(t)|_2 over the coordinates `coords` that S_u depends on
       (default: known for the four soft-barrier systems, else all): if the system state s(t) enters S_u and the
       model's twin is within Delta of it on those coordinates, the twin is in S_u + Delta, which is all Remark 2's
       argument uses. (A whole-state norm would add velocity, quaternion and rate errors, in other units, to a
       position radius; it is reported as `delta_state`.)
    3. S_u' = S_u + Delta (`enlarged_unsafe`, with `box` / `distance` / `resolution` passed on; closed forms for the
       four soft-barrier systems).
    4. Another barrier (fresh from `init`, or `barrier` to warm-start) fitted by `fit_barrier` on the model
       against S_u' (its supermartingale states are model rollouts outside S_u', its unsafe states are uniform
       state-box draws in S_u': the part of S_u' outside the state box is not trained on).
    5. bound = 1 - min(1, (max B + sum_{t<T} max(eps_t, 0)) / c), max B over every state of the model trajectories
       of step 1, eps_t the largest sampled supermartingale increase (1/M sum_j B(s'_j) - B(s), M = `n_next` model
       draws) over their states at step t, among the trajectories not yet in S_u' (stopped at entry), c = min B over
       `unsafe_samples` states of S_u': the states of those trajectories with their unsafe coordinates replaced by
       uniform state-box draws' (the S_u' states the process can enter: S_u' is a set in those coordinates times
       anything, and Lemma 1 needs B >= c where the process enters it, at the velocities and attitudes it has),
       or, where `coords` is unknown, uniform state-box draws in S_u'. The box-only minimum is reported too
       (`b_unsafe_min_box`); on the 13-D systems it is ~0 at states no trajectory comes near (|v| = 10 m/s,
       non-unit quaternions).

    Readings chosen where Remark 2 is silent or ill-defined, each the conservative one:
    - Pairs share the initial state and the Brownian increments (common random numbers): Delta measures the
      model's pathwise error, not the noise (see `paired_deviation`). The max runs over all i and t in [0, T],
      trajectories not stopped at S_u; |.| is the Euclidean norm of the whole state difference (raw units).
    - Remark 2 reports 1 - max B, which assumes B >= 1 on S_u' and an exact supermartingale. A sigmoid barrier
      only approaches 1, so the max is divided by the sampled c = min B on S_u' (Lemma 1 at level c: P(sup B >= c)
      <= B(s(0)) / c), and a fitted barrier is a supermartingale only up to a sampled slack: with E[B(s(t+1)) |
      s(t)] <= B(s(t)) + eps_t at the states of step t, Y_t = B(s(t ^ tau)) + sum_{k >= t ^ tau} max(eps_k, 0) is
      a non-negative supermartingale (Kushner's c-martingale with a slack per step), so P(reach S_u' by T) <=
      (B(s(0)) + sum_t max(eps_t, 0)) / c. eps_t is sampled over the trajectories' states at step t (the
      time-constant T max_t eps_t, as `eta_bound`, is the same bound with a coarser slack; it is reported as
      `slack`). Never larger than the paper's 1 - max B.
    - "another" barrier: a fresh initialisation unless `barrier` is given.
    - The max of B runs over all states of all model trajectories, t = 0 included: so bound <= 1 - max_{sampled
      S_0} B / c, the zero-slack value of Theorem 1 on the same initial states.
    If S_u' contains every state of the barrier's model rollouts, the bound is 0 (b_max = 1, c = 0, nothing fitted).
    Remark 2 is a heuristic, not a theorem: the bound holds for the system only insofar as the retrained barrier
    is a supermartingale and Delta covers the model error (both are checked on samples only).
    """
    _check_count("n_trajectories", n_trajectories)
    horizon = spec.horizon if horizon is None else horizon
    cfg.validate()
    _check_count("unsafe_samples", unsafe_samples)
    _check_count("n_next", n_next)
    k_init, k_pair, k_barrier, k_fit, k_unsafe, k_slack = jax.random.split(key, 6)
    s0 = jax.vmap(spec.sample_initial)(jax.random.split(k_init, n_trajectories))
    coords = spec.unsafe_coords if coords is None else coords
    delta, delta_state, model_traj = _model_deviation(model, system, policy, s0, k_pair, horizon, coords)
    unsafe = enlarged_unsafe(spec, delta, box=box, distance=distance, resolution=resolution)
    if barrier is None:
        barrier = init(k_barrier, spec, cfg)
    try:
        barrier, metrics = fit_barrier(barrier, model, policy, spec, k_fit, cfg, unsafe=unsafe, unsafe_coords=coords)
    except BarraxError as e:
        if "every state" not in str(e):
            raise
        # S_u + Delta swallows every model-rollout state: no barrier can separate them, the bound is 0
        return PracticalBound(
            0.0, float(delta), float(delta_state), 1.0, 0.0, 0.0, math.inf, math.inf, barrier, unsafe, {"error": str(e)}
        )
    b_max = float(_max_on(barrier, model_traj))
    c, c_box = _unsafe_level(barrier, unsafe, spec, model_traj, k_unsafe, unsafe_samples, coords)
    eps_t = np.asarray(_slack_per_step(barrier, model, policy, unsafe, model_traj, k_slack, n_next))
    slack, slack_total = float(np.max(eps_t)), float(np.sum(np.maximum(eps_t, 0.0)))
    bound = 1.0 - min(1.0, (b_max + slack_total) / c) if c > 0 else 0.0
    return PracticalBound(bound, float(delta), float(delta_state), b_max, c, c_box, slack, slack_total, barrier, unsafe, metrics)


def _check_count(name: str, value: Any) -> None:
    """Refuse a `value` that is not an integer >= 1 (`name` in the message)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise BarraxError(f"{name} must be an integer >= 1, got {value!r}")


def _model_deviation(model, system, policy, s0, key, horizon: int, coords) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(Delta over the coordinates `coords` (None: all), Delta over the whole state, the model trajectories) of the
    paired model and system trajectories from `s0` (`paired_deviation`)."""
    delta_state, model_traj, system_traj = paired_deviation(model, system, policy, s0, key, horizon)
    delta = delta_state
    if coords is not None:
        gap = (model_traj - system_traj)[..., jnp.asarray(tuple(coords))]
        delta = jnp.max(jnp.sqrt(jnp.sum(gap**2, axis=-1)))
    return delta, delta_state, model_traj


def _unsafe_level(B, unsafe, spec: SafetySpec, model_traj, key, n: int, coords) -> tuple[float, float]:
    """(c, c_box), each at most 1: min B over `n` states of `unsafe` at the model trajectories' states with their
    `coords` replaced by uniform box draws' (c_box if `coords` is None), and over the uniform box draws (c_box)."""
    k_box, k_host = jax.random.split(key)
    draws = spec.sample_box(k_box, n)
    c_box = min(1.0, float(_min_on_unsafe(B, unsafe, draws)))  # 1 if no draw is in S_u'
    c = c_box
    if coords is not None:  # S_u' at the states the model trajectories visit (see `practical_bound`)
        flat = model_traj.reshape(-1, model_traj.shape[-1])
        hosts = flat[jax.random.randint(k_host, (n,), 0, flat.shape[0])]
        idx = jnp.asarray(tuple(coords))
        c = min(1.0, float(_min_on_unsafe(B, unsafe, hosts.at[:, idx].set(draws[:, idx]))))
    return c, c_box


@eqx.filter_jit
def _slack_per_step(B, model, policy, unsafe, trajectories, key, n_next):
    """eps_t, t = 0..T-1: the max over trajectories of the sampled increase 1/M sum_j B(s'_j) - B(s) at s_hat^i(t),
    over the trajectories that have not entered `unsafe` by step t (the process is stopped there); -inf if none."""
    n, steps, d = trajectories[:, :-1].shape
    states = trajectories[:, :-1].reshape(-1, d)

    def one(args):
        s, k = args
        return jnp.mean(_next_state_values(B, model, policy, s[None], k, n_next)) - B(s)

    keys = jax.random.split(key, states.shape[0])
    increase = jax.lax.map(one, (states, keys), batch_size=4096).reshape(n, steps)  # batched: bounded memory
    stopped = jnp.cumsum(jax.vmap(unsafe)(states).reshape(n, steps), axis=1) > 0
    return jnp.max(jnp.where(stopped, -jnp.inf, increase), axis=0)


@eqx.filter_jit
def _max_on(B, trajectories):
    return jnp.max(jax.vmap(jax.vmap(B))(trajectories))


@eqx.filter_jit
def _min_on_unsafe(B, unsafe, states):
    inside = jax.vmap(unsafe)(states)
    return jnp.min(jnp.where(inside, jax.vmap(B)(states), jnp.inf))
