"""`verify-table`: how good is each method's certificate? One table of method x system.

For every cell it trains a run (the method's preset), then measures on the true dynamics: sampled coverage and
validity (`barrax verify sampled`), soundness and coverage against the viability kernel (`barrax verify kernel`),
and the formal proof status and time (`barrax verify prove`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import jax

from .._errors import unknown
from ..methods import get
from ..report import tables
from ..runs import RunWriter, load
from . import _kernel_scores

NAME = "verify-table"


@dataclass(frozen=True)
class Cell:
    method: str
    """The registered method (`barrax.methods.METHODS`) that trains the run."""
    system: str
    """The run's system, and the one whose kernel scores it."""

    def train(self, preset: str, seed: int, out: Path) -> None:
        """Write the run of the method's `preset` (its default if it has no such preset) on the system to `out`."""
        method = get(self.method)
        config = method.config(preset if preset in method.presets else None, self.system)
        method.train_run(config, seed, out, overwrite=False, progress=lambda *_: None)


CELLS = {
    "svf/cartpole-balance": Cell("svf", "cartpole-balance"),
    "crabs-pretrain/pendulum-upright": Cell("crabs-pretrain", "pendulum-upright"),
    "crabs-pretrain/pendulum-tilt": Cell("crabs-pretrain", "pendulum-tilt"),
}


@dataclass(frozen=True)
class Preset:
    proof_budget: float
    """Seconds of branch and bound per cell."""
    samples: int
    """Uniform box states of the sampled checks."""
    episodes: int
    """Episodes of the random nominal policy through the run's filter."""


PRESETS = {"quick": Preset(60.0, 100_000, 100), "paper": Preset(600.0, 1_000_000, 1000)}


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/verify-table",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    kernel_grid: dict[str, Sequence[int]] | None = None,
    proof_budget: float | None = None,
) -> Path:
    """Train and verify every cell (or those in `only`) for seeds 0 .. `seeds` - 1 (default 1), write the table,
    figures and runs under `out`.

    `kernel_grid` overrides the preset's kernel grid per system, `proof_budget` its proof budget (seconds per cell).
    """
    from ..verify.prove import prove_run
    from ..verify.sampled import sampled_checks

    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    for name in only:
        if name not in CELLS:
            raise unknown("cell", name, CELLS)
    p = PRESETS[preset]
    if proof_budget is not None:
        p = replace(p, proof_budget=proof_budget)
    names = [n for n in CELLS if not only or n in only]
    jobs = [(n, s) for n in names for s in range(seeds or 1)]
    results = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for i, (name, seed) in enumerate(jobs):
            if progress:
                progress(NAME, i, len(jobs))
            cell = CELLS[name]
            slug = f"{name.replace('/', '-')}-seed{seed}"
            run_dir = w.path(f"runs/{slug}")
            t0 = time.perf_counter()
            cell.train(preset, seed, run_dir)
            train_time = time.perf_counter() - t0
            r = load(run_dir)
            alpha = r.closed_loop().alpha
            sampled = sampled_checks(r, jax.random.key(seed), alpha, p.samples, p.episodes)
            kernel = None
            if _kernel_scores.has_kernel(cell.system):
                grid = (kernel_grid or {}).get(cell.system)
                kernel = _kernel_scores.score(cell.system, {slug: r.certificate}, preset, w.path("figures"), grid=grid)
            proof, _, _ = prove_run(r, alpha, p.proof_budget)
            results[slug] = {
                "cell": name,
                "seed": seed,
                "method": cell.method,
                "system": cell.system,
                "alpha": alpha,
                "train_time": train_time,
                "sampled": sampled,
                "kernel": kernel,
                "proof": proof.to_dict(),
            }
        if progress:
            progress(NAME, len(jobs), len(jobs))
        wall = time.perf_counter() - start
        w.json("results.json", {"preset": preset, "seeds": seeds or 1, "wall_time": wall, "results": results})
        w.text("report.md", report(preset, p, results, wall))
        return w.commit()


