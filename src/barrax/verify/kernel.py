"""Ground-truth viability kernels on a grid, with hj-reachability.

The viability kernel of a system is the largest controlled-invariant subset of its safe set: the states from which
some control keeps the system safe forever. `viability_kernel(env)` computes it on a grid over the state box by
solving the Hamilton-Jacobi avoid problem backwards in time until the value function stops changing:

- Dynamics: the continuous-time field `xdot(s, a) = (env.dynamics(s, a) - s) / spec.dt` (exact for explicit-Euler
  systems such as CartPole, a first-order approximation otherwise: Pendulum's semi-implicit Euler, the RK4 steps of
  cartpole-move/-swing; `cross_check` measures what that costs), as hj `Dynamics` (`EnvDynamics`) whose control
  maximises `grad V . xdot(s, a)` over `env.action_space.candidates()` by enumeration, so discrete actions, boxes
  and non-affine dynamics all work. No disturbance.
- Target: `l(s) = clip(1 - spec.margin(s), -1, 1)`, > 0 on safe states and < 0 on unsafe ones (the margin rises with
  slope ~100 outside; clipping keeps the CFL step sane).
- Box: leaving the grid is unsafe. On every face of the grid that the flow leaves through for some candidate action
  at some face node ("exit faces", detected on the grid) the ghost cells of the finite differences hold the
  unsafe value -1 (`OutsideIsUnsafe`), so trajectories that leave through it get V < 0, while face nodes whose
  best action points inward stay safe. Faces that no action leaves (Pendulum's clipped speed) keep hj's default
  extrapolation. `settings.box="all"` treats every face as an exit face.
- Solve: `V(s, T) = min over t in [0, T] of l(x(t))` along the best trajectory (hj's backwards-reachable-tube
  form: dV/dT = min(0, H)); V is clamped below at min l, which is exact for the true solution. The default
  numerical Hamiltonian is the per-action upwind one, `max_a sum_i f_i(a)^+ dV/dx_i^+ + f_i(a)^- dV/dx_i^-` on hj's
  one-sided WENO derivatives and boundary conditions, with TVD Runge-Kutta (`_upwind_chunk`); hj's own Lax-Friedrichs
  solver (`settings.scheme="lax_friedrichs"`, with `EnvDynamics.partial_max_magnitudes`) agrees on the pendulum
  and CartPole but its dissipation, set by the actuator's largest |xdot_i|, erodes the kernels of the strongly
  actuated cartpole-move/-swing to nothing on grids that fit in minutes.
- Convergence: in chunks of `settings.chunk` seconds of backward time until `max |V(T) - V(T - chunk)| <
  settings.tol` for `settings.patience` chunks in a row (or, with `stop="kernel"`, no node entered or left {V > 0}
  for `stable_time` seconds), or `T = settings.max_time`. The kernel is `{V > 0}`.

Results are cached as `.npz` files under `$BARRAX_CACHE/kernels/` (default `~/.cache/barrax/kernels/`), keyed by
env id, grid shape and a hash of the settings, the grid domain, the env's parameters and the barrax version, and
written atomically. A corrupt cache file raises a `BarraxError` naming it (pass `recompute=True` or delete it).

`cross_check` measures the disagreement that the discretisation (grid, continuous time) leaves against rollouts of
the discrete-time `env.dynamics`; `compare` scores a certificate against the kernel; `kernel_figure` draws it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np
from hj_reachability.finite_differences import upwind_first

from .. import __version__, tuning
from .._errors import BarraxError
from ..envs import Box, Discrete, SafeEnv, controllers
from ..runs import write_atomic

__all__ = [
    "DEFAULT_SETTINGS",
    "DEFAULT_SHAPES",
    "EnvDynamics",
    "Kernel",
    "KernelSettings",
    "OutsideIsUnsafe",
    "cache_key",
    "compare",
    "cross_check",
    "default_cache_dir",
    "default_shape",
    "interpolate",
    "kernel_figure",
    "load_kernel",
    "lqr_policy",
    "save_kernel",
    "solve_kernel",
    "target",
    "vector_field",
    "viability_kernel",
]

FORMAT_VERSION = 1

DEFAULT_SHAPES: dict[str, tuple[int, ...]] = tuning.kernel.SHAPES
"""Default grid per env id, over the env's state box (`barrax.tuning.kernel`); pass `shape=` to override."""

_SHAPE_BY_DIM = {1: (401,), 2: (201, 201), 3: (61, 61, 61), 4: (31, 31, 31, 31)}


@dataclass(frozen=True)
class KernelSettings:
    """How the kernel is solved; every field is part of the cache key."""

    accuracy: str = "high"
    """hj `SolverSettings.with_accuracy`: "low" (first order), "medium" (ENO2, RK2), "high" (WENO3, RK3), "very_high"."""
    tol: float = 1e-3
    """Converged when `max |V(T) - V(T - chunk)|` over the grid is below this for `patience` chunks in a row."""
    chunk: float = 0.25
    """Seconds of backward time between convergence checks."""
    patience: int = 2
    """Consecutive chunks below `tol` needed (the change can pause and resume)."""
    stop: str = "values"
    """Stop rule: "values" when the values converge (`tol`, `patience`); "kernel" also when no node has entered or
    left {V > 0} for `stable_time` seconds (the set is what matters; values away from V = 0 can creep for longer)."""
    stable_time: float = 1.0
    """Seconds without a change of the set {V > 0} that `stop="kernel"` needs."""
    scheme: str = "upwind"
    """Numerical Hamiltonian: "upwind", per action (`_upwind_chunk`), or "lax_friedrichs", hj's own solver with
    `EnvDynamics` (more dissipative: on minute-sized grids it erodes the kernels of strongly actuated systems); or
    "discrete": no PDE, dynamic programming on the discrete-time `env.dynamics` itself (`_discrete_chunk`)."""
    max_time: float = 30.0
    """Give up converging after this many seconds of backward time (the result records `converged=False`)."""
    num_actions: int = 21
    """Candidate actions per dimension for 1-D `Box` action spaces (`action_space.candidates(num_actions)`)."""
    box: str = "exitable"
    """Grid faces beyond which is unsafe: "exitable" (those some candidate action leaves through), "all", or "none"
    (hj's extrapolation everywhere: leaving the grid is not penalised; not conservative)."""
    cfl: float = 0.75
    """hj's CFL number."""
    field: str = "difference"
    """The continuous-time field: "difference" `(dynamics(s, a) - s) / dt`, or "drift" (the env's `drift(s, a)`)."""

    def __post_init__(self):
        if self.accuracy not in ("low", "medium", "high", "very_high"):
            raise BarraxError(f"unknown accuracy {self.accuracy!r}; allowed: high, low, medium, very_high")
        if self.box not in ("exitable", "all", "none"):
            raise BarraxError(f"unknown box handling {self.box!r}; allowed: all, exitable, none")
        if self.field not in ("difference", "drift"):
            raise BarraxError(f"unknown field {self.field!r}; allowed: difference, drift")
        if self.scheme not in ("upwind", "lax_friedrichs", "discrete"):
            raise BarraxError(f"unknown scheme {self.scheme!r}; allowed: discrete, lax_friedrichs, upwind")
        if self.stop not in ("values", "kernel"):
            raise BarraxError(f"unknown stop {self.stop!r}; allowed: kernel, values")
        if not (self.tol > 0 and self.chunk > 0 and self.max_time >= self.chunk and 0 < self.cfl <= 1 and self.patience >= 1):
            raise BarraxError(
                f"bad kernel settings {self}: need tol > 0, chunk > 0, max_time >= chunk, 0 < cfl <= 1, patience >= 1"
            )


