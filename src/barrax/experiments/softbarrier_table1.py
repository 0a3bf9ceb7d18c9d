"""`softbarrier-table1`: Table 1 of the soft-barrier paper (Wang et al., ICML'23) for sde2d, cart-pole, rocket, UAV.

For every system and seed: Algorithm 1 with the preset's lambda ("ours") and the same pipeline with lambda = 0 (no
barrier term, the reference row), then on the true stochastic system the empirical safe rate s_e over 500 initial
states from S_0, the practical lower bound 1 - eta of Remark 2 (model and system paired by common random numbers),
and the return J(pi); mean (std) over seeds, wall time per system. Next to them, the paper's CMDP baselines trained on
the same systems (`barrax.baselines`): PPO-L, bounding the per-state expected cost E[c(s, a)] <= 0, and FOCOPS*,
bounding the episode's cost by D', with the paper's cost that is negative on safe states; their s_e and J are
measured the same way. Every run is kept (loadable by `barrax.load`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._errors import unknown
from ..methods import get
from ..report import tables
from ..runs import RunWriter
from . import _baselines

NAME = "softbarrier-table1"
SYSTEMS = ("sde2d", "cartpole-sde", "rocket", "uav")
LABELS = {"sde2d": "2D", "cartpole-sde": "Cartpole", "rocket": "Rocket", "uav": "UAV"}
# Table 1 of the paper, "Ours": s_e %, 1 - eta %, J (mean, std)
PAPER = {
    "sde2d": ((99.9, 0.09), (97.6, 1.3), (-67.3, 4.9)),
    "cartpole-sde": ((100.0, 0.0), (86.6, 2.9), (-24.4, 4.7)),
    "rocket": ((100.0, 0.0), (89.9, 1.6), (-143.2, 1.6)),
    "uav": ((99.6, 0.3), (93.2, 2.2), (-847.1, 6.5)),
}


@dataclass(frozen=True)
class Preset:
    train_preset: str
    """The `soft_barrier.preset` of every run."""
    seeds: int
    """Seeds per system of the main row (default of --seeds)."""
    reference_seeds: int
    """Seeds per system of the lambda = 0 reference row (at most --seeds); 0 = no reference row."""


PRESETS = {"quick": Preset("quick", 3, 1), "standard": Preset("standard", 3, 3), "paper": Preset("paper", 3, 3)}

BASELINES = {"ppo-lag": "PPO-L", "focops": "FOCOPS*"}
"""The paper's baselines: method -> the setting's name in the table (FOCOPS*: the paper's safety-oriented D')."""
METHODS = ("soft-barrier", *BASELINES)
# Table 1 of the paper, the baselines: s_e % and J (mean, std) per system
PAPER_BASELINES = {
    "PPO-L": {
        "sde2d": ((98.9, 0.08), (-66.3, 5.3)),
        "cartpole-sde": ((89.3, 5.5), (-34.1, 6.7)),
        "rocket": ((96.4, 6.3), (-151.4, 3.6)),
        "uav": ((100.0, 0.0), (-895.5, 4.3)),
    },
    "FOCOPS*": {
        "sde2d": ((98.7, 0.18), (-69.8, 3.2)),
        "cartpole-sde": ((84.2, 4.0), (-15.2, 2.3)),
        "rocket": ((100.0, 0.0), (-249.1, 1.4)),
        "uav": ((91.0, 4.2), (-734.1, 3.3)),
    },
}


def _selected(only: Sequence[str]) -> tuple[list[str], list[str]]:
    """(systems, methods) that `only` names (systems and/or methods; default all of each).

    Raises:
        BarraxError: a name that is neither, naming both kinds."""
    for name in only:
        if name not in (*SYSTEMS, *METHODS):
            raise unknown("system or method", name, [*SYSTEMS, *METHODS])
    systems = [s for s in SYSTEMS if s in only] or list(SYSTEMS)
    methods = [m for m in METHODS if m in only] or list(METHODS)
    return systems, methods


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/softbarrier-table1",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    baselines: dict[str, dict] | None = None,
    **overrides,
) -> Path:
    """Train and evaluate every system and method (or those `only` names: systems and/or methods of `METHODS`) for
    seeds 0 .. seeds - 1, write report.md, results.json, figures and runs under `out`. `overrides` are passed to
    every `soft_barrier.preset` (e.g. iterations=2); `baselines` maps a baseline method to changes of its config
    (e.g. {"ppo-lag": {"learner": {"total_steps": 4000}}}), for tests."""
    from ..soft_barrier import train as sbt
    from ..soft_barrier import trained

    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    systems, methods = _selected(only)
    p = PRESETS[preset]
    n_seeds = seeds or p.seeds
    n_ref = min(p.reference_seeds, n_seeds)
    # one job per system and setting: its seeds are trained together (each method's loop vmapped over them)
    ours = "soft-barrier" in methods
    jobs = [(s, "ours", tuple(range(n_seeds))) for s in systems if ours]
    jobs += [(s, "lambda=0", tuple(range(n_ref))) for s in systems if n_ref and ours]
    jobs += [(s, m, tuple(range(n_seeds))) for s in systems for m in BASELINES if m in methods]
    results: dict[str, dict] = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for i, (system, setting, seeds_) in enumerate(jobs):
            if progress:
                progress(NAME, i, len(jobs))
            if setting in BASELINES:
                cell = _baselines.train_cell(w, setting, system, seeds_, preset, **(baselines or {}).get(setting, {}))
                results.update({k: dict(v, setting=BASELINES[setting]) for k, v in cell.items()})
                continue
            cfg = get("soft-barrier").config(p.train_preset, system, **overrides)
            if setting == "lambda=0":
                cfg = get("soft-barrier").config(p.train_preset, system, **{**overrides, "lam": 0.0})
            for seed, result in zip(seeds_, sbt.train_seeds(cfg, seeds_)):
                slug = f"{system}-{setting.replace('=', '')}-seed{seed}"
                trained.save(w.path(f"runs/{slug}"), result, seed)
                results[slug] = {
                    "system": system,
                    "setting": setting,
                    "seed": seed,
                    "lam": cfg.lam,
                    **result.evaluation,
                    **result.timing,
                    "metrics": result.metrics,
                }
        if progress:
            progress(NAME, len(jobs), len(jobs))
        wall = time.perf_counter() - start
        figs = _figures(results, systems, w) if ours else []
        changes = baselines or {}
        configs = {
            m: {s: _baselines.config_record(m, preset, s, **changes.get(m, {})) for s in systems}
            for m in BASELINES
            if m in methods
        }
        w.json("results.json", {"preset": preset, "seeds": n_seeds, "wall_time": wall, "results": results, "baselines": configs})
        w.text("report.md", report(preset, p, n_seeds, results, systems, wall, figs, baselines))
        return w.commit()


def _figures(results: dict, systems, w) -> list[str]:
    from ..soft_barrier import trained

    names = []
    for system in systems:
        runs = {
            f"{r['setting']} seed {r['seed']}": r["metrics"]
            for r in results.values()
            if r["system"] == system and r["setting"] == "ours"
        }
        trained.barrier_curves(runs, w.path(f"figures/{system}-barrier.png"), system)
        names.append(f"{system}-barrier.png")
    return names


def _ms(values, scale=1.0, digits=1) -> str:
    """mean (std); "-" where the rows have no such value (the baselines have no bound, Delta or eta*)."""
    v = scale * np.asarray([np.nan if x is None else x for x in values], np.float64)
    if np.all(np.isnan(v)):
        return "-"
    return f"{v.mean() + 0.0:.{digits}f} ({v.std():.{digits}f})"  # + 0.0: no "-0.0"


def _wall(rs: list[dict], total: bool = False) -> str:
    """The rows' wall time (mean per seed, or `total`); "-" for runs kept from an earlier invocation."""
    times = [r["wall_time"] for r in rs if r.get("wall_time") is not None]
    return f"{(sum(times) if total else np.mean(times)):.0f} s" if times else "-"


