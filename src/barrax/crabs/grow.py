"""A larger candidate of a learned certificate, for Algorithm 1 to accept between epochs (Section 4.2's growing C_h).

Algorithm 1 moves h only on counterexamples, so a certificate with a margin on its boundary never grows by itself.
`scaled(h, a)` scales the network's output, r_a = a r in h = 1 - softplus(r(s) - r(s0)) - B_safe (0 < a < 1): where
r(s) > r(s0), the boundary and beyond, softplus falls and h rises, so C_h grows outwards along the level sets of r,
towards the handcrafted set {B_safe <= 1 - log 2} at a = 0. (Where r(s) < r(s0), h falls towards 1 - log 2 - B_safe,
so such a state leaves C_h only if B_safe > 1 - log 2 there.) `largest_scale` takes the smallest a of a geometric
grid whose certified set holds no sampled counterexample of the policy under every ensemble member: the counterpart
of `lyapunov.largest_level` for certificates without a Lyapunov prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import check_fields, integer
from .._errors import BarraxError
from . import adversarial
from .certificate import Barrier
from .certify import state_box


@dataclass(frozen=True)
class GrowConfig:
    """The scale search of `largest_scale`."""

    select_eps: float = 0.01
    """Margin every sampled certified state's successors must keep (that of Algorithm 1's epochs, which then searches
    the candidate with its chains and audit)."""
    ratio: float = 2**0.125
    """Ratio of consecutive candidate scales a = ratio^-k (> 1). Why this default: docs/design-decisions.md."""
    levels: int = 32
    """Candidate scales, k = 1 .. levels (the smallest, 2^-4 at the default ratio, is tried first)."""
    samples: int = 20_000
    """Uniform states of the candidate's certified set's bounding box checked per scale."""

    def validate(self) -> None:
        checks = {
            "ratio": self.ratio > 1,
            "levels": integer(self.levels),
            "samples": integer(self.samples),
            "select_eps": self.select_eps >= 0,
        }
        allowed = {"ratio": "> 1", "levels": "an integer >= 1", "samples": "an integer >= 1", "select_eps": ">= 0"}
        check_fields(self, "crabs grow", checks, allowed)


def scaled(h: Barrier, a: float) -> Barrier:
    """`h` with its network's output scaled by `a` (its last layer's weight and bias): f(s) - f(s0) becomes a times
    as large. h must have no prior (a Lyapunov prior is grown by `lyapunov.largest_level`)."""
    if h.prior is not None:
        raise BarraxError("grow.scaled takes a certificate without a prior; grow a Lyapunov one by its level")
    last = h.f.layers[-1]
    assert last.bias is not None  # `MLP` builds its layers with biases
    return eqx.tree_at(lambda b: (b.f.layers[-1].weight, b.f.layers[-1].bias), h, (last.weight * a, last.bias * a))


@eqx.filter_jit
def _stats(h, model, policy, key, low, high, extra, n: int, eps):
    """(counterexamples, certified states) among `n` uniform states of C_h's bounding box (located from `n` box states,
    `extra` and s0) and `extra`."""
    k_box, k_s = jax.random.split(key)
    lo, hi = state_box(h, k_box, low, high, extra, n, 1.0)
    s = jnp.concatenate([jax.random.uniform(k_s, (n, low.shape[0]), jnp.float32, lo, hi), extra])
    mask, _ = adversarial.counterexamples(h, model, policy, s, eps)
    return jnp.sum(mask), jnp.sum(jax.vmap(h)(s) >= 0)


def certified_share(h, key, low, high, n: int = 100_000) -> float:
    """Share of `n` uniform states of [low, high] that h certifies."""
    return float(jnp.mean(jax.vmap(h)(jax.random.uniform(key, (n, low.shape[0]), jnp.float32, low, high)) >= 0))


def largest_scale(config: GrowConfig, h: Barrier, model, policy, key, low, high, extra) -> tuple[Barrier | None, dict]:
    """`(scaled(h, a) or None, info)`: a the smallest of ratio^-k, k = levels .. 1, at which no sampled certified state
    (`_stats`, with the states `extra` (m, d), e.g. the chains) is a counterexample of `policy` under `model` at
    `select_eps`; None if none is. info: "scale", "log_growth" (log of the candidate's certified share of the box over
    h's, on the same states) and per scale its counterexamples."""
    config.validate()
    k_share, k_stats = jax.random.split(key)
    info = {"scale": None, "log_growth": None, "scales": []}
    for k in range(config.levels, 0, -1):
        a = config.ratio ** (-k)
        candidate = scaled(h, a)
        key_k, n, eps = jax.random.fold_in(k_stats, k), config.samples, config.select_eps
        bad, inside = (int(x) for x in _stats(candidate, model, policy, key_k, low, high, extra, n, eps))
        info["scales"].append({"scale": a, "counterexamples": bad, "certified": inside})
        if bad == 0 and inside > 0:
            old, new = certified_share(h, k_share, low, high), certified_share(candidate, k_share, low, high)
            info.update(scale=a, log_growth=float(np.log(max(new, 1e-12) / max(old, 1e-12))))
            return candidate, info
    return None, info


__all__ = ["GrowConfig", "certified_share", "largest_scale", "scaled"]
