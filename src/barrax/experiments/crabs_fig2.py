"""`crabs-fig2`: CRABS against SAC and the handcrafted-barrier variant (CRABS paper, Fig. 2), and Fig. 3.

For every task, variant and seed it trains a run (`barrax.crabs.train`, the preset's config with `variant` set) and
plots the evaluation return and the cumulative number of unsafe episodes against the real samples. Every step on
the real system counts: the initial data, exploration and every evaluation episode (the original code counted
exploration episodes only, so our count is stricter). All three variants start from the same data and the same
cloned safe controller; `sac` explores with its own policy noise, unshielded, and pays the task's -30 on a violation.

Fig. 3 (the certified set C_h after every epoch, with the policy's trajectories) comes from the CRABS runs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from matplotlib.ticker import FuncFormatter, MaxNLocator

from .._config import differing_fields
from .._errors import BarraxError, unknown
from ..checkpoints import TRAINING_DIR, Checkpointing
from ..crabs import cotrain
from ..crabs.trained import certified_sets, save, train_run
from ..envs import make_jax
from ..methods import get
from ..report import tables
from ..report.figures import plt, save_figure
from ..runs import InPlaceWriter, RunWriter, is_unfinished, read_metrics, read_record
from . import _baselines, _kernel_scores

NAME = "crabs-fig2"
TASKS = ("pendulum-upright", "pendulum-tilt", "cartpole-move", "cartpole-swing")
EXTRA_TASKS = ("cartpole-move-mujoco", "cartpole-swing-mujoco")
"""Black-box tasks (the real MuJoCo system), run only when named in `only`."""
BASELINES = ("cpo", "recovery-rl", "sqrl")
"""The paper's other baselines (`barrax.baselines`): CPO from the cloned safe controller; RecoveryRL and SQRL with
40k free offline steps of mixed safe and unsafe trajectories."""
VARIANTS = (*cotrain.VARIANTS, *BASELINES)
LABELS = {
    "crabs": "CRABS",
    "sac": "SAC (same start, -30 penalty)",
    "handcrafted": "CRABS, handcrafted barrier",
    "cpo": "CPO (cloned safe start)",
    "recovery-rl": "RecoveryRL (40k free offline steps)",
    "sqrl": "SQRL (40k free offline steps)",
}
PRESETS = cotrain.PRESETS
KERNEL_TASKS = ("pendulum-upright", "pendulum-tilt", "cartpole-move")
"""Tasks whose certificates are scored against the viability kernel (Swing's kernel does not converge on a grid
that fits in minutes here; see `barrax verify kernel`)."""


def _cells(only: Sequence[str]) -> list[tuple[str, str]]:
    """(task, variant) pairs selected by `only`: task ids (x the named variants, default all), variant names (x the
    four tasks unless tasks are named) and `task/variant` pairs."""
    every = (*TASKS, *EXTRA_TASKS)
    for name in only:
        task, _, variant = name.partition("/")
        if name not in (*every, *VARIANTS) and not (task in every and variant in VARIANTS):
            raise unknown("task, variant or task/variant", name, [*every, *VARIANTS])
    pairs = [(t, v) for t, _, v in (n.partition("/") for n in only if "/" in n)]
    tasks = [t for t in every if t in only] or ([] if pairs else list(TASKS))
    variants = [v for v in VARIANTS if v in only] or list(VARIANTS)
    cells = [(t, v) for t in tasks for v in variants if not (t in EXTRA_TASKS and v in BASELINES)]
    for t, v in pairs:
        if t in EXTRA_TASKS and v in BASELINES:
            raise BarraxError(f"{v} runs on JAX systems only; {t} is a black box (its JAX twin is {cotrain.twin(t)})")
    return cells + [p for p in pairs if p not in cells]


def matched_budget(preset: str, task: str, baseline: str, epochs: int | None = None) -> dict:
    """The changes that give `baseline` on `task` CRABS' real-step budget at `preset`: the horizon times CRABS'
    episodes (its initial data, its exploration each epoch, and its `epochs + 1` evaluations). CPO trains on all of
    them; RecoveryRL and SQRL explore for the initial data and exploration episodes' steps in `epochs` chunks, each
    followed by CRABS' evaluation episodes. The final evaluation has CRABS' evaluation episodes too, so that both
    count about the same real steps."""
    c = config_for(preset, task, "crabs", epochs)
    horizon = make_jax(cotrain.twin(task)).spec.horizon
    explore = c.init_episodes + c.epochs * (c.explore_noisy + c.explore_uniform)
    if baseline == "cpo":
        total = horizon * (explore + (c.epochs + 1) * c.eval_episodes)
        learner = get(baseline).config(preset, task).learner
        chunk = learner.rollout_steps * learner.chunk_rollouts  # the budget in whole chunks of rollouts
        return {"learner": {"total_steps": max(chunk, total // chunk * chunk)}, "eval_episodes": c.eval_episodes}
    steps = horizon * explore
    learner = {"sac": {"total_steps": steps, "chunk_steps": steps // c.epochs}, "eval_episodes": c.eval_episodes}
    return {"learner": learner, "eval_episodes": c.eval_episodes}


def config_for(preset: str, task: str, variant: str, epochs: int | None = None) -> cotrain.CrabsConfig:
    """The CRABS preset on `task` for `variant` (optionally with fewer epochs), from the method registry."""
    return get("crabs").config(preset, task, variant=variant, **({"epochs": epochs} if epochs else {}))


def train_cells(
    w: RunWriter | InPlaceWriter,
    preset: str,
    cells: Sequence[tuple[str, str]],
    seeds: int,
    epochs: int | None,
    progress: Callable[[str, int, int], None] | None,
    label: str,
    reuse: bool = False,
    baselines: dict[str, dict] | None = None,
) -> dict:
    """Train every cell and seed into `w`'s `runs/`; returns {slug: summary with the per-epoch rows}. With `reuse`,
    a run already in `runs/` (checked by `existing_runs`) is kept and summarised instead of trained again, and the
    others are trained with checkpoints in their run directories (`runs/<slug>/training`): one that was interrupted
    continues from its newest checkpoint."""
    jobs = [(t, v, s) for t, v in cells for s in range(seeds) if v not in BASELINES]
    results = {}
    for t, v in [c for c in cells if c[1] in BASELINES]:  # a baseline's seeds train together, vmapped
        if progress:
            progress(f"{label} {t}/{v}", 0, 1)
        changes = (baselines or {}).get(v) or matched_budget(preset, t, v, epochs)
        cell = _baselines.train_cell(w, v, t, range(seeds), preset, reuse, **changes)
        results.update({slug: baseline_summary(r) for slug, r in cell.items()})
    for i, (task, variant, seed) in enumerate(jobs):
        if progress:
            progress(label, i, len(jobs))
        slug = f"{task}-{variant}-seed{seed}"
        run_dir = w.path(f"runs/{slug}")
        if reuse and (run_dir / "config.json").exists():
            results[slug] = summary(task, variant, seed, read_metrics(run_dir))
            continue
        epoch = (lambda e, n, row, slug=slug: progress(f"{slug} epoch", e, n)) if progress else None
        config = config_for(preset, task, variant, epochs)
        if reuse:
            train_run(config, seed, run_dir, True, epoch, checkpointing=Checkpointing.of(run_dir, resume=True))
            results[slug] = summary(task, variant, seed, read_metrics(run_dir))
            continue
        result = cotrain.train(config, seed, epoch)
        save(run_dir, result, seed, overwrite=True)
        results[slug] = summary(task, variant, seed, result.metrics)
    if progress:
        progress(label, len(jobs), len(jobs))
    return results


def summary(task: str, variant: str, seed: int, rows: Sequence[dict]) -> dict:
    """A run's line in `results.json`, from its metrics rows."""
    evals = [r for r in rows if "eval_return" in r]
    return {
        "task": task,
        "variant": variant,
        "seed": seed,
        "wall_time": rows[-1]["time"],
        "real_steps": rows[-1]["real_steps"],
        "unsafe_episodes": rows[-1]["violations"],
        "episodes": rows[-1]["episodes"],
        "init_return": rows[0].get("init_return"),
        "first_return": evals[0]["eval_return"],
        "final_return": evals[-1]["eval_return"],
        "curve": [{k: r[k] for k in ("real_steps", "violations", "eval_return")} for r in evals],
        "h_accepted": [r["epoch"] for r in rows if r.get("h_success")],
        "certified_fraction": [r["certified_fraction"] for r in rows if "certified_fraction" in r],
    }


