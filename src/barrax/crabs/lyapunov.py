"""The initial CRABS certificate from a quadratic Lyapunov function of the model's closed loop, linearised at its
fixed point.

On a certified boundary state every successor must reach h >= eps in one step. Where the closed loop is slow
(with Q = I, R = 1 the cart-pole LQR's slowest mode contracted by only 4 % per 0.04 s step) a certificate fitted to
rollout labels has no such cliff, and Algorithm 1 builds it slowly (`pretrain.fit` plus 40,000 iterations did not
certify cartpole-move). A steep function of a Lyapunov function has the cliff by construction:

    h*(s) = 1 - softplus(F_c (V(s) / c)^p) - B_safe(s),   V(s) = (s - s*)' P (s - s*),   F_c = softplus^-1(1),

so h* = 0 - B_safe on the level set V = c and, if V(s') <= r V(s) with r < 1, h* on a boundary state's successor is
1 - softplus(F_c r^p) - B_safe > 0: the power p turns a slow decrease into a margin. P solves the discrete Lyapunov
equation of the closed loop A (the ensemble mean's Jacobian under the policy at its fixed point s*) with the decay
rate rho_t = rho + decay (1 - rho) (rho: A's spectral radius), so that V(A s) <= rho_t^2 V(s) for every direction. The level
c is the largest of a geometric grid at which no sampled state of the ellipsoid is a counterexample of h* under
every ensemble member (with margin `select_eps`) or lies where the members disagree. The certificate is then h*
exactly: a `Barrier` whose fixed prior is F_c (V/c)^p and whose network f starts constant; Algorithm 1 trains f as a
correction. For a policy that regulates to a segment of equilibria (cartpole-move's `controllers.CartPoleTube`), V
is the tube min_t V(s - t u) around the segment, whose P comes from the segment's point regulator (`shape`'s
`regulator` and `tube_length`). (Regressing f onto h* instead left the fit's errors on the steep boundary: 603
counterexamples at eps 0.01 among 25,345 certified states of cartpole-move's ellipsoid, which 6,000 iterations of
Algorithm 1 did not remove.)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import check_fields, integer
from .._errors import BarraxError
from ..envs import SafetySpec
from .certificate import Barrier, constant_f

F_ZERO = float(np.log(np.e - 1.0))
"""softplus^-1(1): F at which h* = -B_safe."""
CAP = 20.0
"""(V/c)^p is soft-capped at this value (F_c CAP ~ 10.8): beyond, h* ~ -10 - B_safe, flat."""


@dataclass(frozen=True)
class LyapunovConfig:
    """The Lyapunov-shaped initial certificate (module docstring)."""

    power: float = 8.0
    """p of h*: a boundary state whose V shrinks by r per step keeps the margin 1 - softplus(F_c r^p) - B_safe."""
    decay: float = 0.5
    """P's decay rate rho_t = rho + decay (1 - rho), rho the closed loop's spectral radius (in (0, 1))."""
    select_eps: float = 0.1
    """Margin a level must keep on every sampled state (above the pretraining eps: sampling can miss the worst state)."""
    disagreement: float | None = 0.004
    """A level is refused if a state of it has members' means spread (std) beyond this fraction of the box width
    (None: no such check). Why 0.004: docs/design-decisions.md."""
    levels: int = 64
    """Candidate levels c: c_box x ratio^(-k), k < levels, c_box the largest ellipsoid inside the state box."""
    ratio: float = 2**0.25
    """Ratio of consecutive candidate levels (> 1)."""
    samples: int = 20_000
    """States per candidate level (uniform in its ellipsoid)."""

    def validate(self) -> None:
        checks = {
            "power": self.power >= 1,
            "decay": 0 < self.decay < 1,
            "ratio": self.ratio > 1,
            "levels": integer(self.levels),
            "samples": integer(self.samples),
            "disagreement": self.disagreement is None or self.disagreement > 0,
        }
        allowed = {
            "power": ">= 1",
            "decay": "in (0, 1)",
            "ratio": "> 1",
            "levels": "an integer >= 1",
            "samples": "an integer >= 1",
            "disagreement": "None or > 0",
        }
        check_fields(self, "crabs lyapunov", checks, allowed)


class Quadratic(eqx.Module):
    """V(s) = (s - s*)' P (s - s*) about the closed loop's fixed point s*, or, with `half_length` a > 0, the tube
    V(s) = min_{|t| <= a} (s - s* - t u)' P (s - s* - t u) around the segment s* + [-a, a] u (`axis` u, a unit vector);
    called, the potential F(s) = F_c (V(s) / c)^p (soft-capped at F_c `CAP`, so that h stays O(10) far outside);
    `h` is the target h*(s) = 1 - softplus(F(s) - F(s0)) - B_safe(s) (the offset makes F - F(s0) vanish at s0, as in
    a `Barrier`)."""

    P: jax.Array
    centre: jax.Array
    s0: jax.Array
    c: jax.Array
    power: float = eqx.field(static=True)
    margin: Callable = eqx.field(static=True)
    axis: jax.Array | None = None
    half_length: jax.Array | None = None

    def __post_init__(self):
        d = self.centre.shape[0]
        if self.axis is None:
            self.axis = jnp.eye(d, dtype=jnp.float32)[0]
        if self.half_length is None:
            self.half_length = jnp.zeros((), jnp.float32)

    def offset(self, s: jax.Array) -> jax.Array:
        """s - s* - t u with t the P-nearest point of the segment (t = 0 for an ellipsoid)."""
        assert self.axis is not None and self.half_length is not None  # `__post_init__` sets both
        e = s - self.centre
        pu = self.P @ self.axis
        t = jnp.clip(e @ pu / (self.axis @ pu), -self.half_length, self.half_length)
        return e - t * self.axis

    def value(self, s: jax.Array) -> jax.Array:
        e = self.offset(s)
        return e @ self.P @ e

    def __call__(self, s: jax.Array) -> jax.Array:
        x = (self.value(s) / self.c) ** self.power
        return F_ZERO * CAP * jnp.tanh(x / CAP)

    def h(self, s: jax.Array) -> jax.Array:
        return 1.0 - jax.nn.softplus(self(s) - self(self.s0)) - self.margin(s)

    def sample(self, key: jax.Array, n: int, scale: float = 1.0) -> jax.Array:
        """`n` states of {V <= scale^2 c}: uniform in the ellipsoid, shifted along the segment by t ~ U(-a, a) for a
        tube (whose ends are then denser than its middle)."""
        assert self.axis is not None and self.half_length is not None  # `__post_init__` sets both
        k_dir, k_rad, k_t = jax.random.split(key, 3)
        d = self.centre.shape[0]
        z = jax.random.normal(k_dir, (n, d))
        z = z / jnp.linalg.norm(z, axis=1, keepdims=True) * jax.random.uniform(k_rad, (n, 1)) ** (1 / d)
        root = jnp.linalg.cholesky(self.P)  # P = L L', so V(s* + L'^-1 z) = |z|^2
        shift = jax.random.uniform(k_t, (n, 1), minval=-1.0, maxval=1.0) * self.half_length * self.axis
        return self.centre + shift + jax.scipy.linalg.solve_triangular(root.T, z.T, lower=False).T * jnp.sqrt(self.c) * scale

    def log_volume(self) -> float:
        """log of the volume of {V <= c}, up to the dimension's constant (the unit ball's volume): for the ellipsoid
        (d/2) log c - (1/2) log det P; a tube adds 2a times the ellipsoid's shadow along u,
        (omega_{d-1} / omega_d) c^((d-1)/2) sqrt(u'Pu / det P)."""
        assert self.axis is not None and self.half_length is not None  # `__post_init__` sets both
        d = self.centre.shape[0]
        logdet = float(jnp.linalg.slogdet(self.P)[1])
        c, a = float(self.c), float(self.half_length)
        ball = d / 2 * math.log(c) - logdet / 2
        if a <= 0:
            return ball
        ratio = math.exp(math.lgamma(d / 2 + 1) - math.lgamma((d - 1) / 2 + 1)) / math.sqrt(math.pi)
        p_uu = float(self.axis @ self.P @ self.axis)
        shadow = math.log(2 * a * ratio) + (d - 1) / 2 * math.log(c) + 0.5 * math.log(p_uu) - logdet / 2
        return float(np.logaddexp(ball, shadow))


def placeholder(spec: SafetySpec, s0, power: float) -> Quadratic:
    """A `Quadratic` of the right structure (to restore a saved certificate into)."""
    d = spec.dim
    s0 = jnp.asarray(s0, jnp.float32)
    return Quadratic(jnp.eye(d, dtype=jnp.float32), s0, s0, jnp.ones((), jnp.float32), power, spec.margin)


def certificate(barrier: Barrier, target: Quadratic) -> Barrier:
    """`barrier` with `target` as its prior and a constant f (its last layer zeroed): h = h* exactly."""
    return eqx.tree_at(lambda b: b.prior, constant_f(barrier), target, is_leaf=lambda x: x is None)


def fixed_point(step: Callable, s0: jax.Array, iters: int = 20) -> jax.Array:
    """The closed loop's fixed point s* = step(s*) nearest s0, by Newton's method (a cloned policy's small bias at
    s0 moves it: 0.04 m along the cart on cartpole-move, which an ellipsoid about s0 could not contain)."""
    g = lambda s: step(s) - s
    s = s0
    for _ in range(iters):
        s = s - jnp.linalg.solve(jax.jacfwd(g)(s), g(s))
    return s


def lyapunov_matrix(A: np.ndarray, rate: float, Q: np.ndarray) -> np.ndarray:
    """P with (A / rate)' P (A / rate) - P = -Q (so V(A s) <= rate^2 V(s) - rate^2 s'Qs), by the Kronecker form."""
    a = np.asarray(A, np.float64) / rate
    d = a.shape[0]
    vec = np.linalg.solve(np.eye(d * d) - np.kron(a.T, a.T), np.asarray(Q, np.float64).reshape(-1))
    P = vec.reshape(d, d)
    return (P + P.T) / 2


def _closed_loop(system, policy, s):
    return system.successors(s, policy(s))


@eqx.filter_jit
def _level_stats(target: Quadratic, system, policy, key, n: int, eps: float, spread_limit, width):
    """(counterexamples, disagreeing states) among `n` states of the target's ellipsoid."""
    s = target.sample(key, n)
    nxt = jax.vmap(lambda s: _closed_loop(system, policy, s))(s)  # (n, K, d)
    hs = jax.vmap(target.h)(s)
    hn = jnp.min(jax.vmap(jax.vmap(target.h))(nxt), axis=1)
    inside = hs >= 0
    bad = inside & (hn < eps)
    spread = jnp.max(jnp.std(nxt, axis=1) / width, axis=1)
    return jnp.sum(bad), jnp.sum(inside & (spread > spread_limit))


def shape(
    config: LyapunovConfig,
    spec: SafetySpec,
    system,
    policy,
    s0,
    key: jax.Array,
    *,
    regulator: Callable | None = None,
    tube_length: float = 0.0,
) -> tuple[Quadratic, dict]:
    """The target h* for `policy` under `system` (with `dynamics` and `successors`): P, and the largest safe level.

    P and s* come from the closed loop of `regulator` (default: `policy`). With `tube_length` a > 0 (a policy that
    regulates to a segment along the first coordinate, as `controllers.CartPoleTube`, whose `regulator` it then
    takes), tubes of half-lengths a, 3a/4, a/2, a/4 and the ellipsoid are searched and the largest safe one chosen.
    """
    config.validate()
    s0 = jnp.asarray(s0, jnp.float32)
    low, high = np.asarray(spec.box_low, np.float64), np.asarray(spec.box_high, np.float64)
    regulator = policy if regulator is None else regulator
    step = lambda s: system.dynamics(s, regulator(s))
    centre = fixed_point(step, s0)
    residual = float(jnp.max(jnp.abs(step(centre) - centre)))
    if not np.all(np.isfinite(np.asarray(centre))) or residual > 1e-4 or not bool(jnp.all((centre >= low) & (centre <= high))):
        raise BarraxError(
            f"the policy's closed loop has no fixed point near s0 under the model "
            f"(Newton ended at {centre}, residual {residual:.3g})"
        )
    A = np.asarray(jax.jacfwd(step)(centre), np.float64)
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if not rho < 1:
        raise BarraxError(
            f"the policy's closed loop linearised at its fixed point is not stable under the model (spectral radius {rho:.4f})"
        )
    rate = rho + config.decay * (1 - rho)
    Q = np.diag((2 / (high - low)) ** 2)  # the identity in box-scaled coordinates
    P = jnp.asarray(lyapunov_matrix(A, rate, Q), jnp.float32)
    base = Quadratic(P, centre, s0, jnp.ones((), jnp.float32), config.power, spec.margin)
    found, errors = [], []
    tubes = [tube_length * f for f in (1.0, 0.75, 0.5, 0.25)] if tube_length > 0 else []
    for a in [*tubes, 0.0]:
        try:
            target, info = largest_level(
                config, spec, system, policy, dataclasses.replace(base, half_length=jnp.asarray(a, jnp.float32)), key
            )
        except BarraxError as e:
            errors.append(e)
            continue
        found.append((target.log_volume(), a, target, info))
    if not found:
        raise errors[-1]
    _, a, chosen, info = max(found, key=lambda x: x[0])
    return chosen, {"spectral_radius": rho, "rate": rate, "half_length": a, **info}


def largest_level(config: LyapunovConfig, spec: SafetySpec, system, policy, quadratic: Quadratic, key: jax.Array):
    """`quadratic` (its P, centre and tube) at the largest level c of the grid free of sampled counterexamples of `policy`
    under `system` and of disagreeing members, with s0 inside; `(target, {"c", "levels"})`."""
    config.validate()
    low, high = np.asarray(spec.box_low, np.float64), np.asarray(spec.box_high, np.float64)
    centre, P, s0 = np.asarray(quadratic.centre, np.float64), np.asarray(quadratic.P, np.float64), quadratic.s0
    # The largest ellipsoid (around the tube's segment) inside the box: its half-extent along coordinate i is
    # sqrt(c (P^-1)_ii) (plus a |u_i|).
    assert quadratic.axis is not None and quadratic.half_length is not None  # `Quadratic.__post_init__` sets both
    a, u = float(quadratic.half_length), np.abs(np.asarray(quadratic.axis, np.float64))
    room = np.minimum(centre - low, high - centre) - a * u
    if np.any(room <= 0):
        raise BarraxError(f"a tube of half-length {a} around {centre} does not fit in the state box")
    c_box = float(np.min(room**2 / np.diag(np.linalg.inv(P))))
    width = jnp.asarray(high - low, jnp.float32)
    spread_limit = jnp.inf if config.disagreement is None else config.disagreement
    info: dict[str, Any] = {"levels": []}
    chosen = None
    for k in range(config.levels):
        c = c_box * config.ratio ** (-k)
        target = dataclasses.replace(quadratic, c=jnp.asarray(c, jnp.float32), power=config.power)
        bad, far = (
            int(x)
            for x in _level_stats(
                target, system, policy, jax.random.fold_in(key, k), config.samples, config.select_eps, spread_limit, width
            )
        )
        info["levels"].append({"c": c, "counterexamples": bad, "disagreeing": far})
        if bad == 0 and far == 0 and float(target.value(s0)) < c:
            chosen = target
            break
    if chosen is None:
        raise BarraxError(
            f"no level of the closed loop's Lyapunov function is free of counterexamples under the model "
            f"(smallest tried: c = {c:.3g}, {bad} counterexamples, {far} states where the members disagree)"
        )
    info["c"] = float(chosen.c)
    return chosen, info


__all__ = ["LyapunovConfig", "Quadratic", "certificate", "largest_level", "lyapunov_matrix", "placeholder", "shape"]