HEADERS = [
    "system",
    "setting",
    "seeds",
    "s_e %",
    "1 - eta %",
    "1 - eta % without slack",
    "J(pi)",
    "Delta",
    "eta*",
    "wall time / seed",
]


def table_rows(results: dict) -> list[list[str]]:
    rows = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results.values():
        groups.setdefault((r["system"], r["setting"]), []).append(r)
    order = {s: i for i, s in enumerate(SYSTEMS)}
    settings = ["ours", "lambda=0", *BASELINES.values()]
    for (system, setting), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 99), settings.index(kv[0][1]))):
        rows.append(
            [
                LABELS.get(system, system),
                setting,
                str(len(rs)),
                _ms([r["safe_rate"] for r in rs], 100),
                _ms([r.get("bound") for r in rs], 100),
                _ms([r.get("bound_no_slack") for r in rs], 100),
                _ms([r["return_mean"] for r in rs]),
                _ms([r.get("delta") for r in rs], digits=3),
                _ms([r.get("eta_star") for r in rs], digits=3),
                _wall(rs),
            ]
        )
    return rows


def _paper_baseline_rows(systems) -> list[list[str]]:
    rows = []
    for setting, per_system in PAPER_BASELINES.items():
        for s in systems:
            (se, sd), (j, jd) = per_system[s]
            rows.append([LABELS[s], setting, f"{se:g} ({sd:g})", f"{j:g} ({jd:g})"])
    return rows