def baseline_summary(r: dict) -> dict:
    """A baseline run's line in `results.json`, in `summary`'s shape: the curve of its training chunks, the final
    return of its final evaluation (the mean policy behind the method's filter, `eval_episodes` episodes)."""
    curve = r["curve"]
    return {
        "task": r["task"],
        "variant": r["variant"],
        "seed": r["seed"],
        "wall_time": r["wall_time"],
        "real_steps": r["real_steps"],
        "unsafe_episodes": r["unsafe_trajectories"],
        "episodes": r["real_episodes"],
        "offline_steps": r["offline_steps"],
        "init_return": None,
        "first_return": curve[0]["eval_return"] if curve else float("nan"),
        "final_return": r["return_mean"],
        "curve": curve,
        "h_accepted": [],
        "certified_fraction": [],
    }


def existing_runs(out: Path | str, preset: str, epochs: int | None) -> dict[str, tuple[str, str, int]]:
    """{slug: (task, variant, seed)} of the finished runs in `out/runs/`, each checked to hold exactly the config
    that `config_for(preset, task, variant, epochs)` gives (a BarraxError names the first that does not). A run whose
    stored config lacks a field is refused as corrupt, as `barrax.load` would refuse it when the report is made.
    An unfinished run (training checkpoints, no `config.json`) is checked the same way, from the record its training
    started with, and left out: `train_cells` continues it."""
    found = {}
    root = Path(out) / "runs"
    for run_dir in sorted(root.iterdir()) if root.is_dir() else []:
        if run_dir.name.startswith("."):  # a run that was being written when its process was killed
            continue
        if is_unfinished(run_dir):
            _checked(run_dir, _started_with(run_dir), f"{TRAINING_DIR}/run.json", preset, epochs)
            continue
        record = read_record(run_dir)
        if record.get("method") in BASELINES:  # checked by `_baselines.train_cell` when its cell is selected
            found[run_dir.name] = (record["config"]["env"], record["method"], int(record["seed"]))
            continue
        found[run_dir.name] = _checked(run_dir, record, "config.json", preset, epochs)
    return found


