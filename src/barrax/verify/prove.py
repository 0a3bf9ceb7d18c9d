"""Formal proofs of barrier conditions over a state box, by bound propagation and branch and bound.

For a closed loop s' = f(s, pi(s)) with known JAX dynamics, a certificate h and the state box X, the certified
set is C = {s in X : h(s) >= 0}. `prove` shows, for every s in X, the strict conditions

    h(s) < 0  or  ( s is safe  and  f(s, pi(s)) in X  and  h(f(s, pi(s))) > (1 - alpha) h(s) ),

which make C forward invariant and safe (alpha = 1 is CRABS' condition h(s') >= 0; smaller alpha also bounds
the decrease of h). A discrete policy pi = argmax scores(s) is handled per action: action k must satisfy the
conditions wherever it can be the argmax. Each condition is written as one function c_j(s) that must be > 0
(`h(s) < 0 or P` becomes `max(-h(s), P) > 0`) and bounded over boxes with `bounds`; boxes whose lower bounds
are not all positive are split in half along their widest (relative) side. A box is refuted when the exact
conditions fail at a concrete state in it, which `refute` re-checks by direct evaluation.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from .bounds import batched_bounds


@dataclass(frozen=True)
class ClosedLoop:
    """What a proof needs: certificate `h(s)`, dynamics `step(s, a)`, the policy, safety margin and state box.

    Give either `policy(s) -> a` (continuous actions) or `scores(s) -> (n,)` with `actions` (n,), the policy
    being `actions[argmax scores(s)]` (ties go to the first index, as jnp.argmax). `margin(s) > 1` exactly on
    unsafe states (the SafetySpec margin).
    """

    h: Callable
    step: Callable
    margin: Callable
    box_low: tuple[float, ...]
    box_high: tuple[float, ...]
    alpha: float = 1.0
    policy: Callable | None = None
    scores: Callable | None = None
    actions: jax.Array | None = None

    def __post_init__(self):
        if (self.policy is None) == (self.scores is None):
            raise BarraxError("ClosedLoop needs exactly one of policy (continuous) or scores + actions (discrete)")
        if self.scores is not None and self.actions is None:
            raise BarraxError("ClosedLoop with scores needs the actions they index")
        if not 0 < self.alpha <= 1:
            raise BarraxError(f"alpha must be in (0, 1], got {self.alpha}")
        if len(self.box_low) != len(self.box_high) or any(lo >= hi for lo, hi in zip(self.box_low, self.box_high)):
            raise BarraxError(f"bad state box: low {self.box_low}, high {self.box_high}")

    @property
    def dim(self) -> int:
        return len(self.box_low)

    def _branches(self, s):
        """Per candidate action: (next state, a value > 0 where the action cannot be the policy's choice)."""
        if self.policy is not None:
            return [(self.step(s, self.policy(s)), None)]
        assert self.scores is not None and self.actions is not None  # __post_init__: both, without a policy
        sc = self.scores(s)
        out = []
        for k in range(len(self.actions)):
            others = jnp.concatenate([sc[:k], sc[k + 1 :]])
            out.append((self.step(s, self.actions[k]), jnp.max(others) - sc[k]))
        return out

    def conditions(self, s) -> jax.Array:
        """The vector c(s); the proof obligation is c(s) > 0 for every s in the box."""
        low, high = jnp.asarray(self.box_low, jnp.float32), jnp.asarray(self.box_high, jnp.float32)
        h = self.h(s)
        out = [jnp.maximum(-h, 1.0 - self.margin(s))]
        for nxt, not_chosen in self._branches(s):
            parts = [self.h(nxt) - (1 - self.alpha) * h, jnp.min(nxt - low), jnp.min(high - nxt)]
            for p in parts:
                c = jnp.maximum(-h, p)
                out.append(c if not_chosen is None else jnp.maximum(not_chosen, c))
        return jnp.stack(out)

    def violated(self, s) -> jax.Array:
        """Exact check at one state with the actual policy: True when s is a counterexample."""
        low, high = jnp.asarray(self.box_low, jnp.float32), jnp.asarray(self.box_high, jnp.float32)
        h = self.h(s)
        if self.policy is not None:
            a = self.policy(s)
        else:
            assert self.scores is not None and self.actions is not None  # __post_init__: both, without a policy
            a = self.actions[jnp.argmax(self.scores(s))]
        nxt = self.step(s, a)
        bad = (self.margin(s) > 1) | (self.h(nxt) < (1 - self.alpha) * h) | jnp.any(nxt < low) | jnp.any(nxt > high)
        return (h >= 0) & bad


@dataclass
class ProofResult:
    """PROVED, REFUTED (with concrete counterexamples) or UNKNOWN (with the unresolved fraction of the box)."""

    status: str
    boxes: int
    seconds: float
    unresolved_fraction: float
    proved_fraction: float
    counterexamples: list[list[float]] = field(default_factory=list)
    max_depth: int = 0
    alpha: float = 1.0

    def summary(self) -> str:
        if self.status == "PROVED":
            return f"PROVED: {self.boxes:,} boxes checked in {self.seconds:.1f} s (depth {self.max_depth})"
        if self.status == "REFUTED":
            return f"REFUTED: {len(self.counterexamples)} counterexample state(s), e.g. {self.counterexamples[0]}"
        return (
            f"UNKNOWN: {100 * self.unresolved_fraction:.4g} % of the box volume unresolved after {self.seconds:.1f} s "
            f"({self.boxes:,} boxes, {100 * self.proved_fraction:.4g} % proved)"
        )

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "boxes": self.boxes,
            "seconds": self.seconds,
            "unresolved_fraction": self.unresolved_fraction,
            "proved_fraction": self.proved_fraction,
            "counterexamples": self.counterexamples,
            "max_depth": self.max_depth,
            "alpha": self.alpha,
        }


