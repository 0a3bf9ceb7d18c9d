"""Lagrange multipliers for one constraint J_c <= d, as pure functions of a small NamedTuple state.

Two updates, both called once per rollout with the rollout's measured J_c:

- `gradient`: projected gradient ascent on the dual, lambda <- clip(lambda + lr (J_c - d), 0, upper) (OmniSafe's
  `Lagrange`, `omnisafe/common/lagrange.py`, with plain steps instead of its default Adam on lambda; FOCOPS' nu
  update, Zhang et al. 2020, is this with upper = nu_max).
- `pid`: the PID Lagrangian of Stooke, Achiam and Abbeel 2020 (OmniSafe's `PIDLagrangian`,
  `omnisafe/common/pid_lagrange.py`): an integral term, an EMA-smoothed proportional term and a derivative term on
  the EMA of the cost against its value `d_delay` updates earlier.

`init(config)` gives the state, `update(config, state, jc, cost_limit)` the next one, `value(state)` the
multiplier to use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._config import check_fields, integer

METHODS = ("gradient", "pid")


@dataclass(frozen=True)
class LagrangeConfig:
    """How the multiplier of J_c <= d moves (source: OmniSafe `configs/on-policy/PPOLag.yaml` `lagrange_cfgs` for
    the gradient form, `CPPOPID.yaml` for the PID gains; the brief's plain ascent from 0 instead of Adam from 0.001)."""

    method: str = "gradient"
    """`gradient` (projected ascent) or `pid` (Stooke et al. 2020)."""
    init: float = 0.0
    """The initial multiplier (for `pid`: the initial integral term, OmniSafe's `lagrangian_multiplier_init`)."""
    lr: float = 0.035
    """`gradient`: the ascent step size on lambda (OmniSafe's `lambda_lr`)."""
    upper: float | None = None
    """`gradient`: the upper bound of lambda (None: unbounded; FOCOPS' nu_max)."""
    kp: float = 0.1
    """`pid`: the proportional gain (OmniSafe `pid_kp`)."""
    ki: float = 0.01
    """`pid`: the integral gain (OmniSafe `pid_ki`)."""
    kd: float = 0.01
    """`pid`: the derivative gain (OmniSafe `pid_kd`)."""
    d_delay: int = 10
    """`pid`: the derivative compares the cost EMA with its value this many updates earlier (OmniSafe `pid_d_delay`)."""
    p_ema: float = 0.95
    """`pid`: the EMA factor of the proportional error (OmniSafe `pid_delta_p_ema_alpha`)."""
    d_ema: float = 0.95
    """`pid`: the EMA factor of the cost in the derivative term (OmniSafe `pid_delta_d_ema_alpha`)."""
    sum_norm: bool = True
    """`pid`: the multiplier is used as (A_r - lambda A_c) / (1 + lambda), so it is not capped (OmniSafe `sum_norm`)."""
    diff_norm: bool = False
    """`pid`: the multiplier is used as (1 - lambda) A_r - lambda A_c: integral and output capped at 1 (OmniSafe)."""
    penalty_max: float = 100.0
    """`pid`: the output cap when neither norm is used (OmniSafe `penalty_max`)."""

    def validate(self, what: str = "Lagrange") -> None:
        """Raises BarraxError naming the first bad field and what is allowed."""
        checks = {
            "method": self.method in METHODS,
            "init": self.init >= 0,
            "lr": self.lr >= 0,
            "upper": self.upper is None or self.upper >= self.init,
            "kp": self.kp >= 0,
            "ki": self.ki >= 0,
            "kd": self.kd >= 0,
            "d_delay": integer(self.d_delay),
            "p_ema": 0 <= self.p_ema < 1,
            "d_ema": 0 <= self.d_ema < 1,
            "penalty_max": self.penalty_max > 0,
        }
        allowed = {
            "method": ", ".join(METHODS),
            "init": ">= 0",
            "lr": ">= 0",
            "upper": f"None or >= init ({self.init})",
            "kp": ">= 0",
            "ki": ">= 0",
            "kd": ">= 0",
            "d_delay": "an integer >= 1",
            "p_ema": "in [0, 1)",
            "d_ema": "in [0, 1)",
        }
        check_fields(self, what, checks, allowed)


class LagrangeState(NamedTuple):
    """The gradient form's state: the multiplier."""

    multiplier: jax.Array


class PIDState(NamedTuple):
    """The PID form's state (OmniSafe's `PIDLagrangian` fields): the output multiplier, the integral term, the EMA of
    the error, the EMA of the cost, a ring of the last `d_delay` cost EMAs and how many were appended."""

    multiplier: jax.Array
    integral: jax.Array
    delta_p: jax.Array
    cost_d: jax.Array
    cost_ds: jax.Array
    appended: jax.Array


def init(config: LagrangeConfig) -> LagrangeState | PIDState:
    """The state before the first update: multiplier `init` (`gradient`) or 0 with integral `init` (`pid`)."""
    f = jnp.float32
    if config.method == "gradient":
        return LagrangeState(jnp.asarray(config.init, f))
    zero = jnp.zeros((), f)
    # OmniSafe's deque(maxlen=d_delay) starts as [0.0]: one element appended
    return PIDState(zero, jnp.asarray(config.init, f), zero, zero, jnp.zeros((config.d_delay,), f), jnp.ones((), jnp.int32))


def value(state: LagrangeState | PIDState) -> jax.Array:
    """The multiplier to weigh the cost with."""
    return state.multiplier


def update(config: LagrangeConfig, state: LagrangeState | PIDState, jc: jax.Array, cost_limit: float):
    """The state after one update with the measured constraint value `jc` (a scalar) against the limit `cost_limit`.

    `gradient`: lambda <- clip(lambda + lr (jc - cost_limit), 0, upper). `pid`: OmniSafe's `pid_update`, step by step.
    Pure and jittable; the state's type is the method's (`init`)."""
    jc = jnp.asarray(jc, jnp.float32)
    delta = jc - cost_limit
    if isinstance(state, LagrangeState):
        lam = jnp.maximum(state.multiplier + config.lr * delta, 0.0)
        if config.upper is not None:
            lam = jnp.minimum(lam, config.upper)
        return LagrangeState(lam)
    integral = jnp.maximum(0.0, state.integral + delta * config.ki)
    if config.diff_norm:
        integral = jnp.clip(integral, 0.0, 1.0)
    delta_p = config.p_ema * state.delta_p + (1 - config.p_ema) * delta
    cost_d = config.d_ema * state.cost_d + (1 - config.d_ema) * jc
    d = config.d_delay
    oldest = jnp.where(state.appended <= d, 0, state.appended % d)
    derivative = jnp.maximum(0.0, cost_d - state.cost_ds[oldest])
    out = jnp.maximum(0.0, config.kp * delta_p + integral + config.kd * derivative)
    if config.diff_norm:
        out = jnp.minimum(out, 1.0)
    if not (config.diff_norm or config.sum_norm):
        out = jnp.minimum(out, config.penalty_max)
    cost_ds = state.cost_ds.at[state.appended % d].set(cost_d)
    return PIDState(out, integral, delta_p, cost_d, cost_ds, state.appended + 1)
