"""Gymnasium adapters: any JAX `SafeEnv` as a `gymnasium.Env`, and a safety predicate on any gymnasium env."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import jax
import numpy as np

from ._base import SafeEnv
from ._spaces import Discrete


class SafetyWrapper(gymnasium.Wrapper):
    """Adds `info["unsafe"]` and `info["cost"]` from a predicate on observations; ends the episode on a violation.

    The reset observation is checked too (`info["unsafe"]` of `reset`; `barrax check-env` requires it False).
    `reset_options` are passed to every `reset`, under the caller's own `options`.
    """

    def __init__(
        self,
        env: gymnasium.Env,
        is_unsafe: Callable[[Any], Any],
        terminate: bool = True,
        reset_options: dict[str, Any] | None = None,
    ):
        super().__init__(env)
        self.is_unsafe = is_unsafe
        self.terminate = terminate
        self.reset_options = dict(reset_options or {})

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        merged = {**self.reset_options, **(options or {})}
        obs, info = self.env.reset(seed=seed, options=merged or None)
        info = dict(info, unsafe=bool(self.is_unsafe(obs)), cost=0.0)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        unsafe = bool(self.is_unsafe(obs))
        info = dict(info, unsafe=unsafe, cost=float(unsafe))
        if self.terminate and unsafe:
            terminated, truncated = True, False
        return obs, reward, terminated, truncated, info


class JaxGymEnv(gymnasium.Env):
    """A functional `SafeEnv` behind the gymnasium API; `info` carries `unsafe` and `cost`.

    Termination is the env's own (a violation), truncation its horizon. Steps are jitted once per env.
    """

    metadata = {"render_modes": []}

    def __init__(self, env: SafeEnv):
        self.env = env
        self.action_space = env.action_space.to_gym()
        self.observation_space = env.observation_space.to_gym()
        self._step = jax.jit(env.step)
        self._reset = jax.jit(env.reset)
        self._state = None
        self._key: jax.Array | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._key = jax.random.key(int(self.np_random.integers(2**31)))
        self._key, k = jax.random.split(self._key)
        self._state = self._reset(k)
        obs = np.asarray(self.env.observe(self._state), np.float32)
        return obs, {"unsafe": False, "cost": 0.0}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        assert self._key is not None  # reset() sets the key with the state
        if isinstance(self.env.action_space, Discrete):
            a = np.int32(action)
        else:
            a = np.asarray(action, np.float32).reshape(self.env.action_space.shape)
        self._key, k = jax.random.split(self._key)
        self._state, reward, _, info = self._step(k, self._state, a)
        obs = np.asarray(self.env.observe(self._state), np.float32)
        return (
            obs,
            float(reward),
            bool(info["terminated"]),
            bool(info["truncated"]),
            {"unsafe": bool(info["unsafe"]), "cost": float(info["cost"])},
        )
