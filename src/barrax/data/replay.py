"""A functional circular replay buffer that lives on the device and is filled and sampled inside `lax.scan`."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Replay(NamedTuple):
    """Transitions `data` (a dict of arrays with leading axis `capacity`), the write position and the fill size."""

    data: dict[str, jax.Array]
    pos: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return next(iter(self.data.values())).shape[0]


def empty(capacity: int, example: dict[str, jax.Array]) -> Replay:
    """An empty buffer for transitions shaped like `example` (one unbatched transition)."""
    data = {k: jnp.zeros((capacity, *jnp.shape(v)), jnp.asarray(v).dtype) for k, v in example.items()}
    return Replay(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add_batch(buffer: Replay, batch: dict[str, jax.Array]) -> Replay:
    """Write `n` transitions at the write position; `capacity` must be a multiple of `n` (no wrap inside a batch)."""
    n = next(iter(batch.values())).shape[0]
    data = {
        k: jax.lax.dynamic_update_slice_in_dim(buffer.data[k], batch[k].astype(buffer.data[k].dtype), buffer.pos, 0)
        for k in buffer.data
    }
    cap = buffer.capacity
    return Replay(data, (buffer.pos + n) % cap, jnp.minimum(buffer.size + n, cap))


@jax.jit
def add_where(buffer: Replay, batch: dict[str, jax.Array], keep: jax.Array) -> Replay:
    """Write, in order, the rows of `batch` (leading axis `n`) where `keep` (shape (n,)) holds, at the write position,
    wrapping around. Why: episodes padded to a horizon add only the steps actually taken. More than `capacity` kept
    rows in one call: which of the rows that share a slot stays is unspecified."""
    keep = keep.astype(bool)
    cap = buffer.capacity
    slot = jnp.where(keep, (buffer.pos + jnp.cumsum(keep) - 1) % cap, cap)  # cap: out of range, dropped
    data = {k: v.at[slot].set(batch[k].astype(v.dtype), mode="drop") for k, v in buffer.data.items()}
    n = jnp.sum(keep).astype(jnp.int32)
    return Replay(data, (buffer.pos + n) % cap, jnp.minimum(buffer.size + n, cap))


def sample(buffer: Replay, key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
    """`batch_size` transitions drawn uniformly, with replacement, from the filled part."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return {k: v[idx] for k, v in buffer.data.items()}
