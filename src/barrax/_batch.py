"""Apply a per-state function to arrays of states with any leading batch axes."""

import jax


def over_leading_axes(fn):
    """`fn(state) -> out` as `call(states (..., d)) -> (..., *out.shape)`, vmapped over the flattened leading axes."""

    def call(obs):
        flat = obs.reshape(-1, obs.shape[-1])
        out = jax.eval_shape(fn, jax.ShapeDtypeStruct(flat.shape[1:], flat.dtype))  # also for an empty batch
        return jax.vmap(fn)(flat).reshape(obs.shape[:-1] + out.shape)

    return call