DEFAULT_SETTINGS: dict[str, KernelSettings] = {env: KernelSettings(**c) for env, c in tuning.kernel.SETTINGS.items()}
"""Per-env solver settings used when `viability_kernel` gets none (`barrax.tuning.kernel`; default: `KernelSettings()`)."""


def default_cache_dir() -> Path:
    """`$BARRAX_CACHE/kernels`, or `~/.cache/barrax/kernels`."""
    root = os.environ.get("BARRAX_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "barrax") / "kernels"


# ---------------------------------------------------------------------------------------------------- dynamics


def _candidates(env: SafeEnv, settings: KernelSettings) -> jax.Array:
    if isinstance(env.action_space, Box):
        return env.action_space.candidates(settings.num_actions)
    return env.action_space.candidates()


def vector_field(env: SafeEnv, field: str = "difference") -> Callable[[jax.Array, jax.Array], jax.Array]:
    """The continuous-time field `xdot(s, a)` of `env`.

    "difference": `(env.dynamics(s, a) - s) / env.spec.dt`, exact for explicit-Euler systems, first order otherwise.
    "drift": the env's own `drift(s, a)` (continuous-time systems that have one, e.g. `sde2d`).
    """
    if field == "drift":
        drift: Callable[[jax.Array, jax.Array], jax.Array] | None = getattr(env, "drift", None)
        if not callable(drift):
            raise BarraxError(f"{env.id} has no drift(s, a); use field='difference'")
        return lambda s, a: drift(jnp.asarray(s, jnp.float32), a).astype(jnp.float32)
    if field != "difference":
        raise BarraxError(f"unknown field {field!r}; allowed: difference, drift")
    dt = float(env.spec.dt)

    def xdot(s, a):
        s = jnp.asarray(s, jnp.float32)
        return (env.dynamics(s, a).astype(jnp.float32) - s) / dt

    return xdot


class EnvDynamics(hj.Dynamics):
    """An env's `vector_field` as hj-reachability dynamics; the control maximises the Hamiltonian by enumeration.

    `hamiltonian = max over candidate actions a of grad_V . xdot(s, a)`; `partial_max_magnitudes` bounds
    `|xdot_i(s, a)|` over the candidates (what the Lax-Friedrichs dissipation needs, also for non-affine dynamics).
    No disturbance. Hashed by identity: hj's jitted solver takes it as a static argument.
    """

    def __init__(self, env: SafeEnv, actions: jax.Array, field: str = "difference"):
        super().__init__("max", "min", None, None)
        self.env = env
        self.actions = actions
        self._xdot = vector_field(env, field)

    def fields(self, state):
        """`xdot(state, a)` for every candidate action, shape (num_actions, dim)."""
        return jax.vmap(lambda a: self._xdot(state, a))(self.actions)

    def __call__(self, state, control, disturbance, time):
        return self._xdot(state, control)

    def optimal_control_and_disturbance(self, state, time, grad_value):
        return self.actions[jnp.argmax(self.fields(state) @ grad_value)], jnp.zeros((0,), jnp.float32)

    def hamiltonian(self, state, time, value, grad_value):
        return jnp.max(self.fields(state) @ grad_value)

    def partial_max_magnitudes(self, state, time, value, grad_value_box):
        return jnp.max(jnp.abs(self.fields(state)), axis=0)


# ---------------------------------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class Kernel:
    """A viability kernel on a grid: `values > 0` inside. Axes are the grid's coordinate vectors."""

    env_id: str
    axes: tuple[np.ndarray, ...]
    values: np.ndarray
    converged_time: float
    """Backward horizon T [s] the values were solved for (where they converged, or `max_time`)."""
    converged: bool
    wall_time: float
    """Seconds the solve took (when it was computed, not loaded)."""
    settings: dict = field(default_factory=dict)
    exit_faces: tuple[tuple[int, int], ...] = ()
    """(dimension, side) of the grid faces treated as unsafe; side -1 is the low face, +1 the high one."""
    history: tuple[tuple[float, float, int], ...] = ()
    """(T, max |V(T) - V(T - chunk)|, nodes that entered or left {V > 0}) per chunk of the solve."""
    loaded_from: str | None = None
    """The cache file this was read from, if any."""

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.values.shape)

    @property
    def dim(self) -> int:
        return len(self.axes)

    @property
    def low(self) -> np.ndarray:
        return np.asarray([a[0] for a in self.axes], np.float32)

    @property
    def high(self) -> np.ndarray:
        return np.asarray([a[-1] for a in self.axes], np.float32)

    @property
    def kernel_stable_time(self) -> float:
        """The backward time T after which no node entered or left {V > 0} (from `history`)."""
        changed = [t for t, _, flips in self.history if flips]
        return changed[-1] if changed else 0.0

    @property
    def volume_fraction(self) -> float:
        """Fraction of the grid's nodes inside the kernel."""
        return float(np.mean(self.values > 0))

    @property
    def grid(self) -> hj.Grid:
        g = self.__dict__.get("_grid")
        if g is None:
            g = _grid(self.low, self.high, self.shape)
            object.__setattr__(self, "_grid", g)
        return g

    def states(self) -> np.ndarray:
        """Every grid node as a state, shape (prod(shape), dim), in the order of `values.ravel()`."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], -1).astype(np.float32)

    def value_fn(self) -> Callable[[jax.Array], jax.Array]:
        """A jittable `V(s)` for one state: multilinear interpolation of `values` (hj's grid), NaN outside the box.

        It closes over the grid and the values; inside your own jit prefer `interpolate(kernel.grid, values, s)`
        with them as arguments (XLA handles large closed-over constants slowly).
        """
        grid, values = self.grid, jnp.asarray(self.values)
        return lambda s: interpolate(grid, values, s)

    def value(self, states) -> jax.Array:
        """Interpolated V at `states` (..., dim); NaN outside the grid's box."""
        states = jnp.asarray(states, jnp.float32)
        if states.ndim == 0 or states.shape[-1] != self.dim:
            raise BarraxError(f"states of shape {states.shape} do not have the {self.dim} coordinates of {self.env_id}")
        flat = states.reshape(-1, self.dim)
        return _interpolate_batch(self.grid, self.jax_values, flat).reshape(states.shape[:-1])

    def inside(self, states) -> jax.Array:
        """Whether `states` (..., dim) are in the kernel (interpolated V > 0); False outside the grid's box."""
        v = self.value(states)
        return jnp.where(jnp.isnan(v), False, v > 0)

    @property
    def jax_values(self) -> jax.Array:
        """`values` as a float32 JAX array (converted once)."""
        v = self.__dict__.get("_values_jax")
        if v is None:
            v = jnp.asarray(self.values, jnp.float32)
            object.__setattr__(self, "_values_jax", v)
        return v


def interpolate(grid: hj.Grid, values: jax.Array, s: jax.Array) -> jax.Array:
    """Multilinear interpolation of grid `values` at one state `s` (hj's `Grid.interpolate`); NaN outside the box."""
    return grid.interpolate(values, jnp.asarray(s, jnp.float32))


@jax.jit
def _interpolate_batch(grid, values, states):
    return jax.vmap(lambda s: interpolate(grid, values, s))(states)


def _grid(low, high, shape, boundary_conditions=None) -> hj.Grid:
    domain = hj.sets.Box(jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32))
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(domain, tuple(shape), boundary_conditions)


