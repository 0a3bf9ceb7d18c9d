"""A tiny constrained MDP with a closed-form optimum, shared by the on-policy learners' tests.

`Bandit`: the state is 1-D and starts at 0 (the observation the policy acts on); the action a is in [-3, 3]; each
step pays the reward -(a - 2)^2 and moves the state to s' = a; an episode lasts `horizon` steps and then
terminates (no bootstrapping past it). A step is unsafe (counted as a violation, info["cost"] = 1) when
a > `unsafe_above`, without ending the episode early. With the cost hook `action_cost` (c = a) and the constraint
E[sum_t c_t] <= d, the deterministic constrained optimum is a* = min(2, d / horizon) at every step: the reward rises
in a up to 2 (inside the box, so that an unconstrained policy does not saturate at its edge) and the cost is a. For a
Gaussian policy of mean m and std sigma (clipping aside) the return is
-horizon ((m - 2)^2 + sigma^2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp

from barrax.envs import Box, EnvState, SafeEnv, SafetySpec


def _spec(horizon: int, unsafe_above: float) -> SafetySpec:
    return SafetySpec(
        state_names=("a",),
        is_unsafe=lambda s: s[0] > unsafe_above,
        margin=lambda s: jnp.maximum(s[0] / unsafe_above, 0.0),
        sample_initial=lambda key: jnp.zeros((1,), jnp.float32),
        box_low=(-3.0,),
        box_high=(3.0,),
        horizon=horizon,
        dt=1.0,
        initial_set="s = 0",
        unsafe_set=f"a > {unsafe_above}",
    )


@dataclass(frozen=True)
class Bandit(SafeEnv):
    """See the module docstring. `nan_above`: the step returns a NaN state when a exceeds it (None: never)."""

    id: str = "bandit"
    spec: SafetySpec = field(default_factory=lambda: _spec(1, 1.0))
    action_space: Box = Box((-3.0,), (3.0,))
    observation_space: Box = Box((-3.0,), (3.0,))
    nan_above: float | None = None

    @classmethod
    def of(cls, horizon: int = 1, unsafe_above: float = 1.0, nan_above: float | None = None) -> Bandit:
        return cls(spec=_spec(horizon, unsafe_above), nan_above=nan_above)

    def dynamics(self, s, a):
        a = jnp.clip(jnp.reshape(a, (1,)), -3.0, 3.0)
        if self.nan_above is not None:
            a = jnp.where(a > self.nan_above, jnp.nan, a)
        return a.astype(jnp.float32)

    def reward(self, s, a, s_next):
        return -(((jnp.reshape(a, ())) - 2.0) ** 2)

    def step(self, key, state: EnvState, action):
        """One step: the reward, s' = a, a violation where a > unsafe_above, termination at the horizon."""
        del key
        s_next = self.dynamics(state.s, action)
        unsafe = self.spec.is_unsafe(s_next)
        t = state.t + 1
        end = t >= self.spec.horizon
        info = {"unsafe": unsafe, "cost": unsafe.astype(jnp.float32), "terminated": end, "truncated": jnp.zeros((), bool)}
        # the episode's states are the start state at every step (the policy always sees s = 0)
        nxt = EnvState(jnp.where(end, s_next, jnp.zeros_like(s_next)), t)
        return nxt, self.reward(state.s, action, s_next).astype(jnp.float32), end, info


def action_cost(obs, action, next_obs, info):
    """c = a, the executed action (the CMDP's cost)."""
    return jnp.reshape(action, ())


SMALL = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "update_iters": 10,
    "batch_size": 64,
    "log_std_init": -1.0,
}
"""Tiny nets and passes for the tests' configs (`dataclasses.replace(Config(**SMALL), ...)`)."""
