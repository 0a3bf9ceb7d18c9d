"""The transition data a model's `fit` takes: fixed-capacity arrays and a fill size, checked once on the host."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._errors import BarraxError

KEYS = ("obs", "action", "next_obs")


def transitions(data: dict[str, jax.Array], size, obs_dim: int, act_dim: int) -> tuple[dict[str, jax.Array], jax.Array]:
    """`(data restricted to obs/action/next_obs, size as int32)`; clear errors for missing keys, wrong shapes and a
    concrete `size` outside [1, capacity]. A traced `size` (a fit inside the caller's jit) is checked when the
    caller's program runs (`eqx.error_if`, a host callback); the jitted fits themselves hold no check, so that they
    are kept in the persistent compilation cache, which skips programs with host callbacks."""
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise BarraxError(f"data is missing {', '.join(missing)}; it needs obs, action and next_obs")
    capacity = jnp.shape(data["obs"])[0] if jnp.ndim(data["obs"]) else 0
    d, m = obs_dim, act_dim
    expected = {"obs": [(capacity, d)], "next_obs": [(capacity, d)], "action": [(capacity, m)] + [(capacity,)] * (m == 1)}
    for name, shapes in expected.items():
        shape = tuple(jnp.shape(data[name]))
        if shape not in shapes:
            allowed = " or ".join(map(str, shapes))
            raise BarraxError(f"data[{name!r}] has shape {shape}; expected {allowed} (obs_dim={d}, act_dim={m})")
    try:
        n = int(size)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError):
        n = None
    if n is not None and not 1 <= n <= capacity:
        raise BarraxError(f"size must be in [1, {capacity}] (the data's capacity), got {n}")
    size = jnp.asarray(size, jnp.int32)
    if n is None:
        size = eqx.error_if(size, (size < 1) | (size > capacity), f"fit: size must be in [1, {capacity}]")
    return {k: data[k] for k in KEYS}, size
