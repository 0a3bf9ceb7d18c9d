"""Named reproductions of the papers' tables and figures, each one CLI command with `quick` and `paper` presets."""

from . import (
    crabs_fig2,
    crabs_fig3,
    softbarrier_fig3,
    softbarrier_table1,
    svf_cartpole_ablation,
    svf_fig3,
    svf_fig4,
    svf_table1,
    svf_table2,
    svf_table3,
    verify_table,
)

EXPERIMENTS = {
    m.NAME: m
    for m in (
        svf_cartpole_ablation,
        svf_table1,
        svf_table2,
        svf_table3,
        svf_fig3,
        svf_fig4,
        verify_table,
        crabs_fig2,
        crabs_fig3,
        softbarrier_table1,
        softbarrier_fig3,
    )
}

__all__ = [
    "EXPERIMENTS",
    "crabs_fig2",
    "crabs_fig3",
    "softbarrier_fig3",
    "softbarrier_table1",
    "svf_cartpole_ablation",
    "svf_fig3",
    "svf_fig4",
    "svf_table1",
    "svf_table2",
    "svf_table3",
    "verify_table",
]
