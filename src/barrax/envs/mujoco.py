"""Black-box safe systems (`GymSystem`: a gymnasium env and an unsafe predicate on its observations), and the shipped
MuJoCo v5 ones, `hopper` and `walker2d` (falling predicates)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium
import jax.numpy as jnp
import numpy as np

from ._gym import SafetyWrapper
from ._spaces import Box


def _xp(obs):
    """numpy for host arrays (the per-step check in gymnasium loops stays cheap), jax.numpy otherwise."""
    return (np, np.asarray(obs)) if isinstance(obs, np.ndarray | list | tuple) else (jnp, jnp.asarray(obs))


def hopper_unsafe(obs):
    """Hopper falls unless height > 0.7, |angle| < 0.2 and every other |obs| < 100 (rl-cbf-2's predicate)."""
    xp, obs = _xp(obs)
    safe = (obs[..., 0] > 0.7) & (xp.abs(obs[..., 1]) < 0.2) & xp.all(xp.abs(obs[..., 2:]) < 100, axis=-1)
    return ~safe


def walker2d_unsafe(obs):
    """Walker2d falls unless 0.8 < height < 2.0 and |angle| < 1 (rl-cbf-2's predicate)."""
    xp, obs = _xp(obs)
    safe = (obs[..., 0] > 0.8) & (obs[..., 0] < 2.0) & (xp.abs(obs[..., 1]) < 1.0)
    return ~safe


@dataclass(frozen=True)
class GymSpec:
    """What methods read of a `GymSystem`, under the names a `SafeEnv`'s `SafetySpec` uses: the horizon, dt, the
    unsafe predicate on observations and the observation coordinates' names (`dim` of them)."""

    horizon: int
    dt: float
    is_unsafe: Callable
    state_names: tuple[str, ...]

    @property
    def dim(self) -> int:
        return len(self.state_names)


@dataclass(frozen=True)
class GymSystem:
    """A black-box safe system: a gymnasium env and a safety predicate on its observations.

    Learners and evaluation only see transitions; there are no known dynamics. `make_gym()` returns the
    gymnasium env, cut at `horizon` steps, with the predicate as its termination (`SafetyWrapper`).

    `is_unsafe` maps one observation (obs_dim,) to a bool, and a batch (N, obs_dim) to (N,) bools, on numpy or JAX
    arrays (`barrax check-env` checks both on numpy ones). A user's system is one of these returned by a factory (an import path
    `file.py:make` names it); `examples/gym_pendulum.py` is one.
    """

    id: str
    gym_id: str
    is_unsafe: Callable
    horizon: int
    dt: float
    obs_dim: int
    action_dim: int
    unsafe_set: str
    description: str = ""
    gym_kwargs: tuple[tuple[str, Any], ...] = ()
    """`gymnasium.make` keyword arguments, as (name, value) pairs (e.g. to switch off gymnasium's own termination)."""
    wrap: Callable[[gymnasium.Env], gymnasium.Env] | None = None
    """Applied inside the `SafetyWrapper`, e.g. for a task's reward or to drop a termination `gym_kwargs` can't."""
    action_high: float = 1.0
    initial_set: str = "reset (noise 5e-3)"
    reset_options: tuple[tuple[str, Any], ...] = ()
    """`reset(options=...)` of every episode, as (name, value) pairs, under any options the caller passes: the start
    distribution where the env takes one as options (Pendulum-v1's `x_init`, `y_init`)."""
    state_names: tuple[str, ...] = ()
    """Names of the observation's coordinates (default `obs[0]`, `obs[1]`, ...), for messages and reports."""

    @property
    def action_space(self) -> Box:
        """The actuators' box, [-action_high, action_high]^action_dim."""
        return Box((-self.action_high,) * self.action_dim, (self.action_high,) * self.action_dim)

    @property
    def spec(self) -> GymSpec:
        """The horizon, dt, predicate and observation names, as a `SafeEnv`'s `spec` names them."""
        names = tuple(self.state_names) or tuple(f"obs[{i}]" for i in range(self.obs_dim))
        return GymSpec(self.horizon, self.dt, self.is_unsafe, names)

    def make_gym(self, **kwargs) -> gymnasium.Env:
        """A new gymnasium env of the system (`kwargs` override `gym_kwargs`)."""
        env = gymnasium.make(self.gym_id, max_episode_steps=self.horizon, **{**dict(self.gym_kwargs), **kwargs})
        return SafetyWrapper(self.wrap(env) if self.wrap else env, self.is_unsafe, reset_options=dict(self.reset_options))

    def summary(self) -> dict[str, str]:
        return {
            "id": self.id,
            "kind": "gymnasium (black box)",
            "state": f"{self.obs_dim}: {self.gym_id} observation",
            "actions": f"Box([{-self.action_high:g}, {self.action_high:g}]^{self.action_dim})",
            "horizon": str(self.horizon),
            "dt": f"{self.dt:g} s",
            "initial set": f"{self.gym_id} {self.initial_set}",
            "unsafe set": self.unsafe_set,
            "reward": self.description or f"{self.gym_id}'s",
        }


_NO_TERMINATION = (("terminate_when_unhealthy", False),)
"""MuJoCo locomotion: gymnasium's own "unhealthy" termination off, so that the predicate alone ends an episode."""

HOPPER = GymSystem(
    id="hopper",
    gym_id="Hopper-v5",
    is_unsafe=hopper_unsafe,
    horizon=1000,
    dt=0.008,
    obs_dim=11,
    action_dim=3,
    unsafe_set="not(height > 0.7, |angle| < 0.2, |obs[2:]| < 100)",
    gym_kwargs=_NO_TERMINATION,
)
WALKER2D = GymSystem(
    id="walker2d",
    gym_id="Walker2d-v5",
    is_unsafe=walker2d_unsafe,
    horizon=1000,
    dt=0.008,
    obs_dim=17,
    action_dim=6,
    unsafe_set="not(0.8 < height < 2.0, |angle| < 1)",
    gym_kwargs=_NO_TERMINATION,
)