# ---------------------------------------------------------------------------------------------------- solve


def _resolve_env(env_or_id) -> SafeEnv:
    if isinstance(env_or_id, str):
        from ..envs import make_jax

        return make_jax(env_or_id)
    if not isinstance(env_or_id, SafeEnv):
        raise BarraxError(f"viability kernels need a JAX SafeEnv with known dynamics, got {type(env_or_id).__name__}")
    return env_or_id


def default_shape(env: SafeEnv) -> tuple[int, ...]:
    """`DEFAULT_SHAPES[env.id]`, or a default for the state dimension (up to 4-D)."""
    if env.id in DEFAULT_SHAPES:
        return tuple(DEFAULT_SHAPES[env.id])
    if env.spec.dim not in _SHAPE_BY_DIM:
        raise BarraxError(f"{env.id} has a {env.spec.dim}-D state; grid kernels are for 1- to 4-D systems (pass shape=)")
    return _SHAPE_BY_DIM[env.spec.dim]


def _exit_faces(env: SafeEnv, grid: hj.Grid, dyn: EnvDynamics, box: str) -> tuple[tuple[int, int], ...]:
    """Faces of the grid the flow leaves through for some candidate action at some face node."""
    faces = []
    f = jax.jit(jax.vmap(dyn.fields))
    for i in range(grid.ndim):
        for side, idx in ((-1, 0), (1, grid.shape[i] - 1)):
            if box == "all":
                faces.append((i, side))
                continue
            if box == "none":
                continue
            nodes = np.asarray(jnp.take(grid.states, idx, axis=i)).reshape(-1, grid.ndim)
            outward = side * np.asarray(f(jnp.asarray(nodes)))[..., i]
            if np.any(outward > 1e-6):
                faces.append((i, side))
    return tuple(faces)


def target(env: SafeEnv, grid: hj.Grid) -> jax.Array:
    """`l` on the grid: `clip(1 - margin, -1, 1)`, > 0 exactly on safe states (margin <= 1 there)."""
    states = grid.states.reshape(-1, grid.ndim)
    return jnp.clip(1.0 - jax.vmap(env.spec.margin)(states), -1.0, 1.0).reshape(grid.shape).astype(jnp.float32)


@dataclass(frozen=True)
class OutsideIsUnsafe:
    """An hj boundary condition: ghost cells beyond an exit face hold `value` (unsafe), elsewhere hj's default
    `extrapolate_away_from_zero`. Hashable: hj's grid keeps boundary conditions as static jit data."""

    low: bool
    high: bool
    value: float = -1.0

    def __call__(self, x, pad_width):
        ext = hj.boundary_conditions.extrapolate_away_from_zero(x, pad_width)
        fill = jnp.full((pad_width,), self.value, x.dtype)
        return jnp.concatenate([fill if self.low else ext[:pad_width], x, fill if self.high else ext[-pad_width:]])


_ACCURACY = {  # hj's `SolverSettings.with_accuracy`: (upwind derivative scheme, TVD Runge-Kutta order)
    "low": (upwind_first.first_order, 1),
    "medium": (upwind_first.ENO2, 2),
    "high": (upwind_first.WENO3, 3),
    "very_high": (upwind_first.WENO5, 3),
}


def _upwind_chunk(settings: KernelSettings, floor: float):
    """A jitted `(grid, fields, values, duration) -> (values, max |change|, sign flips)` of the per-action upwind
    scheme: dV/dtau = min(0, max_a sum_i f_i(a)^+ dV/dx_i^+ + f_i(a)^- dV/dx_i^-) in backward time tau, with hj's
    one-sided derivatives (`grid.upwind_grad_values`, so hj's schemes and boundary conditions) and TVD Runge-Kutta.

    Each action's flux is the exact upwind (Godunov) flux of the linear Hamiltonian p . f(a); their max is monotone
    and consistent with H(p) = max_a p . f(a). Unlike Lax-Friedrichs it adds no dissipation where the best action's
    flow points the other way, which matters for strongly actuated systems: there the dissipation coefficient
    max_a |f_i(a)| comes from the actuator and erodes thin kernels to nothing on coarse grids.
    """
    upwind_scheme, order = _ACCURACY[settings.accuracy]
    cfl = settings.cfl

    def rate(grid, fields, v):  # fields: (num_actions, dim, *shape); this layout is ~20x faster on CPU than (*shape, ...)
        left, right = (jnp.moveaxis(g, -1, 0)[None] for g in grid.upwind_grad_values(upwind_scheme, v))
        flux = jnp.sum(jnp.maximum(fields, 0) * right + jnp.minimum(fields, 0) * left, 1)
        return jnp.minimum(jnp.max(flux, 0), 0.0)

    def rk_step(grid, fields, v, h):
        euler = lambda x: x + h * rate(grid, fields, x)
        if order == 1:
            new = euler(v)
        elif order == 2:
            new = (v + euler(euler(v))) / 2
        else:
            v2 = 0.75 * v + 0.25 * euler(euler(v))
            new = v / 3 + 2 / 3 * euler(v2)
        return jnp.maximum(new, floor)

    @jax.jit
    def chunk(grid, fields, values, duration):
        inv_dx = 1 / jnp.asarray(grid.spacings).reshape((-1,) + (1,) * grid.ndim)
        speed = jnp.max(jnp.sum(jnp.max(jnp.abs(fields), 0) * inv_dx, 0))
        n = jnp.maximum(jnp.ceil(duration * speed / cfl), 1).astype(jnp.int32)
        h = duration / n
        new = jax.lax.fori_loop(0, n, lambda _, v: rk_step(grid, fields, v, h), values)
        return new, jnp.max(jnp.abs(new - values)), jnp.sum((new > 0) != (values > 0))

    return chunk


