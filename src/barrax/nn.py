"""Small networks: MLPs with per-layer widths, and a sigmoid head that bounds outputs to an interval."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable] = {"elu": jax.nn.elu, "relu": jax.nn.relu, "tanh": jnp.tanh, "silu": jax.nn.silu}


class MLP(eqx.Module):
    """A multilayer perceptron `in_size -> hidden[0] -> ... -> out_size` on unbatched inputs."""

    layers: tuple[eqx.nn.Linear, ...]
    activation: Callable = eqx.field(static=True)

    def __init__(self, in_size: int, out_size: int, hidden: Sequence[int], activation: str, *, key: jax.Array):
        sizes = [in_size, *hidden, out_size]
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, key=k) for a, b, k in zip(sizes[:-1], sizes[1:], keys))
        self.activation = ACTIVATIONS[activation]

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)


def bounded(raw: jax.Array, low: float, high: float) -> jax.Array:
    """`low + (high - low) * sigmoid(raw)`: the SVF 'bump' bounding of a value head."""
    return low + (high - low) * jax.nn.sigmoid(raw)
