"""Margins (CRABS' B_safe): the interval barrier (0 at the centre of a safe interval, 1 on its boundary, > 1 outside)
and the box-obstacle margin (> 1 on an unsafe box, 1 on its boundary, decaying to 0 away from it)."""

import jax.numpy as jnp

EPS = 0.01
_B_MAX = -jnp.log(EPS * (2 + EPS) / (1 + EPS) ** 2)  # ~3.927, so that B = 1 on the boundary
_SLOPE = 2 / (EPS * (2 + EPS))  # ~99.5: the outside branch continues with this slope


def interval_barrier(x, low: float, high: float):
    """B_safe of `x` for the safe interval [low, high] (CRABS `interval_barrier`, eps = 0.01).

    The inside branch is clipped to [0, 1] and the outside branch is computed from `|x| - bound`, so that
    `B > 1` holds exactly (in floating point) when `x` is outside the closed interval.
    """
    centre, half = (high + low) / 2, (high - low) / 2
    d = jnp.abs(x - centre)
    u = d / half
    u_in = jnp.minimum(u, 1.0)  # the inside branch only: no log of a negative number (a NaN) where it is not selected
    inside = -jnp.log((1 + u_in + EPS) * (1 - u_in + EPS) / (1 + EPS) ** 2) / _B_MAX
    outside = 1 + _SLOPE * (d - half) / half
    is_out = d > half
    return jnp.where(is_out, jnp.maximum(outside, jnp.nextafter(jnp.float32(1), 2)), jnp.clip(inside, 0.0, 1.0))


def in_box(x, low, high):
    """Whether the float32 vector `x` lies in the closed box [low, high] (every coordinate; last axis)."""
    x = jnp.asarray(x, jnp.float32)
    return jnp.all((x >= jnp.asarray(low, jnp.float32)) & (x <= jnp.asarray(high, jnp.float32)), axis=-1)


def box_obstacle_margin(x, low, high):
    """A margin for an unsafe box (an obstacle inside the state space): > 1 exactly on the closed box [low, high],
    1 on its boundary, < 1 outside, decaying to 0 away from the box.

    Lengths are in half-widths of the box, per coordinate (as in `interval_barrier`). Outside, m = exp(-d) with d the
    (scaled) Euclidean distance to the box, which is C^1 off the box; inside, m = 1 + 99.5 * depth, the interval
    barrier's unsafe slope, with depth the distance to the nearest face (1 at the centre). Both are computed from
    `x - low` and `high - x`, exact near the faces, and the branch is chosen by `in_box`, the comparison a system's
    `is_unsafe` should use; each branch is clamped to its side of 1, so `m > 1` holds exactly (in floating point) on
    the closed box. The boundary is unsafe, so m there is the float32 just above 1; from outside, m tends to 1.
    Gradients are finite everywhere.
    """
    x = jnp.asarray(x, jnp.float32)
    lo, hi = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    half = (hi - lo) / 2
    below, above = x - lo, hi - x  # both >= 0 on the box
    sq = jnp.sum((jnp.maximum(-jnp.minimum(below, above), 0) / half) ** 2, axis=-1)
    off = sq > 0
    dist = jnp.where(off, jnp.sqrt(jnp.where(off, sq, 1.0)), 0.0)  # no NaN gradient of sqrt at 0
    outside = jnp.minimum(jnp.exp(-dist), 1.0)
    depth = jnp.min(jnp.minimum(below, above) / half, axis=-1)
    inside = jnp.maximum(1 + _SLOPE * depth, jnp.nextafter(jnp.float32(1), 2))
    return jnp.where(in_box(x, lo, hi), inside, outside)