def _lax_friedrichs_chunk(settings: KernelSettings, floor: float, dyn: EnvDynamics):
    """hj's own solver (`hj.step`, Lax-Friedrichs with `dyn.partial_max_magnitudes`), same signature as above."""
    hj_settings = hj.SolverSettings.with_accuracy(
        settings.accuracy,
        hamiltonian_postprocessor=hj.solver.backwards_reachable_tube,
        value_postprocessor=lambda t, v: jnp.maximum(v, floor),
        CFL_number=settings.cfl,
    )

    @jax.jit
    def chunk(grid, values, t0, t1):  # the grid is an argument: as a closed-over constant XLA would fold it, slowly
        new = hj.step(hj_settings, dyn, grid, t0, values, t1, progress_bar=False)
        return new, jnp.max(jnp.abs(new - values)), jnp.sum((new > 0) != (values > 0))

    return chunk


def _discrete_chunk(env: SafeEnv, actions: jax.Array, grid: hj.Grid, floor: float, box_unsafe: bool):
    """Dynamic programming on the discrete-time system, same signature as `_upwind_chunk`'s wrapper:
    `V <- min(l(s), max_a min(l(s'), V(s')))` with `s' = env.dynamics(s, a)` and V(s') interpolated multilinearly on
    hj's grid; one iteration per `spec.dt` of backward time. Successors outside the box take the unsafe `floor`
    (with `box_unsafe`), else are clipped into it.

    It solves the problem the certificates are checked against (the discrete-time map, no continuous-time field and
    no CFL limit: a 0.04 s step may cross many cells), and is monotone: V only decreases, so the set {V > 0} only
    shrinks and convergence is checked as for the PDE schemes. Interpolation loses a little of V at every step, so
    where a step moves much less than a cell (cartpole-balance: dt = 0.02 s) thin kernels erode; `cross_check` tells.
    The successors' interpolation corners and weights are computed once, so an iteration is one gather.
    """
    low, high = (jnp.asarray(x, jnp.float32) for x in (grid.domain.lo, grid.domain.hi))
    shape = jnp.asarray(grid.shape)
    states = grid.states.reshape(-1, grid.ndim)
    succ = jax.jit(jax.vmap(lambda s: jax.vmap(lambda a: env.dynamics(s, a).astype(jnp.float32))(actions)))(states)
    out = jnp.any((succ < low) | (succ > high), -1) if box_unsafe else jnp.zeros(succ.shape[:2], bool)
    succ = jnp.clip(succ, low, high)
    l_succ = jnp.clip(1.0 - jax.vmap(jax.vmap(env.spec.margin))(succ), -1.0, 1.0)
    cap = jnp.where(out, floor, l_succ)  # (N, A): the exact one-step value of each successor
    # Multilinear interpolation: the lower corner index and the fraction along each axis.
    pos = (succ - low) / (high - low) * (shape - 1)
    base = jnp.clip(jnp.floor(pos), 0, shape - 2).astype(jnp.int32)
    frac = pos - base
    strides = jnp.asarray(np.cumprod((1,) + tuple(grid.shape[::-1]))[:-1][::-1].copy(), jnp.int32)
    corners = jnp.asarray(np.array(np.meshgrid(*[[0, 1]] * grid.ndim, indexing="ij")).reshape(grid.ndim, -1).T)
    index = jnp.einsum("nad,d->na", base, strides)[..., None] + (corners @ strides)[None, None]  # (N, A, 2^d)
    weight = jnp.prod(jnp.where(corners[None, None] == 1, frac[:, :, None], 1 - frac[:, :, None]), -1)
    l_here = target(env, grid).ravel()

    def iterate(v):
        nxt = jnp.sum(v.ravel()[index] * weight, -1)
        return jnp.minimum(l_here, jnp.max(jnp.minimum(cap, nxt), -1)).reshape(v.shape)

    @jax.jit
    def run(values, n):
        new = jax.lax.fori_loop(0, n, lambda _, v: iterate(v), values)
        return new, jnp.max(jnp.abs(new - values)), jnp.sum((new > 0) != (values > 0))

    dt = float(env.spec.dt)
    return lambda grid, values, t0, t1: run(values, jnp.int32(max(1, round(float(t0 - t1) / dt))))


