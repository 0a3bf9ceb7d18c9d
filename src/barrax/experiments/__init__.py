"""Named reproductions of the papers' tables and figures, each one CLI command with `quick` and `paper` presets."""

from . import svf_cartpole_ablation, verify_table

EXPERIMENTS = {svf_cartpole_ablation.NAME: svf_cartpole_ablation, verify_table.NAME: verify_table}

__all__ = ["EXPERIMENTS", "svf_cartpole_ablation", "verify_table"]
