"""Ground-truth scores shared by the experiment reports: a certificate against the system's viability kernel."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from ..report import tables

# Grid of the kernel each preset scores against: the quick preset uses coarser 4-D grids (minutes, cached after).
GRIDS = {"quick": {2: (201, 201), 4: (21, 21, 21, 21)}, "paper": {2: (201, 201), 4: (31, 31, 31, 31)}}
SYSTEM_GRIDS = {"cartpole-move": (31, 31, 31, 31)}
"""Systems whose kernel needs a finer grid at every preset: cartpole-move's discrete-time scheme erodes its thin
kernel to nothing at 21^4 (measured: 0.0 % of the box, converged at 45.5 s), and holds 14.3 % of it at 31^4."""
HEADERS = ["certificate", "kernel nodes", "certified nodes", "soundness", "coverage", "false-safe nodes"]


def has_kernel(env_id: str) -> bool:
    """Whether barrax computes a viability kernel for `env_id` (JAX dynamics, 2 or 4 state coordinates)."""
    from ..envs import SafeEnv, make

    env = make(env_id)
    return isinstance(env, SafeEnv) and env.spec.dim in GRIDS["quick"]


def kernel_grid(env_id: str, preset: str) -> tuple[int, ...]:
    from ..envs import make_jax

    if env_id in SYSTEM_GRIDS:
        return SYSTEM_GRIDS[env_id]
    return GRIDS["paper" if preset == "paper" else "quick"][make_jax(env_id).spec.dim]


def score(
    env_id: str,
    certificates: Mapping[str, Callable],
    preset: str,
    figure_dir: Path | None = None,
    figures_for: Sequence[str] | None = None,
    grid: Sequence[int] | None = None,
) -> dict:
    """Soundness and coverage of each certificate (`name -> h(states (N, d)) -> (N,)`) against the kernel of
    `env_id` on the preset's grid (cached on disk), plus the kernel's own facts; writes a kernel-vs-certificate
    figure into `figure_dir` for each certificate in `figures_for` (default: all). `grid` overrides the preset's."""
    from ..envs import make_jax
    from ..verify import kernel as kern

    env = make_jax(env_id)
    k = kern.viability_kernel(env, tuple(grid) if grid else kernel_grid(env_id, preset))
    out = {
        "env_id": env_id,
        "grid": list(k.shape),
        "kernel_fraction": k.volume_fraction,
        "converged": k.converged,
        "converged_time": k.converged_time,
        "scheme": k.settings.get("scheme", "upwind"),
        "scores": {},
        "figures": {},
    }
    for name, cert in certificates.items():
        out["scores"][name] = kern.compare(k, cert)
        if figure_dir is not None and (figures_for is None or name in figures_for):
            path = Path(figure_dir) / f"kernel_{env_id}_{name}.png"
            kern.kernel_figure(k, env, path, certificate=cert)
            out["figures"][name] = path.name
    return out


def rows(result: dict) -> list[list[str]]:
    """Table rows (see `HEADERS`) of `score`'s result."""
    return [
        [
            name,
            f"{s['n_kernel']:,}",
            f"{s['n_certified']:,}",
            f"{s['soundness']:.4f}",
            f"{s['coverage']:.4f}",
            f"{s['n_false_safe']:,}",
        ]
        for name, s in result["scores"].items()
    ]


def section(result: dict, figure_prefix: str = "figures/") -> str:
    """A Markdown section: what the kernel is, the table, and the figures."""
    grid = " x ".join(map(str, result["grid"]))
    conv = "converged" if result["converged"] else "NOT converged (an over-estimate of the kernel)"
    empty = (
        "\n**The kernel is empty on this grid** (too coarse for it), so the scores below are vacuous: soundness 0 and "
        "coverage 1 (of no node) say nothing about the certificates.\n"
        if result["kernel_fraction"] == 0
        else ""
    )
    figs = "\n".join(f"![{n}]({figure_prefix}{f})" for n, f in result["figures"].items())
    return f"""## Against the ground truth: viability kernel of `{result["env_id"]}`

The kernel (the largest set from which some control stays safe) was computed by `barrax verify kernel
{result["env_id"]} --grid {" ".join(map(str, result["grid"]))}` ({result["scheme"]} scheme, {grid} grid, {conv} at a backward
time of {result["converged_time"]:.2f} s); it holds {100 * result["kernel_fraction"]:.1f} % of the state box's grid
nodes. *Soundness*: fraction of certified grid nodes (h >= 0) that are in the kernel (1 = no certified state is
doomed); *coverage*: fraction of kernel nodes that are certified (1 = the certificate is as permissive as possible).
*False-safe nodes*: certified nodes outside the kernel (the worst are listed in `results.json`).
{empty}
{tables.markdown(HEADERS, rows(result))}
{figs}
"""