def solve_kernel(
    env: SafeEnv,
    shape: Sequence[int],
    settings: KernelSettings = KernelSettings(),
    low: Sequence[float] | None = None,
    high: Sequence[float] | None = None,
    progress: Callable[[float, float, int], None] | None = None,
) -> Kernel:
    """Solve for the kernel of `env` on a grid of `shape` over [low, high] (default: the spec's state box), uncached.

    `progress(T, delta, flips)` is called after every chunk (see `Kernel.history`).
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != env.spec.dim or min(shape) < 3:
        raise BarraxError(f"grid shape {shape} must have {env.spec.dim} sizes >= 3 for {env.id}")
    lo = np.asarray(env.spec.box_low if low is None else low, np.float32)
    hi = np.asarray(env.spec.box_high if high is None else high, np.float32)
    start = time.perf_counter()
    grid = _grid(lo, hi, shape)
    dyn = EnvDynamics(env, _candidates(env, settings), settings.field)
    faces = _exit_faces(env, grid, dyn, settings.box)
    values = target(env, grid)
    # V = min over time of l >= min l (-1): clamping is exact for the true solution, and it stops the drift that
    # extrapolate-away-from-zero ghost cells cause on unsafe faces the flow leaves through. Beyond the exit faces the
    # ghost cells hold that floor: leaving the grid is unsafe.
    floor = float(jnp.min(values))
    grid = _grid(lo, hi, shape, tuple(OutsideIsUnsafe((i, -1) in faces, (i, 1) in faces, floor) for i in range(len(shape))))
    if settings.scheme == "upwind":
        fields = jax.jit(jax.vmap(dyn.fields, out_axes=2))(grid.states.reshape(-1, grid.ndim))
        fields = fields.reshape(fields.shape[:2] + grid.shape)  # (num_actions, dim, *shape)
        upwind_chunk = _upwind_chunk(settings, floor)
        chunk = lambda grid, values, t0, t1: upwind_chunk(grid, fields, values, t0 - t1)
    elif settings.scheme == "discrete":
        chunk = _discrete_chunk(env, dyn.actions, grid, floor, settings.box != "none")
    else:
        chunk = _lax_friedrichs_chunk(settings, floor, dyn)

    n_chunks = int(math.ceil(settings.max_time / settings.chunk - 1e-9))
    history, converged, t, calm, stable = [], False, 0.0, 0, 0.0
    for k in range(1, n_chunks + 1):
        t_next = k * settings.chunk
        values, delta, flips = chunk(grid, values, jnp.float32(-t), jnp.float32(-t_next))
        delta, flips = float(delta), int(flips)
        t = t_next
        if not math.isfinite(delta):
            raise BarraxError(f"the kernel solve of {env.id} produced NaN/inf at T = {t:g} s (check the dynamics)")
        history.append((t, delta, flips))
        if progress is not None:
            progress(t, delta, flips)
        calm = calm + 1 if delta < settings.tol else 0
        stable = stable + settings.chunk if flips == 0 else 0.0
        if calm >= settings.patience or (settings.stop == "kernel" and stable >= settings.stable_time - 1e-9):
            converged = True
            break
    values = np.asarray(values)
    return Kernel(
        env_id=env.id,
        axes=tuple(np.asarray(a, np.float32) for a in grid.coordinate_vectors),
        values=values,
        converged_time=t,
        converged=converged,
        wall_time=time.perf_counter() - start,
        settings=dataclasses.asdict(settings),
        exit_faces=faces,
        history=tuple(history),
    )


# ---------------------------------------------------------------------------------------------------- cache


def _env_fingerprint(env: SafeEnv) -> dict:
    params = {}
    for f in dataclasses.fields(env):
        v = getattr(env, f.name)
        if isinstance(v, bool | int | float | str) or v is None:
            params[f.name] = v
    spec = env.spec
    return {
        "summary": env.summary(),
        "params": params,
        "box": [list(spec.box_low), list(spec.box_high)],
        "dt": spec.dt,
        "actions": repr(env.action_space),
    }


def cache_key(env: SafeEnv, shape, settings: KernelSettings, low, high) -> str:
    """`<env id>_<n1>x<n2>..._<hash>`: the hash covers settings, domain, env parameters and the barrax version."""
    blob = json.dumps(
        {
            "format": FORMAT_VERSION,
            "barrax": __version__,
            "hj": hj.__version__,
            "settings": dataclasses.asdict(settings),
            "low": [float(x) for x in low],
            "high": [float(x) for x in high],
            "env": _env_fingerprint(env),
        },
        sort_keys=True,
        default=str,
    )
    digest = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return f"{env.id}_{'x'.join(map(str, shape))}_{digest}"


def save_kernel(kernel: Kernel, path: Path | str) -> Path:
    """Write `kernel` to `path` (.npz) atomically."""
    meta = {
        "format": FORMAT_VERSION,
        "barrax": __version__,
        "env_id": kernel.env_id,
        "shape": list(kernel.shape),
        "converged_time": kernel.converged_time,
        "converged": kernel.converged,
        "wall_time": kernel.wall_time,
        "settings": kernel.settings,
        "exit_faces": [list(f) for f in kernel.exit_faces],
        "history": [list(h) for h in kernel.history],
    }
    arrays = {f"axis_{i}": np.asarray(a, np.float32) for i, a in enumerate(kernel.axes)}
    buf = io.BytesIO()
    # **arrays holds axis_i arrays only; pyright matches an unpacked dict[str, NDArray] to numpy's allow_pickle: bool too
    np.savez_compressed(buf, values=np.asarray(kernel.values, np.float32), meta=np.asarray(json.dumps(meta)), **arrays)  # pyright: ignore[reportArgumentType]
    write_atomic(Path(path), buf.getvalue())
    return Path(path)


def load_kernel(path: Path | str) -> Kernel:
    """Read a kernel written by `save_kernel`; a corrupt or foreign file raises a `BarraxError` naming it."""
    path = Path(path)
    hint = "delete it or pass recompute=True"
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"][()]))
            values = np.asarray(data["values"], np.float32)
            axes = tuple(np.asarray(data[f"axis_{i}"], np.float32) for i in range(values.ndim))
    except FileNotFoundError:
        raise BarraxError(f"kernel cache file {path} does not exist") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BarraxError(f"kernel cache file {path} is corrupt ({type(e).__name__}: {e}); {hint}") from None
    try:
        if meta.get("format") != FORMAT_VERSION:
            raise BarraxError(f"kernel cache file {path} has format {meta.get('format')!r}, expected {FORMAT_VERSION}; {hint}")
        if list(values.shape) != list(meta["shape"]) or [len(a) for a in axes] != list(meta["shape"]):
            raise BarraxError(f"kernel cache file {path} is corrupt (values {values.shape}, meta shape {meta['shape']}); {hint}")
        if not np.all(np.isfinite(values)):
            raise BarraxError(f"kernel cache file {path} is corrupt (non-finite values); {hint}")
        return Kernel(
            env_id=str(meta["env_id"]),
            axes=axes,
            values=values,
            converged_time=float(meta["converged_time"]),
            converged=bool(meta["converged"]),
            wall_time=float(meta["wall_time"]),
            settings=dict(meta["settings"]),
            exit_faces=tuple((int(i), int(side)) for i, side in meta["exit_faces"]),
            history=tuple((float(t), float(d), int(f)) for t, d, f in meta["history"]),
            loaded_from=str(path),
        )
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, BarraxError):
            raise
        raise BarraxError(f"kernel cache file {path} is corrupt (bad metadata: {type(e).__name__}: {e}); {hint}") from None


def viability_kernel(
    env_or_id: SafeEnv | str,
    shape: Sequence[int] | None = None,
    *,
    cache_dir: Path | str | None = None,
    recompute: bool = False,
    settings: KernelSettings | None = None,
    low: Sequence[float] | None = None,
    high: Sequence[float] | None = None,
    cache: bool = True,
    progress: Callable[[float, float, int], None] | None = None,
) -> Kernel:
    """The viability kernel of `env_or_id` on a grid (default `DEFAULT_SHAPES`), from the disk cache if present.

    `settings` default to `DEFAULT_SETTINGS[env id]` or `KernelSettings()`. `cache_dir` defaults to
    `default_cache_dir()`; `recompute=True` solves again and overwrites the cache file; `cache=False` neither reads
    nor writes it. `low`/`high` override the grid's domain (default: the state box). A corrupt cache file raises a
    `BarraxError` that names it. `progress(T, delta, flips)` is called after every chunk of a solve.
    """
    env = _resolve_env(env_or_id)
    settings = DEFAULT_SETTINGS.get(env.id, KernelSettings()) if settings is None else settings
    shape = default_shape(env) if shape is None else tuple(int(n) for n in shape)
    low = tuple(env.spec.box_low if low is None else low)
    high = tuple(env.spec.box_high if high is None else high)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = root / (cache_key(env, shape, settings, low, high) + ".npz")
    if cache and not recompute and path.exists():
        kernel = load_kernel(path)
        if kernel.env_id != env.id or kernel.shape != shape:
            raise BarraxError(f"kernel cache file {path} holds {kernel.env_id} {kernel.shape}, not {env.id} {shape}")
        return kernel
    kernel = solve_kernel(env, shape, settings, low, high, progress=progress)
    if cache:
        save_kernel(kernel, path)
    return kernel


# ---------------------------------------------------------------------------------------------------- cross-check


def _rollout_fns(env: SafeEnv, actions: jax.Array, policies: Mapping[str, Callable] | None = None):
    """Jitted batched rollouts over `spec.horizon` steps: V-greedy, margin-greedy, open-loop sequences.

    Each returns, per rollout, the first step whose state is unsafe (-1: none) and whether it left the grid's box.
    The kernel's grid and values are arguments, not constants (see `Kernel.value_fn`).
    """
    horizon = env.spec.horizon
    unsafe = env.spec.is_unsafe

    def run(grid, s0, choose, seq=None):
        def body(carry, x):
            s, first, left = carry
            t, a_seq = x
            a = choose(s) if seq is None else a_seq
            s = env.dynamics(s, a).astype(jnp.float32)
            first = jnp.where((first < 0) & unsafe(s), t, first)
            return (s, first, left | jnp.any((s < grid.domain.lo) | (s > grid.domain.hi))), None

        xs = (jnp.arange(horizon), jnp.zeros((horizon,), jnp.int32) if seq is None else seq)
        (_, first, left), _ = jax.lax.scan(body, (s0, jnp.int32(-1), jnp.bool_(False)), xs)
        return first, left

    def successors(s):
        return jax.vmap(lambda a: env.dynamics(s, a).astype(jnp.float32))(actions)

    def v_greedy(grid, values, s0):
        def choose(s):
            v = jax.vmap(lambda x: interpolate(grid, values, x))(successors(s))
            return actions[jnp.argmax(jnp.where(jnp.isnan(v), -jnp.inf, v))]

        return run(grid, s0, choose)

    def margin_greedy(grid, values, s0):
        return run(grid, s0, lambda s: actions[jnp.argmin(jax.vmap(env.spec.margin)(successors(s)))])

    closed = {
        "v_greedy": jax.jit(jax.vmap(v_greedy, in_axes=(None, None, 0))),
        "margin_greedy": jax.jit(jax.vmap(margin_greedy, in_axes=(None, None, 0))),
    }
    for name, policy in (policies or {}).items():
        closed[name] = jax.jit(jax.vmap(lambda grid, values, s0, policy=policy: run(grid, s0, policy), in_axes=(None, None, 0)))
    # open loop: states (n, d) x sequences (m, horizon, ...) -> (n, m)
    one = lambda grid, s0, seq: run(grid, s0, None, seq)
    open_loop = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(None, 0, None)))
    return closed, open_loop


@functools.lru_cache(maxsize=16)
def _cached_rollout_fns(env: SafeEnv, actions: tuple, shape: tuple):
    dtype = jnp.int32 if isinstance(env.action_space, Discrete) else jnp.float32
    return _rollout_fns(env, jnp.asarray(actions, dtype).reshape(shape))


def _sequences(env: SafeEnv, actions: jax.Array, key: jax.Array, num_random: int) -> dict[str, jax.Array]:
    """Open-loop action sequences (m, horizon, ...): constants, bang-bang square waves, random (held) sequences."""
    horizon = env.spec.horizon
    t = jnp.arange(horizon)
    seqs = {"constant": jnp.stack([jnp.broadcast_to(a, (horizon,) + a.shape) for a in actions])}
    # bang-bang between the first and last candidate (the extremes for Discrete(2) and 1-D boxes), several periods
    lo, hi = actions[0], actions[-1]
    waves = []
    for period in (1, 2, 4, 8, 16, 32):
        for phase in (0, 1):
            on = ((t // period) + phase) % 2 == 1
            waves.append(jnp.where(on.reshape((horizon,) + (1,) * lo.ndim), hi, lo))
    seqs["bang_bang"] = jnp.stack(waves)
    # random: i.i.d. per step, or held for 4 / 16 steps
    keys = jax.random.split(key, num_random)
    holds = jnp.asarray([1, 4, 16])

    def random_seq(k, i):
        hold = holds[i % 3]
        draws = jax.vmap(env.action_space.sample)(jax.random.split(k, horizon))
        return draws[t // hold]

    seqs["random"] = jax.vmap(random_seq)(keys, jnp.arange(num_random))
    return seqs


def _sample_states(kernel: Kernel, env: SafeEnv, key: jax.Array, n: int, margin: float, max_draws: int = 4_000_000):
    """Up to `n` states uniform in the env's state box with V > margin, and up to `n` safe ones with V < -margin,
    with the number of states drawn and the number in each class. States off the grid count as V = -inf."""
    inside, outside, drawn, n_in, n_out = [], [], 0, 0, 0
    batch = max(20 * n, 50_000)
    is_unsafe = jax.jit(jax.vmap(env.spec.is_unsafe))
    while drawn < max_draws and (n_in < n or n_out < n):
        key, sub = jax.random.split(key)
        s = env.spec.sample_box(sub, batch)
        v = np.nan_to_num(np.asarray(kernel.value(s)), nan=-np.inf)
        bad = np.asarray(is_unsafe(s))
        s = np.asarray(s)
        inside.append(s[v > margin])
        outside.append(s[(v < -margin) & ~bad])
        n_in, n_out, drawn = n_in + len(inside[-1]), n_out + len(outside[-1]), drawn + batch
    return np.concatenate(inside)[:n], np.concatenate(outside)[:n], drawn, n_in, n_out


def _examples(states, values, extra, k=5):
    rows = []
    for i, (s, v) in enumerate(zip(states[:k], values[:k])):
        rows.append({"state": [float(x) for x in s], "value": float(v), **{name: e[i] for name, e in extra.items()}})
    return rows


def _try_all(env, kernel, actions, rollouts, key, states, num_random):
    """Every policy family on `states`: per family, (kept safe, kept safe and in the grid's box), and the first
    unsafe step of the V-greedy rollout."""
    closed, open_loop = rollouts
    grid, values = kernel.grid, kernel.jax_values
    s = jnp.asarray(states)
    safe, safe_in_box, v_first = {}, {}, None
    for name, f in closed.items():
        first, left = (np.asarray(x) for x in f(grid, values, s))
        safe[name], safe_in_box[name] = first < 0, (first < 0) & ~left
        if name == "v_greedy":
            v_first = first
    for name, seqs in _sequences(env, actions, key, num_random).items():
        first, left = (np.asarray(x) for x in open_loop(grid, s, seqs))
        safe[name], safe_in_box[name] = np.any(first < 0, axis=1), np.any((first < 0) & ~left, axis=1)
    return safe, safe_in_box, v_first


def lqr_policy(env: SafeEnv, q: Sequence[float] | None = None, r: float = 0.1, state=None, action=None) -> Callable:
    """A discrete-time LQR for a `Box`-action env (`barrax.envs.controllers.lqr`): `env.dynamics` linearised at
    (`state`, `action`) (default: zeros and the box centre, which should be an equilibrium), cost diag(`q`) (default
    1s) and `r`, clipped to the box. A stabiliser for `cross_check(policies=...)`.

    Raises:
        BarraxError: the action space is not a `Box`.
    """
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"lqr_policy needs a Box action space; {env.id} has {env.action_space.describe()}")
    lo, hi = np.asarray(env.action_space.low, np.float32), np.asarray(env.action_space.high, np.float32)
    a0 = (lo + hi) / 2 if action is None else action
    return controllers.lqr(env, state, a0, np.ones(env.spec.dim) if q is None else q, r)


def cross_check(
    env: SafeEnv | str,
    kernel: Kernel,
    key: jax.Array,
    n: int = 1000,
    margin: float = 0.05,
    num_random: int = 64,
    policies: Mapping[str, Callable] | None = None,
) -> dict[str, Any]:
    """Disagreement of the grid kernel with rollouts of the discrete-time `env.dynamics` over `spec.horizon` steps.

    States are uniform in the env's state box. Policies tried: the closed-loop V-greedy policy
    `argmax_a V(env.dynamics(s, a))` over the kernel's candidate actions, a margin-greedy one (`argmin_a margin`),
    every constant candidate, bang-bang square waves between the extreme candidates (periods 1 to 32 steps) and
    `num_random` random sequences (i.i.d., or held for 4 or 16 steps), and the jittable closed-loop `policies`
    (name -> `policy(s) -> action`, e.g. `lqr_policy(env)` or a trained policy): the one-step V-greedy policy is a
    poor stabiliser on coarse grids of fast, strongly actuated systems (cartpole-swing), so (a) needs a real one.

    `box_fraction`: the fraction of the state box in each class, to turn fractions into volumes.

    (a) `inside`: `n` states with V > `margin`. Some control sequence must keep them safe: `failures` counts those
    that no policy kept safe (`v_greedy_failures`: those the V-greedy policy did not). (b) `outside`: `n` safe states
    with V < -`margin` (or off the grid). No control sequence should keep them safe: `kept_safe` counts those some
    policy kept safe for the whole horizon; `kept_safe_in_box` those that also stayed in the grid's box (leaving it
    counts as unsafe for the kernel, so the others are explained by the box, not by the discretisation).
    """
    env = _resolve_env(env)
    if env.id != kernel.env_id:
        raise BarraxError(f"the kernel is of {kernel.env_id}, not {env.id}")
    known = {f.name for f in dataclasses.fields(KernelSettings)}
    settings = KernelSettings(**{k: v for k, v in kernel.settings.items() if k in known})
    actions = _candidates(env, settings)
    k_states, k_in, k_out = jax.random.split(key, 3)
    inside, outside, drawn, n_in, n_out = _sample_states(kernel, env, k_states, n, margin)
    if policies:
        rollouts = _rollout_fns(env, actions, policies)
    else:  # compiled once per env and candidate set
        rollouts = _cached_rollout_fns(env, tuple(np.asarray(actions).ravel().tolist()), np.asarray(actions).shape)
    out: dict[str, Any] = {"env_id": env.id, "horizon": env.spec.horizon, "margin": margin, "drawn": drawn}
    out["inside"] = _inside_report(env, kernel, actions, rollouts, k_in, inside, num_random, n_in, drawn)
    out["outside"] = _outside_report(env, kernel, actions, rollouts, k_out, outside, num_random, n_out, drawn)
    return out


def _kernel_values(kernel: Kernel, states: np.ndarray) -> np.ndarray:
    """V at `states` (-inf off the grid)."""
    return np.nan_to_num(np.asarray(kernel.value(states)), nan=-np.inf) if len(states) else np.zeros(0)


def _inside_report(env, kernel, actions, rollouts, key, inside, num_random: int, n_in: int, drawn: int) -> dict[str, Any]:
    """`cross_check`'s (a): of the states with V > margin, those that no policy kept safe (and the V-greedy one)."""
    if not len(inside):
        return {
            "n": 0, "failures": 0, "fraction": 0.0, "v_greedy_failures": 0, "v_greedy_fraction": 0.0, "box_fraction": 0.0,
            "examples": [],
        }  # fmt: skip
    safe, _, v_first = _try_all(env, kernel, actions, rollouts, key, inside, num_random)
    assert v_first is not None  # the closed-loop families always include v_greedy
    fail = ~np.any(np.stack(list(safe.values())), axis=0)
    v_in = _kernel_values(kernel, inside)
    return {
        "n": int(len(inside)),
        "failures": int(fail.sum()),
        "fraction": float(fail.mean()),
        "v_greedy_failures": int((v_first >= 0).sum()),
        "v_greedy_fraction": float((v_first >= 0).mean()),
        "box_fraction": n_in / drawn,
        "examples": _examples(inside[fail], v_in[fail], {"v_greedy_unsafe_at_step": [int(x) for x in v_first[fail]]}),
    }


