"""Apply a per-state function to arrays of states with any leading batch axes."""

import jax
import jax.numpy as jnp


def over_leading_axes(fn):
    """`fn(state) -> out` as `call(states (..., d)) -> (..., *out.shape)`, vmapped over the flattened leading axes."""

    def call(obs):
        flat = obs.reshape(-1, obs.shape[-1])
        return jax.vmap(fn)(flat).reshape(obs.shape[:-1] + jnp.shape(jax.eval_shape(fn, flat[0])))

    return call
