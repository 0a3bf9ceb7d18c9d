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
correction. (Regressing f onto h* instead left the fit's errors on the steep boundary: 603 counterexamples at eps 0.01
among 25,345 certified states of cartpole-move's ellipsoid, which 6,000 iterations of Algorithm 1 did not remove.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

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
    (None: no such check). Measured on cartpole-move's initial certificate (seed 0, quick): 0.002 gives half-extents
    0.085 m and 0.109 rad, 0.004 gives 0.110 m and 0.142 rad, and both certificates are sound on the true dynamics
    with the margin: no certified state among 33k sampled has a true successor with h < 0.01."""
    levels: int = 64
    """Candidate levels c: c_box x ratio^(-k), k < levels, c_box the largest ellipsoid inside the state box."""
    ratio: float = 2**0.25
    """Ratio of consecutive candidate levels (> 1)."""
    samples: int = 20_000
    """States per candidate level (uniform in its ellipsoid)."""

    def validate(self) -> None:
        if self.power < 1:
            raise BarraxError(f"lyapunov.power must be >= 1, got {self.power}")
        if not 0 < self.decay < 1:
            raise BarraxError(f"lyapunov.decay must be in (0, 1), got {self.decay}")
        if not self.ratio > 1:
            raise BarraxError(f"lyapunov.ratio must be > 1, got {self.ratio}")
        for name in ("levels", "samples"):
            if getattr(self, name) <= 0:
                raise BarraxError(f"lyapunov.{name} must be positive, got {getattr(self, name)}")
        if self.disagreement is not None and self.disagreement <= 0:
            raise BarraxError(f"lyapunov.disagreement must be positive or None, got {self.disagreement}")


class Quadratic(eqx.Module):
    """V(s) = (s - s*)' P (s - s*) about the closed loop's fixed point s*; called, the potential
    F(s) = F_c (V(s) / c)^p (soft-capped at F_c `CAP`, so that h stays O(10) far outside); `h` is the target
    h*(s) = 1 - softplus(F(s) - F(s0)) - B_safe(s) (the offset makes F - F(s0) vanish at s0, as in a `Barrier`)."""

    P: jax.Array
    centre: jax.Array
    s0: jax.Array
    c: jax.Array
    power: float = eqx.field(static=True)
    margin: Callable = eqx.field(static=True)

    def value(self, s: jax.Array) -> jax.Array:
        e = s - self.centre
        return e @ self.P @ e

    def __call__(self, s: jax.Array) -> jax.Array:
        x = (self.value(s) / self.c) ** self.power
        return F_ZERO * CAP * jnp.tanh(x / CAP)

    def h(self, s: jax.Array) -> jax.Array:
        return 1.0 - jax.nn.softplus(self(s) - self(self.s0)) - self.margin(s)

    def sample(self, key: jax.Array, n: int, scale: float = 1.0) -> jax.Array:
        """`n` states uniform in the ellipsoid {V <= scale^2 c}."""
        k_dir, k_rad = jax.random.split(key)
        d = self.centre.shape[0]
        z = jax.random.normal(k_dir, (n, d))
        z = z / jnp.linalg.norm(z, axis=1, keepdims=True) * jax.random.uniform(k_rad, (n, 1)) ** (1 / d)
        root = jnp.linalg.cholesky(self.P)  # P = L L', so V(s* + L'^-1 z) = |z|^2
        return self.centre + jax.scipy.linalg.solve_triangular(root.T, z.T, lower=False).T * jnp.sqrt(self.c) * scale

    def log_volume(self) -> float:
        """log of the ellipsoid {V <= c}'s volume, up to the dimension's constant: (d/2) log c - (1/2) log det P."""
        d = self.centre.shape[0]
        return float(d / 2 * jnp.log(self.c) - jnp.linalg.slogdet(self.P)[1] / 2)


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


def shape(config: LyapunovConfig, spec: SafetySpec, system, policy, s0, key: jax.Array) -> tuple[Quadratic, dict]:
    """The target h* for `policy` under `system` (with `dynamics` and `successors`): P, and the largest safe level."""
    config.validate()
    s0 = jnp.asarray(s0, jnp.float32)
    low, high = np.asarray(spec.box_low, np.float64), np.asarray(spec.box_high, np.float64)
    step = lambda s: system.dynamics(s, policy(s))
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
    chosen, info = largest_level(config, spec, system, policy, base, key)
    return chosen, {"spectral_radius": rho, "rate": rate, **info}


def largest_level(config: LyapunovConfig, spec: SafetySpec, system, policy, quadratic: Quadratic, key: jax.Array):
    """`quadratic` (its P and centre) at the largest level c of the grid free of sampled counterexamples of `policy`
    under `system` and of disagreeing members, with s0 inside; `(target, {"c", "levels"})`."""
    config.validate()
    low, high = np.asarray(spec.box_low, np.float64), np.asarray(spec.box_high, np.float64)
    centre, P, s0 = np.asarray(quadratic.centre, np.float64), np.asarray(quadratic.P, np.float64), quadratic.s0
    # The largest ellipsoid inside the box: its half-extent along coordinate i is sqrt(c (P^-1)_ii).
    room = np.minimum(centre - low, high - centre)
    c_box = float(np.min(room**2 / np.diag(np.linalg.inv(P))))
    width = jnp.asarray(high - low, jnp.float32)
    spread_limit = jnp.inf if config.disagreement is None else config.disagreement
    info = {"levels": []}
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
