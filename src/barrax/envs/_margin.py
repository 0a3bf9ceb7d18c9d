"""The CRABS interval barrier B_safe: 0 at the centre of a safe interval, 1 on its boundary, > 1 outside."""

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
    inside = -jnp.log((1 + u + EPS) * (1 - u + EPS) / (1 + EPS) ** 2) / _B_MAX
    outside = 1 + _SLOPE * (d - half) / half
    is_out = d > half
    return jnp.where(is_out, jnp.maximum(outside, jnp.nextafter(jnp.float32(1), 2)), jnp.clip(inside, 0.0, 1.0))