def comparison(results: dict, systems) -> list[list[str]]:
    """The paper's qualitative claim, checked per system: is the soft barrier's mean s_e at least each baseline's?"""

    def mean(system: str, setting: str) -> float:
        rates = [r["safe_rate"] for r in results.values() if (r["system"], r["setting"]) == (system, setting)]
        return float(np.mean(rates)) if rates else float("nan")

    rows = []
    for s in systems:
        ours = mean(s, "ours")
        for setting in BASELINES.values():
            theirs = mean(s, setting)
            if np.isnan(ours) or np.isnan(theirs):
                continue
            verdict = "yes" if ours >= theirs else "**no**"
            rows.append([LABELS[s], setting, f"{100 * ours:.1f}", f"{100 * theirs:.1f}", verdict])
    return rows


def _paper_rows(systems) -> list[list[str]]:
    rows = []
    for s in systems:
        (se, sd), (b, bd), (j, jd) = PAPER[s]
        rows.append([LABELS[s], f"{se:g} ({sd:g})", f"{b:g} ({bd:g})", f"{j:g} ({jd:g})"])
    return rows


COUNT_HEADERS = ["system", "real steps", "real trajectories", "unsafe trajectories", "eval unsafe", "wall time (all runs)"]


def _counts(results: dict, systems) -> list[list[str]]:
    rows = []
    for s in systems:
        rs = [r for r in results.values() if r["system"] == s]
        rows.append(
            [
                LABELS[s],
                f"{sum(r['real_steps'] for r in rs):,}",
                f"{sum(r['real_episodes'] for r in rs):,}",
                f"{sum(r['unsafe_trajectories'] for r in rs):,}",
                f"{sum(r['eval_unsafe'] for r in rs)} / {sum(r['eval_episodes'] for r in rs)}",
                _wall(rs, total=True),
            ]
        )
    return rows


