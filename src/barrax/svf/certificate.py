"""The SVF certificate: h(s) = max_a Q(s, a) - R, with R = threshold_fraction / (1 - gamma) (default 1/2)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..envs import Discrete
from ..filters import ValueThresholdFilter
from ..rl import QNetwork


class ValueCertificate(eqx.Module):
    """h(obs) = max_a Q(obs, a) - R; h >= 0 is the certified-safe side (the paper's sign and scale)."""

    q: QNetwork
    threshold: float | jax.Array

    def __call__(self, obs: Float[Array, " obs"]) -> Float[Array, ""]:
        return self.q.value(obs) - self.threshold

    def filter(self) -> ValueThresholdFilter:
        """The paper's filter: take the nominal action unless Q(s, a_nominal) < R, then argmax_a Q (fail-closed: an
        index outside 0 .. n-1, a NaN observation or value is an intervention)."""
        space = Discrete(self.q.num_actions)
        return ValueThresholdFilter(self.q, jnp.asarray(self.threshold, jnp.float32), space)  # an array: no recompile per R


def default_threshold(gamma: float, fraction: float = 0.5) -> float:
    """R = fraction / (1 - gamma); the paper's default fraction is 1/2."""
    return fraction / (1.0 - gamma)