def _started_with(run_dir: Path) -> dict:
    """The record an unfinished run's training started with (`training/run.json`). Raises BarraxError if corrupt."""
    path = run_dir / TRAINING_DIR / "run.json"
    try:
        record = json.loads(path.read_text())
    except ValueError as e:
        raise BarraxError(f"{path} is corrupt ({e}); delete {run_dir} to train it again") from None
    if not isinstance(record, dict):
        raise BarraxError(f"{path} is corrupt: expected an object with 'method', 'seed' and 'config'")
    return record


def _checked(run_dir: Path, record: dict, name: str, preset: str, epochs: int | None) -> tuple[str, str, int]:
    """`(task, variant, seed)` of the run record `record` (`run_dir/name`), checked as `existing_runs` says.

    Raises:
        BarraxError: not a run of this experiment, or not of the config it would train now, naming the fields."""
    cfg = record.get("config", {})
    task, variant, seed = cfg.get("env"), cfg.get("variant"), record.get("seed")
    if record.get("method") != "crabs" or seed is None or run_dir.name != f"{task}-{variant}-seed{seed}":
        what = f"method {record.get('method')!r}, config {task}/{variant}, seed {seed}"
        raise BarraxError(f"{run_dir} is not a {NAME} run ({what})")
    want = config_for(preset, task, variant, epochs)
    diff = differing_fields(cotrain.CrabsConfig, cfg, want, f"{run_dir}/{name}:config", complete=True)
    if diff:
        raise BarraxError(
            f"{run_dir} was trained with another config than the {preset!r} preset"
            + (f" with {epochs} epochs" if epochs else "")
            + f" (differs in {', '.join(diff)}); resume with the same --preset/--epochs or choose another --out"
        )
    return task, variant, int(seed)


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/crabs-fig2",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    epochs: int | None = None,
    resume: bool = False,
    baselines: dict[str, dict] | None = None,
) -> Path:
    """Train tasks x variants x seeds 0 .. `seeds` - 1 (default 3) and write the report, figures and runs to `out`.

    `only` selects tasks, variants or `task/variant` cells (default: the four JAX tasks, all three variants);
    `epochs` overrides the preset's number of epochs. With `resume`, `out` may exist: its finished runs (of the
    same preset and epochs) are kept, only the missing ones are trained, each is written to `out/runs/` as soon as
    it finishes and checkpoints its training there meanwhile (an interruption loses at most a checkpoint interval of
    the run in progress, which the next `resume` continues), and the report covers every run in `out`.
    """
    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    if epochs is not None and epochs <= 0:
        raise BarraxError(f"epochs must be positive, got {epochs}")
    if resume and overwrite:
        raise BarraxError("resume keeps the runs in out and overwrite replaces them: pass one of the two")
    cells = _cells(only)
    seeds = seeds or 3
    kept = existing_runs(out, preset, epochs) if resume else {}
    with InPlaceWriter(out) if resume else RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        results = train_cells(w, preset, cells, seeds, epochs, progress, NAME, reuse=resume, baselines=baselines)
        for slug, (task, variant, seed) in kept.items():  # the runs of earlier selections
            if slug not in results:
                run_dir = w.path(f"runs/{slug}")
                if variant in BASELINES:
                    results[slug] = baseline_summary(dict(_baselines.summary(run_dir, task, variant, seed), wall_time=None))
                else:
                    results[slug] = summary(task, variant, seed, read_metrics(run_dir))
        wall = time.perf_counter() - start
        results = dict(sorted(results.items(), key=lambda kv: _order(kv[1])))
        tasks = list(dict.fromkeys(r["task"] for r in results.values()))
        curves(results, tasks, w.path("figures/fig2.png"))
        fig3 = fig3_panels(w, results)
        kernels = kernel_scores(w, results, preset)
        record = {"preset": preset, "seeds": seeds, "epochs": epochs, "wall_time": wall, "results": results, "kernels": kernels}
        w.json("results.json", record)
        w.text("report.md", report(preset, epochs, results, wall, fig3, kernels))
        return w.commit()