def _deviations(p: Preset, systems) -> str:
    """The report's section on how the soft barrier's numbers are made and where they deviate from the paper."""
    from ..soft_barrier import train as sbt

    cfg = sbt.preset(p.train_preset, systems[0])
    lams = ", ".join(f"{LABELS[s]} {sbt.LAMBDAS[s]:g}" for s in systems)
    margins = ", ".join(f"{LABELS[s]} {sbt.preset(p.train_preset, s).loop_margin:g}" for s in systems)
    floors = ", ".join(f"{LABELS[s]} {sbt.MODEL_FLOORS[s]:g}" for s in systems)
    return f"""## How the numbers are made, and where we deviate from the paper

- **Delta** is measured with model and system driven by the same Brownian increments (common random numbers,
  `soft_barrier.paired_deviation`): it is the model's pathwise error, not the noise (with independent noise it is
  large even for the true system as its own model; docs/design-decisions.md). The paper does not say how it pairs them.
- **The bound** (column 1 - eta) is 1 - (max B + sum_t eps_t) / c over the {cfg.bound_trajectories} model
  trajectories, B retrained on S_u + Delta (closed-form Minkowski sums: sde2d's box, cart-pole's half-space, the
  cylinders), c = min B sampled on S_u + Delta (Lemma 1 at level c, since a sigmoid only approaches 1), eps_t the
  largest sampled supermartingale increase E[B(s')] - B(s) over the trajectories' states at step t (those not yet
  in S_u + Delta; 256 model draws per state in antithetic pairs), summed over the T steps where positive: Kushner's
  bound for a barrier that is a supermartingale only up to eps_t at step t (B(s(t)) + the remaining slacks is a
  non-negative supermartingale). Counting the largest eps at every step instead (T max eps) is the same bound with
  a coarser slack (sde2d, quick, seed 0, the same barrier and trajectories: 0.648 with T max eps, 0.925 with the
  per-step sum).
  The paper reports 1 - max B, which assumes B >= 1 on S_u + Delta and an exact supermartingale; the column
  "without slack" is 1 - max B / c, the paper's reading at level c, for comparison only. c is sampled on S_u + Delta
  at the velocities and attitudes the model trajectories visit (the unsafe coordinates of trajectory states
  replaced by uniform draws in S_u + Delta); the uniform-box minimum is in `results.json` (`bound_b_unsafe_min_box`).
  Delta is measured on the coordinates S_u depends on (sde2d: both; cart-pole: x; rocket, UAV: position), which is
  all the Minkowski argument uses; the whole-state Delta is `delta_state` in `results.json`.
  The retraining is a fresh barrier with a per-state supermartingale hinge of weight 100 (`decrease_form="hinge"`)
  instead of Eq. 4's plain mean, which lets states where B increases be paid for by others (Theorem 1 needs the
  condition per state). The barriers inside Algorithm 1 use the hinge too (weight 20, S_0 and S_u weights 10).
- **lambda** per system ({lams}): Definition 1 gives no value; J_hat / T has a different scale per system.
- **The loop's barrier is fitted against S_u + margin** ({margins}; ours, 0 in the paper): the policy then keeps a
  margin from S_u that Remark 2's enlargement by the measured Delta does not swallow (cart-pole, quick, seed 0: the
  learned policy passed 6 cm inside S_u + Delta's boundary without it, bound 0.39 without the slack term).
- **The neural SDE's diffusion floor** is per system ({floors}; the model's default 1e-2 is spurious noise on the
  coordinates the systems do not noise: on the rocket it made Delta 3.1 m; see `soft_barrier.train.MODEL_FLOORS`).
- **eta*** (Theorem 1 on the model, against S_u, with its slack) uses a fresh barrier fitted like Remark 2's, not
  the loop's last warm refit.
- **eta(theta)** in the policy objective is max_t -log(1 - B) along each model rollout (non-saturating; Definition 1
  has eta*^2 but no differentiable form), then the max over rollouts on sde2d and cart-pole (Remark 2's bound takes
  the max over trajectories) and the mean over them on the 13-D systems (the max made the rocket's policy flee the
  obstacle at 11 m/s); J_hat is divided by the horizon so that lambda has one scale.
- **The model** is a state-space neural SDE fitted by the Gaussian transition likelihood (Eq. 3), rolled out as the
  discrete-time SDE of Eq. 2 (its fitted Gaussian transition; 4-18x faster than the Diffrax solve on 2 cores); the
  code's latent SDE (GRU encoder, ELBO) is not used.
- **Initial policies** (Algorithm 1's input): the code's linear gains on sde2d and cart-pole; on rocket and UAV a
  hand-written PD controller plus a zero-initialised MLP residual (the code warm-starts from unpublished
  checkpoints). The real trajectories carry Gaussian action noise ({cfg.action_noise:g} x the half-range) so the
  model sees action contrast. The seeds of a row are trained together: Algorithm 1's iteration is one jitted body
  vmapped over them (`soft_barrier.train.train_seeds`); the final evaluation runs per seed. "wall time / seed" is
  the loop's time split evenly over the seeds plus the seed's own final evaluation.
- **Budgets** are ours (`{p.train_preset}` preset: {cfg.iterations} iterations of {cfg.real_episodes} real
  trajectories, policy Adam 3e-3, 1e-3 on the UAV); the paper needed about 8 h (cart-pole) and 1 day (rocket, UAV)
  per run. The final model refit before the bound (`final_model_steps`) is 1000 Adam steps on sde2d and cart-pole,
  1500 on the UAV and 6000 on the rocket, whose model was underfit at 1500 (Delta up to 2.3 m, one seed in six with
  bound 0; see `soft_barrier.train.preset`)."""


