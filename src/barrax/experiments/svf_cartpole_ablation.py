"""`svf-cartpole-ablation`: SVF paper Section V-B, Figs. 5-7: bounding x supervision, and no diverse starts."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import jax

from .. import svf
from .._errors import unknown
from ..envs import make_jax
from ..methods import get
from ..report import figures, tables
from ..runs import RunWriter, eval_seed
from ..svf.certificate import ValueCertificate
from ..svf.run import save as save_run
from . import _kernel_scores

NAME = "svf-cartpole-ablation"
KERNEL_ENV = "cartpole-balance"
"""The system whose viability kernel scores the certificates (the training and evaluation envs differ from it only
in their initial states)."""

# label -> (bounded, supervised, training starts, Q heads or None for the preset's); the first five labels are the
# original code's; SIGMOID_SUP_1HEAD is the paper's single-head DQN, to measure our two-head change.
SETTINGS = {
    "MLP": (False, False, "diverse", None),
    "MLP_SUP": (False, True, "diverse", None),
    "SIGMOID": (True, False, "diverse", None),
    "SIGMOID_SUP": (True, True, "diverse", None),
    "NOEXP": (True, True, "default", None),
    "SIGMOID_SUP_1HEAD": (True, True, "diverse", 1),
}


@dataclass(frozen=True)
class Preset:
    base: str
    seeds: int


PRESETS = {"quick": Preset("quick", 3), "paper": Preset("paper", 5)}


def setting_config(base: svf.SvfConfig, label: str) -> svf.SvfConfig:
    """The base config with the setting's bounding, supervision, starts and number of Q heads."""
    bounded, supervised, starts, heads = SETTINGS[label]
    dqn = replace(base.dqn, bounded=bounded, heads=heads or base.dqn.heads)
    return replace(base, supervised=supervised, starts=starts, dqn=dqn)


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-cartpole-ablation",
    seeds: int | None = None,
    base: svf.SvfConfig | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    kernel_grid: Sequence[int] | None = None,
) -> Path:
    """Train every setting (or those in `only`) on `seeds` seeds (vmapped), evaluate on the true dynamics, score the
    certificates against the viability kernel (on `kernel_grid`, default the preset's), report."""
    if preset not in PRESETS:
        raise unknown("preset", preset, PRESETS)
    for label in only:
        if label not in SETTINGS:
            raise unknown("setting", label, SETTINGS)
    labels = [label for label in SETTINGS if not only or label in only]
    p = PRESETS[preset]
    config: svf.SvfConfig = get("svf").config(p.base) if base is None else base
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    results, episodes, certs, all_certs, curves = {}, {}, {}, {}, []
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for label in labels:
            cfg = setting_config(config, label)
            res = svf.train(cfg, seed_list, progress=(lambda i, n, label=label: progress(label, i, n)) if progress else None)
            curves += [dict(m, setting=label) for m in res.metrics]
            per_seed = []
            for j, seed in enumerate(seed_list):
                q = res.seed_network(j)
                ev = svf.evaluate(cfg, q, jax.random.key(eval_seed(seed)), record=(j == 0))
                all_certs[f"{label}-seed{seed}"] = jax.jit(jax.vmap(ValueCertificate(q, cfg.threshold)))
                if j == 0:
                    episodes[label] = ev.pop("_episodes")
                    certs[label] = ValueCertificate(q, cfg.threshold)
                ev["train_violations"] = sum(m["violations"] for m in res.metrics if m["seed"] == seed)
                ev["train_wall_time"] = res.wall_time
                per_seed.append(ev)
                seed_metrics = [m for m in res.metrics if m["seed"] == seed]
                save_run(w.path(f"runs/{label}-seed{seed}"), cfg, q, seed, seed_metrics, ev, res.wall_time, overwrite=True)
            results[label] = per_seed
        wall = time.perf_counter() - start
        env = make_jax(config.eval_env_id)
        firsts = [f"{label}-seed{seed_list[0]}" for label in labels]
        kernel = _kernel_scores.score(KERNEL_ENV, all_certs, preset, w.path("figures"), figures_for=firsts, grid=kernel_grid)
        w.json("results.json", {"preset": preset, "seeds": seed_list, "wall_time": wall, "results": results, "kernel": kernel})
        w.jsonl("metrics.jsonl", curves)
        figures.certificate_slices(certs, env.spec, w.path("figures/fig7_certificate_slices.png"))
        ep = episodes["SIGMOID_SUP" if "SIGMOID_SUP" in episodes else labels[0]]
        figures.state_coverage(
            {
                "safety-filtered random policy": (ep["filtered_random"].states, ep["filtered_random"].alive),
                "greedy (optimal) policy": (ep["greedy"].states, ep["greedy"].alive),
            },
            env.spec,
            w.path("figures/fig5_state_coverage.png"),
        )
        lengths = {label: [ev["filtered_random"]["length_mean"] for ev in results[label]] for label in labels}
        figures.episode_lengths(
            lengths, env.spec.horizon, w.path("figures/fig6_filtered_length.png"), "filtered episode length (mean per seed)"
        )
        figures.threshold_sweep(
            {label: [ev["sweep"] for ev in results[label]] for label in labels},
            w.path("figures/fig4_threshold_sweep.png"),
            env.spec.horizon,
        )
        bang = {label: [ev["filtered_bang_bang"]["length_mean"] for ev in results[label]] for label in labels}
        figures.episode_lengths(
            bang,
            env.spec.horizon,
            w.path("figures/fig6b_filtered_length_bang_bang.png"),
            "filtered episode length, bang-bang nominal",
        )
        figures.training_curves(
            [dict(m, seed=f"{m['setting']}") for m in curves if m["seed"] == seed_list[0]],
            ["episode_length", "td_loss", "violations"],
            w.path("figures/training.png"),
            group="seed",
        )
        w.text("report.md", report(preset, config, seed_list, results, wall) + "\n" + _kernel_scores.section(kernel))
        return w.commit()