def _checker(loop: ClosedLoop):
    violated = jax.jit(jax.vmap(loop.violated))

    def check(lo, hi):
        b = batched_bounds(loop.conditions, lo, hi)
        return jnp.min(b.lo, axis=1), violated((lo + hi) / 2)

    return check


def refute(loop: ClosedLoop, key: jax.Array, num: int = 100_000) -> np.ndarray:
    """Counterexamples among `num` uniform states of the box, re-checked by direct evaluation (may be empty)."""
    low, high = jnp.asarray(loop.box_low, jnp.float32), jnp.asarray(loop.box_high, jnp.float32)
    s = jax.random.uniform(key, (num, loop.dim), jnp.float32, low, high)
    bad = jax.jit(jax.vmap(loop.violated))(s)
    return np.asarray(s[bad])


def prove(
    loop: ClosedLoop,
    budget: float = 60.0,
    batch: int = 1024,
    key: jax.Array | None = None,
    max_counterexamples: int = 20,
    min_width: float = 1e-6,
    initial_splits: int | None = None,
) -> ProofResult:
    """Branch and bound over the box within `budget` seconds; see the module docstring for the conditions."""
    t0 = time.perf_counter()
    key = jax.random.key(0) if key is None else key
    low, high = np.asarray(loop.box_low, np.float32), np.asarray(loop.box_high, np.float32)
    width0 = high - low
    total = float(np.prod(width0.astype(np.float64)))

    found = refute(loop, key)
    if len(found):
        return _refuted(found, max_counterexamples, 0, t0, loop.alpha)

    # Start from a regular grid of boxes (enough to fill the first batches).
    per_dim = initial_splits or max(1, int(round(batch ** (1 / loop.dim))))
    edges = [np.linspace(lo, hi, per_dim + 1, dtype=np.float32) for lo, hi in zip(low, high)]
    grids = np.meshgrid(*[np.arange(per_dim)] * loop.dim, indexing="ij")
    idx = np.stack([g.ravel() for g in grids], 1)
    stack_lo = np.stack([edges[i][idx[:, i]] for i in range(loop.dim)], 1)
    stack_hi = np.stack([edges[i][idx[:, i] + 1] for i in range(loop.dim)], 1)
    stack_depth = np.zeros(len(stack_lo), np.int32)
    check = _checker(loop)
    boxes, proved_vol, stuck_vol, max_depth = 0, 0.0, 0.0, 0

    while len(stack_lo):
        if time.perf_counter() - t0 > budget:
            break
        n = min(batch, len(stack_lo))
        lo, hi, depth = stack_lo[-n:], stack_hi[-n:], stack_depth[-n:]
        stack_lo, stack_hi, stack_depth = stack_lo[:-n], stack_hi[:-n], stack_depth[:-n]
        pad = batch - n
        lo_b = np.concatenate([lo, np.repeat(lo[:1], pad, 0)]) if pad else lo
        hi_b = np.concatenate([hi, np.repeat(hi[:1], pad, 0)]) if pad else hi
        lower, centre_bad = (np.asarray(x)[:n] for x in check(jnp.asarray(lo_b), jnp.asarray(hi_b)))
        boxes += n
        max_depth = max(max_depth, int(depth.max()))
        if centre_bad.any():
            centres = (lo[centre_bad] + hi[centre_bad]) / 2
            confirmed = centres[np.asarray(jax.vmap(loop.violated)(jnp.asarray(centres)))]
            if len(confirmed):
                return _refuted(confirmed, max_counterexamples, boxes, t0, loop.alpha, max_depth)
        vol = np.prod((hi - lo).astype(np.float64), axis=1)
        ok = lower > 0
        proved_vol += float(vol[ok].sum())
        rel = (hi - lo) / width0
        split = ~ok & (rel.max(axis=1) > min_width)
        stuck_vol += float(vol[~ok & ~split].sum())
        if split.any():
            lo_s, hi_s, d_s = lo[split], hi[split], depth[split]
            axis = np.argmax((hi_s - lo_s) / width0, axis=1)
            rows = np.arange(len(lo_s))
            mid = (lo_s[rows, axis] + hi_s[rows, axis]) / 2
            hi_left, lo_right = hi_s.copy(), lo_s.copy()
            hi_left[rows, axis], lo_right[rows, axis] = mid, mid
            stack_lo = np.concatenate([stack_lo, lo_s, lo_right])
            stack_hi = np.concatenate([stack_hi, hi_left, hi_s])
            stack_depth = np.concatenate([stack_depth, d_s + 1, d_s + 1])

    seconds = time.perf_counter() - t0
    remaining = float(np.prod((stack_hi - stack_lo).astype(np.float64), axis=1).sum()) if len(stack_lo) else 0.0
    unresolved = (remaining + stuck_vol) / total
    status = "PROVED" if unresolved == 0.0 else "UNKNOWN"
    return ProofResult(status, boxes, seconds, unresolved, proved_vol / total, [], max_depth, loop.alpha)