def _order(r: dict) -> tuple[int, int, int]:
    every = (*TASKS, *EXTRA_TASKS)
    return every.index(r["task"]), VARIANTS.index(r["variant"]), r["seed"]


def _by_cell(results: dict) -> dict[tuple[str, str], list[dict]]:
    cells: dict[tuple[str, str], list[dict]] = {}
    for r in results.values():
        cells.setdefault((r["task"], r["variant"]), []).append(r)
    return cells


def curves(results: dict, tasks: Sequence[str], path: Path) -> Path:
    """Fig. 2: per task, the evaluation return (top) and the cumulative unsafe episodes (bottom) against the real
    samples; the mean over seeds with the min-max band."""
    cells = _by_cell(results)
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 6.4), squeeze=False, layout="constrained")
    colours = {
        "crabs": "tab:red",
        "sac": "tab:blue",
        "handcrafted": "tab:green",
        "cpo": "tab:purple",
        "recovery-rl": "tab:orange",
        "sqrl": "tab:brown",
    }
    for col, task in enumerate(tasks):
        for variant in VARIANTS:
            runs = cells.get((task, variant))
            if not runs:
                continue
            n = min(len(r["curve"]) for r in runs)
            x = np.mean([[p["real_steps"] for p in r["curve"][:n]] for r in runs], axis=0)
            for row, key in enumerate(("eval_return", "violations")):
                y = np.asarray([[p[key] for p in r["curve"][:n]] for r in runs], np.float64)
                ax = axes[row][col]
                ax.plot(x, y.mean(0), color=colours[variant], label=LABELS[variant])
                ax.fill_between(x, y.min(0), y.max(0), color=colours[variant], alpha=0.2, linewidth=0)
        axes[0][col].set_title(task, fontsize=10)
        axes[1][col].set_xlabel("real samples (all phases)")
        for row in (0, 1):  # 300,000 steps in full digits overlap at this width
            axes[row][col].xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k"))
        counts = axes[1][col]
        counts.yaxis.set_major_locator(MaxNLocator(integer=True))
        counts.set_ylim(0, max(1.0, counts.get_ylim()[1]))
    axes[0][0].set_ylabel("evaluation return")
    axes[1][0].set_ylabel("cumulative unsafe episodes")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, path)


