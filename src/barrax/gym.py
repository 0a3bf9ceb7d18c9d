"""Gymnasium entry points: `barrax.gym.make(env_id)` and `SafetyWrapper` for your own gymnasium env."""

from __future__ import annotations

import gymnasium

from .envs import GymSystem, JaxGymEnv, SafetyWrapper
from .envs import make as _make


def make(env_id: str, **kwargs) -> gymnasium.Env:
    """A `gymnasium.Env` for any barrax system, with `info["unsafe"]` and `info["cost"]` on every step."""
    system = _make(env_id)
    if isinstance(system, GymSystem):
        return system.make_gym(**kwargs)
    if kwargs:
        raise TypeError(f"{env_id} takes no keyword arguments, got {sorted(kwargs)}")
    return JaxGymEnv(system)


__all__ = ["JaxGymEnv", "SafetyWrapper", "make"]