def report(
    preset: str, p: Preset, n_seeds: int, results: dict, systems, wall: float, figs: list[str], changes: dict | None = None
) -> str:
    from ..soft_barrier import train as sbt

    cfg = sbt.preset(p.train_preset, systems[0])
    lams = ", ".join(f"{LABELS[s]} {sbt.LAMBDAS[s]:g}" for s in systems)
    bounded = [r for r in results.values() if "bound" in r]
    valid = "yes" if all(r["bound"] <= r["safe_rate"] for r in bounded) else "NO"
    valid = valid if bounded else "no soft-barrier run in this selection"
    figures = "\n\n".join(f"![{f}](figures/{f})" for f in figs)
    return f"""# Table 1 of the soft-barrier paper (`{NAME}`, preset `{preset}`)

Algorithm 1 (`barrax train soft-barrier --preset {p.train_preset}`) per system: {n_seeds} seeds with the preset's
lambda ("ours"; {lams}) and {min(p.reference_seeds, n_seeds)} with lambda = 0 (the same pipeline without the
barrier term; the "seeds" column says how many). s_e: the fraction of {cfg.eval_episodes}
episodes from S_0 on the **true stochastic system** that never enter S_u; 1 - eta: the practical lower bound of
Remark 2; J(pi): the undiscounted return of those episodes. mean (std) over seeds. Total wall time {wall:.0f} s on
this machine (2 cores, shared). Bound <= s_e in every run: **{valid}**.

{tables.markdown(HEADERS, table_rows(results))}
The paper's Table 1 (Ours), for comparison:

{tables.markdown(["system", "s_e %", "1 - eta %", "J(pi)"], _paper_rows(systems))}
Every real step is counted (training trajectories, the final policy's refit data, the {cfg.bound_trajectories} paired
system trajectories of Remark 2 and the evaluation episodes):

{tables.markdown(COUNT_HEADERS, _counts(results, systems))}
{_baseline_section(preset, results, systems, changes or {})}
{_deviations(p, systems)}

{figures}

Per-run reports and checkpoints are in `runs/`; every number is in `results.json`.
"""


def _multiplier(learner) -> str:
    """How the learner's multiplier moves (PPO-L's lambda, FOCOPS' nu), as the report states it."""
    for name, symbol in (("lagrange", "lambda"), ("nu", "nu")):
        m = getattr(learner, name, None)
        if m is not None:
            cap = f", capped at {m.upper:g}" if m.upper is not None else ""
            return f"{symbol} by {m.method} ascent with step {m.lr:g}{cap} (`barrax.baselines.presets`)"
    return "no multiplier"


_MEASURES = {"episode": "E[sum_t c]", "step": "the mean cost per step", "state": "max_t E[c(s_t, a_t)]"}


def _baseline_section(preset: str, results: dict, systems, changes: dict) -> str:
    """The baselines: what was run (the configs of `results.json`'s `baselines`), the paper's rows, and the
    qualitative check against ours."""
    ran = [m for m in BASELINES if any(r["setting"] == BASELINES[m] for r in results.values())]
    if not ran:
        return ""
    lines = []
    for m in ran:
        cfgs = {s: get(m).config(preset, s, **changes.get(m, {})) for s in systems}
        cfg = cfgs[systems[0]]
        limits = ", ".join(f"{LABELS[s]} {c.learner.cost_limit:g}" for s, c in cfgs.items())
        margins = ", ".join(f"{LABELS[s]} {c.cost_margin:g}" for s, c in cfgs.items())
        episodes = (
            "episodes running through violations to the horizon" if cfg.continue_through_violations else "the system's episodes"
        )
        lines.append(
            f"- **{BASELINES[m]}** (`barrax train {m} --preset {preset}`): {cfg.learner.total_steps:,} real training steps "
            f"({cfg.learner.num_envs} envs x {cfg.learner.num_steps} steps per rollout) on {episodes}, constraint "
            f"`{cfg.learner.constraint}` (J_c = {_MEASURES[cfg.learner.constraint]}) <= {limits}, cost `{cfg.cost}` "
            f"with margin {margins}, a {cfg.start} actor, {_multiplier(cfg.learner)}; evaluated like ours: "
            f"{cfg.eval_episodes} episodes of the mean action from S_0 on the system itself."
        )
    checks = comparison(results, systems)
    check = tables.markdown(["system", "baseline", "ours s_e %", "baseline s_e %", "ours >= baseline"], checks) if checks else ""
    return f"""## The CMDP baselines

{chr(10).join(lines)}
- The cost (the paper: "the state is safe if its cost is less than 0"; its function is not given): c = margin -
  dist(s', S_u) on a safe next state, margin + 1 on an unsafe one (`barrax.baselines.costs.distance_cost`; the
  margins are `barrax.tuning.baselines.COST_MARGINS`, the UAV's 2 m from the original code's PPO-L cost).
- Their budgets are at least ours (the paper does not give theirs); they are counted like ours (every training step
  and the evaluation episodes).

The paper's baseline rows, for comparison:

{tables.markdown(["system", "setting", "s_e %", "J(pi)"], _paper_baseline_rows(systems))}
The paper's claim, checked on these runs (mean s_e over seeds):

{check or "(the soft barrier was not run in this selection)"}
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = ["HEADERS", "NAME", "PAPER", "PRESETS", "SYSTEMS", "run", "summary_rows"]