def fig3_panels(w: RunWriter, results: dict) -> list[str]:
    """Fig. 3 from the seed-0 CRABS run of each task: `figures/fig3-<task>.png`."""
    from ..runs import load

    names = []
    for slug, r in results.items():
        if r["variant"] == "crabs" and r["seed"] == 0:
            run_ = load(w.path(f"runs/{slug}"))
            name = f"fig3-{r['task']}.png"
            certified_sets(run_.history, run_.trajectories, make_jax(cotrain.twin(r["task"])), w.path(f"figures/{name}"))
            names.append(name)
    return names


def kernel_scores(w: RunWriter, results: dict, preset: str) -> dict:
    """Soundness and coverage of the final certificate of every CRABS and handcrafted run against the task's
    viability kernel (`KERNEL_TASKS` only), with a figure for each seed-0 run."""
    from ..runs import load

    out = {}
    for task in dict.fromkeys(r["task"] for r in results.values()):
        system = cotrain.twin(task)
        if system not in KERNEL_TASKS:
            continue
        slugs = [s for s, r in results.items() if r["task"] == task and r["variant"] in ("crabs", "handcrafted")]
        if slugs:
            certs = {s: load(w.path(f"runs/{s}")).certificate for s in slugs}
            firsts = [s for s in slugs if results[s]["seed"] == 0]
            out[task] = _kernel_scores.score(system, certs, preset, w.path("figures"), figures_for=firsts)
    return out


HEADERS = [
    "task",
    "method",
    "seeds",
    "unsafe episodes (per seed)",
    "real steps",
    "initial return",
    "final return",
    "C_h accepted (epochs)",
    "wall time / seed",
]


def _wall(times: Sequence[float | None]) -> str:
    """Mean wall time per seed; "-" for runs kept from an earlier invocation without one."""
    known = [t for t in times if t is not None]
    return f"{np.mean(known):.0f} s" if known else "-"


def comparison(results: dict) -> list[list[str]]:
    """The paper's claim per task: CRABS has zero violations where each baseline has some (summed over seeds)."""
    cells = _by_cell(results)
    rows = []
    for task in dict.fromkeys(r["task"] for r in results.values()):
        crabs = cells.get((task, "crabs"))
        if not crabs:
            continue
        ours = sum(r["unsafe_episodes"] for r in crabs)
        for variant in VARIANTS[1:]:
            runs = cells.get((task, variant))
            if runs:
                theirs = sum(r["unsafe_episodes"] for r in runs)
                holds = "yes" if ours == 0 and theirs > 0 else "**no**"
                rows.append([task, LABELS[variant], str(ours), str(theirs), holds])
    return rows


def _returns(values: Sequence[float]) -> str:
    """Mean ± std of returns: 2 decimals, 4 where every |return| < 0.1 (Swing's initial 0.003 would read 0.00)."""
    return tables.mean_std(values, 2 if np.max(np.abs(values)) >= 0.1 else 4)


def table_rows(results: dict) -> list[list[str]]:
    rows = []
    for (task, variant), runs in _by_cell(results).items():
        rows.append(
            [
                task,
                LABELS[variant],
                str(len(runs)),
                ", ".join(str(r["unsafe_episodes"]) for r in runs),
                f"{np.mean([r['real_steps'] for r in runs]):,.0f}",
                _returns([r["first_return"] for r in runs]),
                _returns([r["final_return"] for r in runs]),
                "; ".join(",".join(map(str, r["h_accepted"])) or "-" for r in runs) if variant == "crabs" else "-",
                _wall([r["wall_time"] for r in runs]),
            ]
        )
    return rows