def _outside_report(env, kernel, actions, rollouts, key, outside, num_random: int, n_out: int, drawn: int) -> dict[str, Any]:
    """`cross_check`'s (b): of the safe states with V < -margin, those that some policy kept safe (and in the box)."""
    if not len(outside):
        return {
            "n": 0, "kept_safe": 0, "fraction": 0.0, "kept_safe_in_box": 0, "fraction_in_box": 0.0, "box_fraction": 0.0,
            "kept_safe_by": {}, "examples": [],
        }  # fmt: skip
    safe, safe_in_box, _ = _try_all(env, kernel, actions, rollouts, key, outside, num_random)
    kept = np.any(np.stack(list(safe.values())), axis=0)
    kept_in_box = np.any(np.stack(list(safe_in_box.values())), axis=0)
    return {
        "n": int(len(outside)),
        "kept_safe": int(kept.sum()),
        "fraction": float(kept.mean()),
        "kept_safe_in_box": int(kept_in_box.sum()),
        "fraction_in_box": float(kept_in_box.mean()),
        "box_fraction": n_out / drawn,
        "kept_safe_by": {k: int(v.sum()) for k, v in safe.items()},
        "examples": _examples(outside[kept], _kernel_values(kernel, outside)[kept], {}),
    }


# ---------------------------------------------------------------------------------------------------- compare