HEADERS = [
    "method",
    "system",
    "seed",
    "alpha",
    "validity (box)",
    "validity (certified box states)",
    "coverage (box)",
    "shielded random: violations",
    "kernel share of box",
    "soundness",
    "coverage of kernel",
    "proof",
    "proof time",
]


def _p(d: dict) -> str:
    lo, hi = d["ci95"]
    return f"{d['fraction']:.4f} [{lo:.4f}, {hi:.4f}]"


def table_rows(results: dict) -> list[list[str]]:
    rows = []
    for res in results.values():
        s, k, pr = res["sampled"], res["kernel"], res["proof"]
        score = next(iter(k["scores"].values())) if k else None
        proof = pr["status"]
        if proof == "UNKNOWN":
            proof += f" ({100 * pr['unresolved_fraction']:.3g} % unresolved)"
        elif proof == "REFUTED":
            proof += f" ({len(pr['counterexamples'])} counterexamples)"
        else:
            proof += f" ({pr['boxes']:,} boxes)"
        rows.append(
            [
                res["method"],
                res["system"],
                str(res["seed"]),
                f"{res['alpha']:g}",
                _p(s["box"]["validity"]),
                _p(s["box"]["validity_on_certified"]),
                _p(s["box"]["coverage"]),
                f"{s['filtered']['violations']} / {s['filtered']['episodes']}",
                f"{k['kernel_fraction']:.4f} ({' x '.join(map(str, k['grid']))})" if k else "-",
                f"{score['soundness']:.4f}" if score else "-",
                f"{score['coverage']:.4f}" if score else "-",
                proof,
                f"{pr['seconds']:.1f} s",
            ]
        )
    return rows


def report(preset: str, p: Preset, results: dict, wall: float) -> str:
    figures = []
    for name, res in results.items():
        for fig in (res["kernel"] or {}).get("figures", {}).values():
            figures.append(f"![{name}](figures/{fig})\n\n{name}: the kernel (green) and the certified set h >= 0 (red dashed).")
    examples = []
    for name, res in results.items():
        if res["proof"]["status"] == "REFUTED":
            ce = ", ".join(f"{v:.4g}" for v in res["proof"]["counterexamples"][0])
            examples.append(f"- {name}: counterexample state ({ce}), re-checked by direct evaluation.")
    return f"""# How good is each certificate? (`{NAME}`, preset `{preset}`)

One run per cell and seed (the method's `{preset}` preset for SVF, the default config for crabs-pretrain), then
three independent checks on the true dynamics. Total wall time {wall:.0f} s on this machine.

{tables.markdown(HEADERS, table_rows(results))}
- *validity (box)*: fraction of {p.samples:,} uniform box states where (s safe or h(s) < 0) and (h(s) < 0 or some action
  keeps h(f(s, a)) >= (1 - alpha) h(s)) (`safe-value-functions.md` V-A.3), with Wilson 95 % intervals; *certified box
  states*: the same among the states with h >= 0 (validity is trivial where h < 0); *coverage (box)*: fraction of box
  states with h >= 0.
- *shielded random*: {p.episodes} episodes of a uniformly random nominal policy through the run's safety filter, from
  the system's initial states: episodes that entered the unsafe set.
- *soundness*: fraction of certified grid nodes in the viability kernel; *coverage of kernel*: fraction of kernel nodes
  certified (see `barrax verify kernel`).
- *proof*: `barrax verify prove RUN_DIR --alpha ALPHA --budget {p.proof_budget:g}`: bound propagation through h, the
  dynamics and the run's own policy, with branch and bound over the whole state box, for "h < 0, or s safe and
  f(s, pi(s)) in the box with h(f(s, pi(s))) >= (1 - alpha) h(s)". PROVED holds for every state of the box; REFUTED
  comes with concrete states; UNKNOWN gives the share of the box volume left unresolved when the budget ran out.
  alpha is the method's: 1 for CRABS (h(s') >= 0), 0.9 for SVF.
{chr(10).join(examples)}

{chr(10).join(figures)}

Per-cell runs (loadable with `barrax.load`) are in `runs/`; every number is in `results.json`.
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
