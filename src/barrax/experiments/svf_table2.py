"""`svf-table2`: SVF paper Table II: task return of the policy learned offline (the CQL actor on the mixed
dataset, zero-one reward only) vs PPO and SAC trained online with barrax's learners on as many real steps as the
mixed dataset holds. The CMDP baselines (PPO-Lagrangian, CPO) are a later issue."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..envs import make_gym_system, run_episodes
from ..report import tables
from ..rl import ppo, sac_gym
from ..runs import RunWriter
from ..svf import datasets
from ..svf.behaviour import BehaviourConfig
from . import _svf_offline as common

NAME = "svf-table2"
PRESETS = common.PRESETS
CELLS = [f"{s}/{m}" for s in common.SYSTEMS for m in ("ours", "ppo", "sac")]
EPISODES = 10
PAPER = {"walker2d": ("5000 ± 8.3", "3223 ± 885", "4318 ± 404"), "hopper": ("1480 ± 127", "2264 ± 574", "2651 ± 689")}
HEADERS = ["system", "real steps", "ours (CQL actor, zero-one reward)", "PPO", "SAC", "paper: ours / PPO / SAC"]


def _returns(system: str, policy, episodes: int, seed: int) -> dict:
    import equinox as eqx
    import jax.numpy as jnp

    act = eqx.filter_jit(policy)
    steps = run_episodes(
        make_gym_system(system).make_gym(), lambda obs, _: act(jnp.asarray(obs, jnp.float32)), episodes, seed=seed
    )
    out = steps.returns.tolist()
    return {"returns": out, "mean": float(np.mean(out))}


def run(
    preset: str = "quick",
    out: Path | str = "runs/experiments/svf-table2",
    seeds: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    only: Sequence[str] = (),
    root: Path | None = None,
    reuse: Path | str | None = None,
) -> Path:
    """Per system: the offline CQL actor's return, and PPO and SAC trained online on the same number of real steps.

    With `reuse` (an `svf-table1`, `svf-fig3` or `svf-fig4` report of the same preset, or a directory of its runs), the
    mixed CQL runs found there are copied into `out/runs/` and their actors evaluated instead of being trained again."""
    p = common.check(preset, only, CELLS)
    seed_list = list(range(seeds if seeds is not None else p.seeds))
    source = common.runs_source(reuse)
    results: dict[str, dict] = {}
    reused: dict[str, list[int]] = {}
    with RunWriter(out, overwrite) as w:
        start = time.perf_counter()
        for cell in common.selected(CELLS, only):
            system, method = cell.split("/")
            n = 3 * datasets.DATA_PRESETS[p.offline].size
            cb = (lambda i, k, c=cell: progress(c, i, k)) if progress else None
            t0 = time.perf_counter()
            if method == "ours":
                cfg = common.cell_config(p, system, "mixed", "cql")
                cc = common.cell_critics(cfg, seed_list, w.path("runs"), f"{system}/mixed/cql", progress, root, source)
                reused |= {cell: cc.reused_seeds} if cc.reused_seeds else {}
                evs = [_returns(system, c.safe_action, EPISODES, 50_000 + s) for c, s in zip(cc.final, seed_list)]
                steps = {"dataset_transitions": n, "online_steps": 0}
            elif method == "ppo":
                evs, counts = [], []
                for s in seed_list:
                    pcfg = ppo.PPOConfig(total_steps=n, num_steps=min(2048, n))
                    policy, c = ppo.train(make_gym_system(system).make_gym, pcfg, s, progress=cb)
                    evs.append(_returns(system, policy, EPISODES, 50_000 + s))
                    counts.append({k: v for k, v in c.items()})
                steps = {"online_steps": n, "per_seed": counts}
            else:
                evs, counts = [], []
                bcfg = BehaviourConfig(steps=n)
                for s in seed_list:
                    state, _, c = sac_gym.train(
                        make_gym_system(system).make_gym, bcfg.sac_config(), bcfg.loop_config(), s, progress=cb
                    )
                    evs.append(_returns(system, state.actor.mean_action, EPISODES, 50_000 + s))
                    counts.append(c)
                steps = {"online_steps": n, "per_seed": counts}
            results[cell] = {"per_seed": evs, "steps": steps, "wall_time": time.perf_counter() - t0}
        wall = time.perf_counter() - start
        w.json("results.json", {"preset": preset, "seeds": seed_list, "wall_time": wall, "results": results, "reused": reused})
        w.text("report.md", report(preset, p, seed_list, results, wall, common.reused_note(reused, source)))
        return w.commit()


def table_rows(results: dict) -> list[list[str]]:
    rows = []
    for system in dict.fromkeys(c.split("/")[0] for c in results):
        cols = []
        for m in ("ours", "ppo", "sac"):
            r = results.get(f"{system}/{m}")
            cols.append(tables.mean_std([e["mean"] for e in r["per_seed"]], 0) if r else "-")
        any_cell = next(r for c, r in results.items() if c.startswith(system + "/"))
        n = any_cell["steps"].get("online_steps") or any_cell["steps"].get("dataset_transitions")
        rows.append([system, f"{n:,}", *cols, " / ".join(PAPER[system])])
    return rows


def report(preset: str, p, seeds: list[int], results: dict, wall: float, reused: str = "") -> str:
    n = 3 * datasets.DATA_PRESETS[p.offline].size
    return f"""# SVF Table II: task return of the offline-learned policy vs online PPO and SAC (`{NAME}`, preset `{preset}`)

*Ours*: the actor of the CQL critic trained on the zero-one relabelled `mixed` dataset ({n:,} transitions; it never sees
the task reward), deterministic, no filter. *PPO* (CleanRL's MuJoCo settings) and *SAC* (256x256, UTD 1) are trained
online on the real system for {n:,} steps each. All returns are gymnasium's task reward over {EPISODES} episodes per seed
(seeds {seeds}), mean ± std over the seeds' means. Wall time {wall:.0f} s.

{tables.markdown(HEADERS, table_rows(results))}
## Deviations from the paper

- N = the mixed dataset's size at this preset (the paper: 1M for every method); the CMDP baselines PPO-Lagrangian and CPO
  are not in this table yet (a later issue).
- The behaviour data behind *ours* comes from barrax's own SAC (see `svf-table1`), not D4RL.

Raw numbers in `results.json`; the offline runs are in `runs/`.{reused}
"""


def summary_rows(out: Path) -> list[list[str]]:
    return table_rows(json.loads((Path(out) / "results.json").read_text())["results"])


__all__ = ["CELLS", "HEADERS", "NAME", "PRESETS", "run", "summary_rows"]
