"""Named reproductions of the papers' tables and figures, each one CLI command with `quick` and `paper` presets."""

from . import crabs_fig2, crabs_fig3, softbarrier_fig3, softbarrier_table1, svf_cartpole_ablation, verify_table

EXPERIMENTS = {
    m.NAME: m for m in (svf_cartpole_ablation, verify_table, crabs_fig2, crabs_fig3, softbarrier_table1, softbarrier_fig3)
}

__all__ = [
    "EXPERIMENTS",
    "crabs_fig2",
    "crabs_fig3",
    "softbarrier_fig3",
    "softbarrier_table1",
    "svf_cartpole_ablation",
    "verify_table",
]