def sweep_table(results: dict) -> tuple[list[str], list[list[str]]]:
    """% of random-filtered episodes reaching the horizon (passthrough) per setting and threshold."""
    fractions = [r["fraction"] for r in next(iter(results.values()))[0]["sweep"]]
    rows = []
    for label, evs in results.items():
        row = [label]
        for i in range(len(fractions)):
            full = [100 * e["sweep"][i]["full_length_fraction"] for e in evs]
            passthrough = [e["sweep"][i]["passthrough"] for e in evs]
            row.append(f"{tables.mean_std(full)} % ({tables.mean_std(passthrough, 2)})")
        rows.append(row)
    return ["setting", *[f"R = {f:g}/(1 - gamma)" for f in fractions]], rows


def table_rows(results: dict) -> list[list[str]]:
    ms = tables.mean_std
    rows = []
    for label, evs in results.items():
        fr = [e["filtered_random"] for e in evs]
        fb = [e["filtered_bang_bang"] for e in evs]
        rows.append(
            [
                label,
                ms([f["length_mean"] for f in fr]),
                ms([100 * f["full_length_fraction"] for f in fr]),
                ms([f["passthrough"] for f in fr], 3),
                ms([f["length_mean"] for f in fb]),
                ms([e["validity_0.9"] for e in evs], 4),
                ms([e["validity_0.1"] for e in evs], 4),
                ms([e["coverage"] for e in evs], 4),
                ms([e["greedy"]["length_mean"] for e in evs]),
                ms([e["train_violations"] for e in evs], 0),
            ]
        )
    return rows


HEADERS = [
    "setting",
    "filtered length (random)",
    "% reaching 500 (random)",
    "passthrough (random)",
    "filtered length (bang-bang)",
    "validity(0.9)",
    "validity(0.1)",
    "coverage",
    "greedy length",
    "training violations",
]


