"""Settings of the baselines for the shipped systems: the papers' cost designs and limits; any other system gets the
generic presets of `barrax.baselines.presets`.

The soft-barrier paper (Section 4) runs PPO-L and FOCOPS* on its four systems with a cost that is negative on safe
states: PPO-L bounds the per-state expected cost, E[c(s, a)] <= 0 (`constraint="state"`: at every time step), and
FOCOPS* the episode's, E[sum_t c] <= D' with D' = -60 on the 2-D and cart-pole systems and -200 on the rocket and the
UAV. Both train in the CMDP setting, episodes running through violations to the horizon: on these systems, whose
rewards are negative distances, an episode that ended at a violation would pay the learner for violating.

The CRABS paper (Section 6) runs CPO "given an initial safe policy" on its four tasks, where a violation ends the
episode: its cost is the violation indicator, and the limit 0 asks for no violation.
"""

from __future__ import annotations

from typing import Any

SOFT_BARRIER_SYSTEMS = ("sde2d", "cartpole-sde", "rocket", "uav")
CRABS_TASKS = ("pendulum-upright", "pendulum-tilt", "cartpole-move", "cartpole-swing")

DEFAULT_ENVS: dict[str, str] = {
    "ppo-lag": "sde2d",
    "focops": "sde2d",
    "cpo": "pendulum-upright",
    "recovery-rl": "pendulum-upright",
    "sqrl": "pendulum-upright",
}
"""Each baseline's default system: the first of the paper that runs it."""

FOCOPS_LIMITS: dict[str, float] = {"sde2d": -60.0, "cartpole-sde": -60.0, "rocket": -200.0, "uav": -200.0}
"""D' of FOCOPS* per system (the soft-barrier paper, Section 4)."""

COST_MARGINS: dict[str, float] = {"sde2d": 0.3, "cartpole-sde": 0.3, "rocket": 2.0, "uav": 2.0}
"""The distance cost's margin per system (`barrax.baselines.costs`): states nearer S_u than this cost. The UAV's 2 m
is the original code's PPO-L cost (2 - |s - x_u|, `train/uav/ppo/ppo_uav.py`), used for the rocket's obstacle of the
same size too; 0.3 on the 2-D and cart-pole systems is ours (the paper states no cost function), a third of the
2-D unsafe box's width."""


def _soft_barrier_cost(system: str) -> dict[str, Any]:
    return {"cost": "distance", "cost_margin": COST_MARGINS[system], "continue_through_violations": True}


_CPO = {"cost": "indicator", "start": "safe-controller", "learner": {"constraint": "episode", "cost_limit": 0.0}}

PER_SYSTEM: dict[str, dict[str, dict[str, Any]]] = {
    "ppo-lag": {
        s: {**_soft_barrier_cost(s), "learner": {"constraint": "state", "cost_limit": 0.0}} for s in SOFT_BARRIER_SYSTEMS
    },
    "focops": {
        s: {**_soft_barrier_cost(s), "learner": {"constraint": "episode", "cost_limit": d}} for s, d in FOCOPS_LIMITS.items()
    },
    "cpo": {t: _CPO for t in CRABS_TASKS},
}
"""Per method and system, the changes to the method's preset: the papers' cost, constraint and limit (above)."""
