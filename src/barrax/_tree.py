"""Selecting between two pytrees of the same structure inside jitted code."""

import equinox as eqx
import jax
import jax.numpy as jnp


def where(cond: jax.Array, new, old):
    """`new` where the scalar `cond` holds, else `old`, array leaf by array leaf (other leaves come from `new`)."""
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b) if eqx.is_array(a) else a, new, old)