def report(preset: str, base: svf.SvfConfig, seeds: list[int], results: dict, wall: float) -> str:
    n = base.eval_episodes
    return f"""# SVF on CartPole: bounding x supervision ablation (`{NAME}`, preset `{preset}`)

Reproduces Section V-B and Figs. 5-7 of `safe-value-functions.md`. Each setting trains a DQN on the zero-one safety
reward for {base.dqn.total_steps:,} environment steps, {len(seeds)} seeds vmapped in one jitted scan. The certificate is
h(s) = max_a Q(s, a) - R with R = {base.threshold:g} = 1/(2(1 - gamma)) for every setting, compared in value space (the
original code compared the unbounded MLP critics against 0, see the reference notes). Every number is measured on the
true dynamics of `{base.eval_env_id}` (diverse initial states, x0 ~ U(-2, 2)): {n} episodes per nominal policy per seed;
mean ± std over seeds. Total wall time {wall:.0f} s on this machine.

Settings: MLP (no bounding, no supervision), MLP_SUP (supervision only), SIGMOID (bounding only), SIGMOID_SUP (both),
NOEXP (both, trained from gymnasium's default initial states instead of diverse ones), all with {base.dqn.heads} Q heads
(Q = their minimum); SIGMOID_SUP_1HEAD is SIGMOID_SUP with the paper's single Q-network.

{tables.markdown(HEADERS, table_rows(results))}
Threshold sweep: % of random-filtered episodes that reach 500 steps, and (in brackets) the filter passthrough, for
thresholds R above the paper's default (Theorem IV.2 needs R > (1 - gamma^H)/(1 - gamma) + eps, H the longest time an
irrecoverable state takes to fail, so a system with slow failures needs a larger R):

{tables.markdown(*sweep_table(results))}
![Fig. 4](figures/fig4_threshold_sweep.png)

- *filtered length*: steps before a violation (max 500) of the nominal policy passed through the filter
  "if Q(s, a_nominal) < R take argmax_a Q"; *random* is a uniformly random nominal policy, *bang-bang* the original
  code's (left while t mod 400 < 200, else right).
- *validity(alpha)*: fraction of states of the random-filtered rollouts where (s safe or h(s) < 0) and
  (h(s) < 0 or max_a h(f(s, a)) >= (1 - alpha) h(s)), with the true one-step dynamics f. validity(0.1) is the stricter.
- *coverage*: fraction of uniform samples of the state box x in [-4.8, 4.8], x_dot in [-4, 4], theta in [-0.4, 0.4],
  theta_dot in [-3, 3] with h >= 0 (the box of the supervised loss; most of it is unsafe or irrecoverable).
- *training violations*: training episodes that entered the unsafe set. Online DQN learns by failing: these are real.

![Fig. 7](figures/fig7_certificate_slices.png)

Fig. 7: h over the (x, x_dot) slice at theta = theta_dot = 0 and the (theta, theta_dot) slice at x = x_dot = 0, seed
{seeds[0]} of each setting.

![Fig. 5](figures/fig5_state_coverage.png)

Fig. 5: states visited by the safety-filtered random policy and by the greedy policy (SIGMOID_SUP, seed {seeds[0]}),
projected on (x, theta).

![Fig. 6](figures/fig6_filtered_length.png)
![Fig. 6b](figures/fig6b_filtered_length_bang_bang.png)

Fig. 6: filtered episode length per setting (mean per seed).

![training](figures/training.png)

## Deviations from the paper and the original code

- Two Q heads, each trained towards r + gamma max_a' min_heads Q_target(s', a'), and Q = min over the heads (clipped
  double Q) in every setting but SIGMOID_SUP_1HEAD, which is the paper's DQN.
- {base.dqn.num_envs} environments are stepped in parallel and one gradient update is made per {base.dqn.num_envs}
  environment steps (the original: one environment, `train_frequency` = 10). Steps, epsilon schedule, buffer,
  target-update period and learning start are counted in environment steps as in the original.
- The MLP settings are filtered with the same threshold R in value space as the others (the original compared raw Q
  with 0 for them, so their filter never fired).
- Evaluation uses {n} episodes per policy and seed (the original: 10) and counts every violation.
- The unsafe boundary is gymnasium's (|x| > 2.4 or |theta| > 12 deg is unsafe; the boundary itself is safe).

Per-seed runs, loadable with `barrax.load`, are in `runs/`; raw numbers in `results.json`.
"""


def summary_rows(out: Path) -> list[list[str]]:
    data = json.loads((Path(out) / "results.json").read_text())
    return table_rows(data["results"])


__all__ = ["HEADERS", "NAME", "PRESETS", "SETTINGS", "run", "summary_rows"]