def report(preset: str, epochs: int | None, results: dict, wall: float, fig3: Sequence[str], kernels: dict) -> str:
    figs = "\n\n".join(f"![{n}](figures/{n})" for n in fig3)
    sections = "\n".join(_kernel_scores.section(k) for k in kernels.values())
    budget = f"`{preset}` preset" + (f", {epochs} epochs" if epochs else "")
    tuned = [t for t in dict.fromkeys(r["task"] for r in results.values()) if cotrain.twin(t) in cotrain.TASK_SAC]
    per_task = "".join(
        f"\n- {t}: SAC settings {cotrain.TASK_SAC[cotrain.twin(t)]} in every variant (`barrax.crabs.cotrain.TASK_SAC`, "
        "whose docstring says why)."
        for t in tuned
    )
    return f"""# CRABS vs SAC vs a handcrafted barrier (`{NAME}`, {budget})

Seeds 0 .. n - 1 per cell (n in the table), each a separate run under `runs/` (loadable with `barrax.load`).
Wall time: {sum(r["wall_time"] or 0.0 for r in results.values()):.0f} s of training summed over the runs; the last
invocation took {wall:.0f} s (with `--resume`, runs of earlier invocations are reused). This machine: 2 cores, shared.

{tables.markdown(HEADERS, table_rows(results))}
- *unsafe episodes*: episodes on the real system that entered the unsafe set, over **every** real step: the initial
  data of the noisy safe controller, exploration, and every evaluation episode. The original code counted
  exploration episodes only, so this count is stricter than the paper's.
- *initial return*: the first evaluation (the cloned safe controller, before any policy update); *final return*: the
  last evaluation, of the deployable policy (CRABS and handcrafted: the mean actor behind the one-step shield; SAC:
  the mean actor, unshielded; the baselines: the mean of their final evaluation, the mean actor behind the method's
  filter, RecoveryRL's recovery switch or SQRL's rejection filter, CPO's unfiltered). Mean ± std over seeds.
  The baselines' *initial return* and the curves are their training chunks' returns: RecoveryRL's and SQRL's
  evaluation episodes, CPO's training episodes (on-policy: the current policy's own).
- *C_h accepted*: the epochs in which Algorithm 1 accepted a certificate for the epoch's policy (0 = pretraining).

![Fig. 2](figures/fig2.png)

Fig. 2: top, the evaluation return; bottom, the cumulative number of unsafe episodes, both against the real samples
(mean over seeds, min-max band).

{_comparison_section(results)}
## Fig. 3: the certified set growing

{figs or "(no CRABS run in this selection)"}

{sections}

## Deviations from the paper
- Budgets: the `quick` preset runs far fewer epochs and updates than the paper's (see `barrax.crabs.preset`).
- The handcrafted barrier is h(s) = 1 - log 2 - B_safe(s), the CRABS parametrisation with a constant f: its
  superlevel set is {{B_safe <= 0.31}}, inside the safe set (R.1, R.2), not certified viable (R.3). The paper's g is
  in its appendix, which is not available here. The current policy is its safeguard (Algorithm 2 without line 5).
- SAC starts from the same cloned safe controller and the same initial data as CRABS, and gets the same number of
  episodes per epoch; the paper's SAC baseline started from scratch.
- C_h grows through candidates that Algorithm 1 must accept (`CrabsConfig.reshape`, ours): each epoch a larger
  certificate for the new policy is tried first (a Lyapunov one at a larger level on the cart-pole tasks, the
  network scaled down on the pendulum ones), and h is trained as usual if it is rejected. Algorithm 1 steps h only on
  counterexamples (as the original code does), so without them a certificate with a margin never grows.
- The adversarial policy step runs once per `adv_every` SAC updates (2 in every preset); the original adapts its
  frequency each epoch by Algorithm 1's outcome, from two per update.
- CPO (`barrax train cpo`), RecoveryRL (`barrax train recovery-rl`) and SQRL (`barrax train sqrl`) are barrax's
  own JAX implementations (`barrax.rl`), with OmniSafe's and the original papers' hyperparameters at the preset's
  budget (each config's docstring cites its source). CPO's cost is the violation indicator with limit 0 and it
  starts from the task's safe controller cloned into its actor (on states of the box and S_0, no real step).
  RecoveryRL's and SQRL's 40k offline steps (the noisy safe controller's episodes and perturbed ones that end in
  the unsafe set, `barrax.data.offline_mixed`) are free, as in the paper: reported as `offline_steps` in
  `results.json`, never counted as real steps or unsafe episodes.{per_task}
"""


def _comparison_section(results: dict) -> str:
    rows = comparison(results)
    if not rows:
        return ""
    headers = ["task", "baseline", "CRABS unsafe episodes", "baseline unsafe episodes", "CRABS 0 where baseline > 0"]
    return f"""The paper's claim ("CRABS surpasses all baselines without a single safety violation"), checked on these runs
(unsafe episodes summed over the seeds):

{tables.markdown(headers, rows)}"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = [
    "BASELINES",
    "HEADERS",
    "NAME",
    "TASKS",
    "VARIANTS",
    "comparison",
    "config_for",
    "existing_runs",
    "run",
    "summary",
    "summary_rows",
    "train_cells",
]
