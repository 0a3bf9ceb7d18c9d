"""Settings of svf-offline tuned for the shipped systems; a system not named here gets the generic defaults.

`barrax.svf.offline` and its datasets read these tables; nothing else in the method names a system. Which systems
have behaviour policies (and so `barrax data make` datasets) is not listed here: it is read from the behaviour
snapshots shipped with barrax (`barrax.svf.behaviour.systems()`).
"""

from __future__ import annotations

from typing import Any

DEFAULT_ENV = "hopper"
"""The system of `OfflineConfig()`: the paper's first MuJoCo system."""

D4RL_EXPERT_RETURN: dict[str, float] = {"hopper": 3234.3, "walker2d": 4592.3}
"""D4RL's reference expert returns (Fu et al. 2020, `REF_MAX_SCORE`), for comparison in reports."""

DATA_SIZES: dict[str, int] = {"quick": 50_000, "standard": 200_000, "paper": 1_000_000}
"""Transitions per kind of a `barrax data make` dataset, per data preset (`mixed` holds three times as many)."""

_MUJOCO_CQL = {"critic_hidden": (256, 256), "actor_hidden": (256, 256), "policy_lr": 3e-5}
_FALLBACK = {"fallback_learners": ("td3bc",)}
_MUJOCO: dict[str, dict[str, Any]] = {
    "quick": {"data_preset": "quick", "cql": {**_MUJOCO_CQL, "num_updates": 2_000, "chunk_updates": 500}, **_FALLBACK},
    "standard": {
        "data_preset": "standard",
        "cql": {**_MUJOCO_CQL, "num_updates": 4_000, "chunk_updates": 400},
        "td3bc": {"num_updates": 20_000, "chunk_updates": 2_000},
        **_FALLBACK,
    },
    "paper": {"data_preset": "paper"},
}
BUDGETS: dict[str, dict[str, dict[str, Any]]] = {"hopper": _MUJOCO, "walker2d": _MUJOCO}
"""Per system and budget, the changes to the generic budget (`barrax.svf.offline.BUDGETS`): the shipped MuJoCo
systems train on the `barrax data make` dataset of the budget's own size, with 2x256 nets and rl-cbf-2's actor
learning rate at `quick` and `standard` (rl-cbf-2's sizes; docs/notes/svf-offline-results.md), TD3+BC's actors
trained beside the CQL critic as fallback candidates (`fallback_learners`: within these budgets CQL's actor learns no
gait, TD3+BC's does), and so fewer updates than the generic budget: `quick` is about 12 minutes per cell on one core,
and `standard` is sized from the measured per-update costs for at most 30 minutes per cell on 2 cores
(docs/notes/svf-offline.md, "Issue 48, fallback learners")."""
