"""A system whose episodes run through violations: the CMDP setting the soft-barrier paper's baselines train in.

A `SafeEnv` ends the episode on the step that enters the unsafe set. A CMDP learner in such an env is paid for
violating wherever the reward is negative per step (the soft-barrier systems' rewards are distances to a goal):
ending the episode early stops the penalties. In the CMDP setting the episode instead runs to the horizon and every
step in S_u costs (`barrax.baselines.costs`), so `ContinuingEnv` trains the baselines there. Violations are still
flagged (`info["unsafe"]` on every step in S_u) and counted by the learners; evaluation runs on the system itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ..envs import EnvState, SafeEnv


@dataclass(frozen=True)
class ContinuingEnv(SafeEnv):
    """`inner` with episodes that end only at the horizon (violations flagged, not terminal); the same dynamics,
    reward, observations and spec."""

    inner: SafeEnv | None = None

    @staticmethod
    def of(env: SafeEnv) -> ContinuingEnv:
        return ContinuingEnv(
            id=f"{env.id} (continuing through violations)",
            spec=env.spec,
            action_space=env.action_space,
            observation_space=env.observation_space,
            description=env.description,
            violation_reward=env.violation_reward,
            inner=env,
        )

    def _env(self) -> SafeEnv:
        assert self.inner is not None  # made by `of`
        return self.inner

    def dynamics(self, s, a):
        return self._env().dynamics(s, a)

    def reward(self, s, a, s_next):
        return self._env().reward(s, a, s_next)

    def reset(self, key: jax.Array) -> EnvState:
        return self._env().reset(key)

    def observe(self, state: EnvState) -> jax.Array:
        return self._env().observe(state)

    def step(self, key, state: EnvState, action):
        """The inner system's step, with `done` (and `truncated`) only at the horizon and `terminated` never."""
        nxt, reward, _, info = self._env().step(key, state, action)
        truncated = nxt.t >= self.spec.horizon
        info = {**info, "terminated": jnp.zeros((), bool), "truncated": truncated}
        return nxt, reward, truncated, info


__all__ = ["ContinuingEnv"]