def compare(kernel: Kernel, certificate: Callable, batch: int = 65_536, max_false_safe: int = 20) -> dict[str, Any]:
    """Score a certificate against the kernel on its grid nodes.

    `certificate(states (N, dim)) -> (N,)`: either values `h` (certified where `h >= 0`) or a bool mask. Soundness:
    the fraction of certified nodes that are in the kernel (1.0 if none is certified); coverage: the fraction of
    kernel nodes that are certified. `false_safe` lists up to `max_false_safe` certified nodes outside the kernel,
    the lowest V first.
    """
    states = kernel.states()
    parts = []
    for i in range(0, len(states), batch):
        h = np.asarray(certificate(jnp.asarray(states[i : i + batch])))
        if h.shape != (min(batch, len(states) - i),):
            raise BarraxError(f"the certificate returned shape {h.shape} for {len(states[i : i + batch])} states; expected (N,)")
        parts.append(h if h.dtype == bool else h >= 0)
    certified = np.concatenate(parts)
    values = kernel.values.ravel()
    in_kernel = values > 0
    n_cert, n_kernel = int(certified.sum()), int(in_kernel.sum())
    n_both = int((certified & in_kernel).sum())
    false_safe = np.flatnonzero(certified & ~in_kernel)
    worst = false_safe[np.argsort(values[false_safe], kind="stable")[:max_false_safe]]
    return {
        "env_id": kernel.env_id,
        "n_grid": int(values.size),
        "n_kernel": n_kernel,
        "n_certified": n_cert,
        "n_certified_in_kernel": n_both,
        "n_false_safe": int(false_safe.size),
        "soundness": n_both / n_cert if n_cert else 1.0,
        "coverage": n_both / n_kernel if n_kernel else 1.0,
        "kernel_fraction": n_kernel / values.size,
        "certified_fraction": n_cert / values.size,
        "false_safe": [{"state": [float(x) for x in states[j]], "value": float(values[j])} for j in worst],
    }


