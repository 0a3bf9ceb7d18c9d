"""The papers' constrained-RL baselines as barrax methods: PPO-Lagrangian, FOCOPS, CPO, RecoveryRL and SQRL.

The learners live in `barrax.rl`; here is what makes each a method: its run config (`config`), the constraint costs
(`costs`), the budgets (`presets`) and the run module that trains, evaluates on the true system, writes and restores
a run (`run`).
"""

from . import config, costs, presets, run
from .config import CPORunConfig, FOCOPSRunConfig, PPOLagRunConfig, RecoveryRLRunConfig, SQRLRunConfig
from .run import BASELINES, Baseline, BaselineRun

__all__ = [
    "BASELINES",
    "Baseline",
    "BaselineRun",
    "CPORunConfig",
    "FOCOPSRunConfig",
    "PPOLagRunConfig",
    "RecoveryRLRunConfig",
    "SQRLRunConfig",
    "config",
    "costs",
    "presets",
    "run",
]