def _refuted(states, cap, boxes, t0, alpha, depth=0) -> ProofResult:
    states = np.asarray(states)[:cap]
    return ProofResult(
        "REFUTED", boxes, time.perf_counter() - t0, math.nan, math.nan, states.astype(float).tolist(), depth, alpha
    )


def prove_run(run, alpha: float | None = None, budget: float = 60.0, refine: bool = False, out=None, log=None):
    """Prove a run's certificate (`run.closed_loop(alpha)`); with `refine`, counterexample-guided refinement:
    while REFUTED and time is left, retrain with the counterexamples (`run.refine`, written to `out`) and retry.

    Returns `(result, run, history)`: the last result, the last run and one row per attempt. `budget` covers
    proving and retraining.
    """
    if not hasattr(run, "closed_loop"):
        raise BarraxError(f"runs of method {run.method!r} have no proof obligation (they need JAX dynamics)")
    if refine and not hasattr(run, "refine"):
        raise BarraxError(f"--refine needs a method that can retrain its certificate; {run.method!r} cannot")
    if refine and out is None:
        raise BarraxError("--refine needs an output directory for the refined run")
    t0 = time.perf_counter()
    history = []
    for attempt in range(10_000):
        loop = run.closed_loop() if alpha is None else run.closed_loop(alpha)
        result = prove(loop, budget=max(budget - (time.perf_counter() - t0), 1.0), key=jax.random.key(attempt))
        history.append({"attempt": attempt, "run": str(getattr(run, "run_dir", "")), **result.to_dict()})
        if log:
            log(attempt, result)
        if result.status != "REFUTED" or not refine or time.perf_counter() - t0 >= budget:
            break
        extra = np.concatenate(
            [
                np.asarray(result.counterexamples, np.float32).reshape(-1, loop.dim),
                refute(loop, jax.random.key(10_000 + attempt), 400_000)[:500],
            ]
        )
        run = run.refine(extra, out, overwrite=True)
    return result, run, history