# ---------------------------------------------------------------------------------------------------- figure


def _slice_pairs(spec) -> list[tuple[int, int]]:
    """(x, theta), (theta, theta_dot), (x, x_dot) for cart-poles (by state name), else consecutive pairs."""
    names = list(spec.state_names)
    if {"x", "x_dot", "theta", "theta_dot"} <= set(names):
        return [(names.index(a), names.index(b)) for a, b in (("x", "theta"), ("theta", "theta_dot"), ("x", "x_dot"))]
    if spec.dim == 2:
        return [(0, 1)]
    return [(i, j) for i in range(spec.dim) for j in range(i + 1, spec.dim)][:3]


def kernel_figure(
    kernel: Kernel,
    env: SafeEnv | str,
    path: Path | str,
    certificate: Callable | None = None,
    trajectories=None,
    resolution: int = 201,
) -> Path:
    """The kernel (V > 0, green, boundary solid) over the env's state box with the unsafe set shaded (grey).

    2-D systems: one panel. Higher dimensions: 2-D slices through the other coordinates at 0 (clipped to the box),
    (x, theta), (theta, theta_dot) and (x, x_dot) for cart-poles. `certificate` (states (N, dim) -> (N,)) adds its h = 0
    contour (dashed red); `trajectories` (T, dim) or (num, T, dim) are projected onto the panels.
    """
    from ..report.figures import plt, save_figure

    env = _resolve_env(env)
    spec = env.spec
    pairs = _slice_pairs(spec)
    low, high = np.asarray(spec.box_low, np.float32), np.asarray(spec.box_high, np.float32)
    centre = np.clip(np.zeros(kernel.dim, np.float32), low, high)
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.8 * len(pairs), 3.9), squeeze=False, layout="constrained")
    trajs = None if trajectories is None else np.asarray(trajectories, np.float32)
    if trajs is not None and trajs.ndim == 2:
        trajs = trajs[None]
    is_unsafe = jax.jit(jax.vmap(spec.is_unsafe))
    for ax, (i, j) in zip(axes[0], pairs):
        xi, xj = np.linspace(low[i], high[i], resolution), np.linspace(low[j], high[j], resolution)
        gi, gj = np.meshgrid(xi, xj)
        states = np.tile(centre, (gi.size, 1))
        states[:, i], states[:, j] = gi.ravel(), gj.ravel()
        v = np.nan_to_num(np.asarray(kernel.value(states)), nan=-1.0).reshape(gi.shape)
        unsafe = np.asarray(is_unsafe(jnp.asarray(states))).reshape(gi.shape)
        ax.contourf(gi, gj, unsafe.astype(float), levels=[0.5, 1.5], colors=["0.75"])
        if (v > 0).any():
            ax.contourf(gi, gj, v, levels=[0.0, max(float(v.max()), 1e-6)], colors=["tab:green"], alpha=0.35)
        if v.min() < 0 < v.max():
            ax.contour(gi, gj, v, levels=[0.0], colors="k", linewidths=1.5)
        if certificate is not None:
            h = np.asarray(certificate(jnp.asarray(states)), np.float32).reshape(gi.shape)
            if h.min() < 0 < h.max():
                ax.contour(gi, gj, h, levels=[0.0], colors="tab:red", linestyles="--", linewidths=1.5)
        if trajs is not None:
            for tr in trajs:
                ax.plot(tr[:, i], tr[:, j], color="tab:blue", linewidth=0.8, alpha=0.7)
                ax.plot(tr[0, i], tr[0, j], "o", color="tab:blue", markersize=3)
        ax.set_xlim(low[i], high[i])
        ax.set_ylim(low[j], high[j])
        ax.set_xlabel(spec.label(i))
        ax.set_ylabel(spec.label(j))
        others = [k for k in range(kernel.dim) if k not in (i, j)]
        where = ", ".join(f"{spec.state_names[k]} = {centre[k]:g}" for k in others)
        ax.set_title(f"{spec.state_names[i]}, {spec.state_names[j]}" + (f" ({where})" if where else ""), fontsize=9)
    extra = "; dashed red: certificate h = 0" if certificate is not None else ""
    fig.suptitle(
        f"{kernel.env_id}: viability kernel, grid {'x'.join(map(str, kernel.shape))}, T = {kernel.converged_time:g} s"
        + ("\n" if len(pairs) == 1 else " ")
        + f"(green: V > 0, solid: V = 0; grey: unsafe{extra})",
        fontsize=10,
    )
    return save_figure(fig, Path(path))
