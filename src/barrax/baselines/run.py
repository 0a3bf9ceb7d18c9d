"""Baseline runs: a `barrax.rl` learner trained on a JAX system, evaluated on the true system, written and restored.

One `Baseline` per method is its run module for the registry (`barrax.methods`): `train_run`, `train_runs` (seeds
vmapped in one program), `restore`, `summary` and `progress_note`. A run directory holds `config.json`,
`metrics.jsonl` (one row per training chunk: cumulative real steps, episodes, violations and unsafe episodes, the
chunk's episode return and cost, the learner's own values), `eval.json` (the final evaluation and every count),
`checkpoint.eqx` (the deployable networks), `report.md` and `figures/training.png`; with checkpoints, `training/`.

Counting: every training step on the real system is counted (the learners count them, evaluation episodes
included); the final evaluation's `eval_episodes` episodes are added; free offline data (RecoveryRL, SQRL) is
reported as `offline_steps`, never as real steps, as the CRABS paper gives it.

Restored (`barrax.load`): `.policy(obs)`, the deployable policy (the actor's mean); `.filter(key, obs, a)`, the
safety-critic methods' fail-closed filter (RecoveryRL's recovery switch, SQRL's rejection filter); `.certificate`
and, for the CMDP methods, `.filter`, raise a BarraxError: they have none, and a filter that passes what it cannot
judge would be worse than none.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..checkpoints import Checkpointing, begin
from ..envs import SafeEnv, make_jax
from ..evaluate import rollout
from ..report import figures, tables
from ..rl import cpo, focops, onpolicy, ppo_lag, recovery_rl, sqrl
from ..runs import Run, RunWriter, eval_seed, read_checkpoint, read_config, record, seed_runs, writer
from . import costs
from .config import CPORunConfig, FOCOPSRunConfig, PPOLagRunConfig, RecoveryRLRunConfig, SQRLRunConfig
from .continuing import ContinuingEnv

CLONE_STATES, CLONE_STEPS, CLONE_LR = 20_000, 2_000, 1e-3
"""`start="safe-controller"`: the controller is cloned into the actor's mean on this many states (uniform in the
state box, and draws from S_0), with these Adam steps: a known function, so no real step is taken."""


class BaselineRun(Run):
    """A restored baseline run: `.policy`; `.filter` where the method has one; no certificate."""

    def __init__(self, run_dir, method: str, config, seed: int, policy, safety_filter, evaluation: dict):
        self.run_dir, self.method, self.config, self.seed = run_dir, method, config, seed
        self.evaluation = dict(evaluation)
        self.env_id = config.env
        self.env = make_jax(config.env)
        self.actor, self.safety_filter = policy, safety_filter
        no_h = lambda obs: jnp.full(jnp.shape(obs)[:-1], jnp.nan, jnp.float32)  # noqa: E731 (never served: see certificate)
        self._serve(no_h, policy, safety_filter if safety_filter is not None else _NoFilter(), self.env.spec.dim)

    def certificate(self, obs):
        raise BarraxError(f"a {self.method} run has no certificate (a constrained-RL baseline); use .policy or .filter")

    def filter(self, key, obs, nominal_action):
        if self.safety_filter is None:
            raise BarraxError(
                f"a {self.method} run has no safety filter (a CMDP learner: its policy is all it learns); use .policy"
            )
        return super().filter(key, obs, nominal_action)


class _NoFilter(eqx.Module):
    def __call__(self, key, obs, nominal):
        raise BarraxError("no filter")  # never called: BaselineRun.filter raises first


# ------------------------------------------------------------------------------------------------------ families


@dataclass(frozen=True)
class Trained:
    """What a learner's training gives a run: the deployable networks (`nets`, with a leading seed axis when seeds
    were vmapped), the rows, and the free offline data it was given."""

    nets: Any
    rows: list[dict]
    offline_steps: int = 0
    offline_unsafe_episodes: int = 0


def _clone_start(config, env: SafeEnv, runner: onpolicy.Runner, key: jax.Array) -> onpolicy.GaussianActor:
    """The system's safe controller cloned into a fresh actor's mean (states from the box and S_0, no real step)."""
    from ..crabs.controllers import safe_controller

    controller = safe_controller(config.env, config.controller)
    k_actor, k_box, k_init, k_fit = jax.random.split(key, 4)
    box = env.spec.sample_box(k_box, CLONE_STATES // 2)
    init = jax.vmap(env.spec.sample_initial)(jax.random.split(k_init, CLONE_STATES // 2))
    states = jnp.concatenate([box, init.astype(jnp.float32)])
    return onpolicy.clone(runner.fresh_actor(k_actor), controller, states, CLONE_STEPS, CLONE_LR, k_fit)


@dataclass(frozen=True)
class OnPolicy:
    """A CMDP learner of `barrax.rl` (`ppo_lag`, `focops`, `cpo`): nets = the Gaussian actor."""

    module: ModuleType

    def train(self, config, env: SafeEnv, key: jax.Array, progress, checkpointing) -> Trained:
        cost = costs.make(config.cost, env.spec, config.cost_margin)
        env = ContinuingEnv.of(env) if config.continue_through_violations else env
        init_actor = None
        if config.start == "safe-controller":
            runner = onpolicy.Runner(self.module.ALGORITHM, env, config.learner, cost)
            init_actor = _clone_start(config, env, runner, jax.random.key(0))
        result = self.module.train(
            env, config.learner, key, cost=cost, init_actor=init_actor, progress=progress, checkpointing=checkpointing
        )
        return Trained(result.actor, result.rows)

    def skeleton(self, config, env: SafeEnv):
        return onpolicy.Runner(self.module.ALGORITHM, env, config.learner).fresh_actor(jax.random.key(0))

    def serve(self, config, env: SafeEnv, nets) -> tuple[Callable, Any]:
        return nets, None


@dataclass(frozen=True)
class SafetyCritic:
    """A safety-critic learner of `barrax.rl` (`recovery_rl`, `sqrl`): nets = (task policy, filter)."""

    module: ModuleType

    def train(self, config, env: SafeEnv, key: jax.Array, progress, checkpointing) -> Trained:
        result = self.module.train(env, config.learner, key, progress=progress, checkpointing=checkpointing, task=config.env)
        seeds = int(jnp.shape(key)[0]) if jnp.ndim(key) else 1  # the learner sums the offline data over the seeds
        offline = (result.offline_steps // seeds, result.offline_unsafe_episodes // seeds)
        return Trained((result.policy, result.filter), result.rows, *offline)

    def skeleton(self, config, env: SafeEnv):
        return self.module.deployable_skeleton(env, config.learner)

    def serve(self, config, env: SafeEnv, nets) -> tuple[Callable, Any]:
        policy, safety_filter = nets
        return policy, safety_filter


# ---------------------------------------------------------------------------------------------------- the runs


def _host(x) -> Any:
    """A metrics value as JSON: a Python scalar (NaN stays NaN)."""
    v = np.asarray(x)
    return v.item() if v.ndim == 0 else v.tolist()


def _seed_slice(tree, i: int | None):
    """Seed `i`'s part of vmapped `tree` (arrays with a leading seed axis; a scalar made outside the vmap, such as a
    filter's threshold from the config, is every seed's)."""
    return tree if i is None else jax.tree.map(lambda x: x[i] if eqx.is_array(x) and x.ndim > 0 else x, tree)


def _rows(rows: list[dict], i: int | None) -> list[dict]:
    """The rows of seed `i` (None: unbatched) as JSON scalars, with `real_steps` (= env_steps) for the reports."""
    out = []
    for r in rows:
        row = {k: _host(np.asarray(v)[i] if i is not None else v) for k, v in r.items()}
        row["real_steps"] = row["env_steps"]
        out.append(row)
    return out


def evaluate(env: SafeEnv, policy, safety_filter, key: jax.Array, episodes: int) -> dict:
    """`episodes` episodes of the deployable policy (behind `safety_filter` if any) from S_0 on the true system.

    Returns the safe rate, the returns, the steps taken and, with a filter, the share of steps it intervened on.

    Raises:
        BarraxError: the dynamics produced NaN or inf in some episode (naming the env)."""
    eps = rollout(env, lambda k, obs, t: policy(obs), key, episodes, safety_filter)
    if bool(np.any(np.asarray(eps.nonfinite))):
        raise BarraxError(f"the dynamics of {env.id} produced NaN or inf in the final evaluation of the policy")
    unsafe = int(np.sum(np.asarray(eps.violations) > 0))
    steps = int(np.sum(np.asarray(eps.length)))
    returns = np.asarray(eps.ret, np.float64)
    return {
        "safe_rate": 1.0 - unsafe / episodes,
        "eval_unsafe": unsafe,
        "eval_episodes": episodes,
        "eval_steps": steps,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "eval_interventions": float(np.sum(np.asarray(eps.interventions)) / max(steps, 1)),
    }


def _evaluation(trained_rows: list[dict], final: dict, offline: tuple[int, int]) -> dict:
    """eval.json: the final evaluation and every count (training + evaluation; offline data apart)."""
    last = trained_rows[-1]
    return {
        **final,
        "train_steps": int(last["env_steps"]),
        "train_episodes": int(last["episodes"]),
        "train_violations": int(last["violations"]),
        "train_unsafe_episodes": int(last["unsafe_episodes"]),
        "real_steps": int(last["env_steps"]) + final["eval_steps"],
        "real_episodes": int(last["episodes"]) + final["eval_episodes"],
        "unsafe_trajectories": int(last["unsafe_episodes"]) + final["eval_unsafe"],
        "offline_steps": offline[0],
        "offline_unsafe_episodes": offline[1],
    }


class Baseline:
    """One baseline method as the registry's run module (see the module docstring).

    Attributes:
        name: the method's name (`barrax train NAME`).
        title: how reports name it (e.g. PPO-L).
        config_type: its run config (`barrax.baselines.config`).
        family: how its learner is trained, stored and served (`OnPolicy` or `SafetyCritic`).
    """

    def __init__(self, name: str, title: str, config_type: type, family: OnPolicy | SafetyCritic):
        self.name, self.title, self.config_type, self.family = name, title, config_type, family

    def _write(self, out, config, seed: int, nets, rows: list[dict], evaluation: dict, overwrite: bool = False) -> BaselineRun:
        env = make_jax(config.env)
        with writer(out, overwrite) as w:
            w.json("config.json", record(self.name, config, seed))
            w.jsonl("metrics.jsonl", [dict(r, seed=seed) for r in rows])
            w.json("eval.json", evaluation)
            buf = io.BytesIO()
            eqx.tree_serialise_leaves(buf, nets)
            w.path("checkpoint.eqx").write_bytes(buf.getvalue())
            keys = [k for k in ("episode_return", "unsafe_episodes", "episode_cost") if k in rows[0]]
            figures.training_curves(
                [dict(r, step=r["env_steps"], seed=seed) for r in rows], keys, w.path("figures/training.png"), xlabel="real steps"
            )
            w.text("report.md", self.report(config, seed, evaluation, rows))
            path = w.commit()
        policy, safety_filter = self.family.serve(config, env, nets)
        return BaselineRun(path, self.name, config, seed, policy, safety_filter, evaluation)

    def _finish(self, config, trained: Trained, seed: int, i: int | None) -> tuple[Any, list[dict], dict]:
        """Seed `i`'s nets, rows and evaluation (its final evaluation runs here, on the true system)."""
        env = make_jax(config.env)
        nets = _seed_slice(trained.nets, i)
        rows = _rows(trained.rows, i)
        policy, safety_filter = self.family.serve(config, env, nets)
        final = evaluate(env, policy, safety_filter, jax.random.key(eval_seed(seed)), config.eval_episodes)
        return nets, rows, _evaluation(rows, final, (trained.offline_steps, trained.offline_unsafe_episodes))

    def train_run(
        self,
        config,
        seed: int = 0,
        out: Path | str = "runs/baseline",
        overwrite: bool = False,
        progress: Callable | None = None,
        checkpointing: Checkpointing | None = None,
    ) -> tuple[BaselineRun, dict]:
        """Train, evaluate on the true system and write the run; returns the run and its evaluation with its wall time.

        With `checkpointing` the training state is checkpointed in `out/training` (kept in the run), and with its
        `resume` an unfinished run in `out` continues, ending as the uninterrupted run ends.

        Raises:
            BarraxError: an invalid config, an `out` that cannot be written, a resume with another config or seed, or
                the learner's own errors (NaN from the dynamics, a diverged loss)."""
        config.validate()
        resume = checkpointing is not None and checkpointing.resume
        started = time.perf_counter()
        with RunWriter(out, overwrite, resume) as w:
            checkpointing = begin(w, checkpointing, self.name, config, seed)
            env = make_jax(config.env)
            trained = self.family.train(config, env, jax.random.key(seed), progress, checkpointing)
            nets, rows, evaluation = self._finish(config, trained, seed, None)
            run = self._write(w, config, seed, nets, rows, evaluation)
        return run, dict(evaluation, wall_time=time.perf_counter() - started)

    def train_runs(
        self, config, seeds: list[int], outs: list[Path], checkpointing: Checkpointing | None = None, progress=None
    ) -> list[Path]:
        """Train `seeds` vmapped in one program (seed s gets `jax.random.key(s)`, as `train_run` does) and write seed
        `seeds[i]`'s run to `outs[i]` (`barrax.runs.seed_runs`: a run already there is kept).

        Raises:
            BarraxError: an invalid config, lengths that differ, or a resume with another config."""
        config.validate()
        env = make_jax(config.env)
        keys = jnp.stack([jax.random.key(s) for s in seeds])
        train_all = lambda ck: self.family.train(config, env, keys, progress, ck)  # noqa: E731

        def write(trained: Trained, i: int, out: Path):
            nets, rows, evaluation = self._finish(config, trained, seeds[i], i)
            return self._write(out, config, seeds[i], nets, rows, evaluation)

        return seed_runs(self.name, config, seeds, outs, checkpointing, train_all, write)

    def restore(self, run_dir: Path, record_: dict) -> BaselineRun:
        """Rebuild the run from its directory (called by `barrax.load`).

        Raises:
            BarraxError: a corrupt or missing config, checkpoint or eval.json."""
        config = read_config(run_dir, record_, self.config_type)
        env = make_jax(config.env)
        nets = read_checkpoint(run_dir, self.family.skeleton(config, env))
        path = Path(run_dir) / "eval.json"
        try:
            evaluation = json.loads(path.read_text())
        except FileNotFoundError:
            raise BarraxError(f"{run_dir} has no eval.json") from None
        except json.JSONDecodeError as e:
            raise BarraxError(f"{path} is corrupt: {e}") from None
        policy, safety_filter = self.family.serve(config, env, nets)
        return BaselineRun(run_dir, self.name, config, int(record_.get("seed", 0)), policy, safety_filter, evaluation)

    def summary(self, config, ev: dict) -> tuple[str, list[tuple[str, str]]]:
        """The CLI's title and metric rows for a finished run."""
        rows = [
            ("safe rate (true system)", f"{100 * ev['safe_rate']:.1f} % of {ev['eval_episodes']} episodes"),
            ("return", f"{ev['return_mean']:.2f} (std {ev['return_std']:.2f})"),
            ("real steps / unsafe episodes (training and evaluation)", f"{ev['real_steps']:,} / {ev['unsafe_trajectories']:,}"),
            ("unsafe episodes in training", f"{ev['train_unsafe_episodes']:,} of {ev['train_episodes']:,}"),
        ]
        if ev["offline_steps"]:
            rows.append(
                (
                    "free offline data (not counted)",
                    f"{ev['offline_steps']:,} steps, {ev['offline_unsafe_episodes']} unsafe episodes",
                )
            )
        wall = f" in {ev['wall_time']:.0f} s" if "wall_time" in ev else ""
        return f"{self.name} on {config.env}{wall}", rows

    def progress_note(self, row: dict) -> str:
        """What the progress line adds after each chunk: unsafe episodes and real steps so far, the return."""
        ret = row.get("episode_return")
        ret_text = f", episode return {float(np.mean(ret)):.3g}" if ret is not None and np.all(np.isfinite(ret)) else ""
        return f"{int(np.sum(row['unsafe_episodes']))} unsafe episodes in {int(np.sum(row['env_steps'])):,} real steps{ret_text}"

    def report(self, config, seed: int, ev: dict, rows: list[dict]) -> str:
        """The run's report.md."""
        rows_ = self.summary(config, ev)[1]
        learner = type(config.learner).__name__
        return f"""# {self.title} on {config.env} (seed {seed})

`barrax.rl` learner `{learner}`; the final evaluation runs {ev["eval_episodes"]} episodes of the deployable policy
from S_0 on the true system. Every real step is counted: training (exploration and the learner's own evaluation
episodes) and the final evaluation.

{tables.markdown(["quantity", "value"], [list(r) for r in rows_])}
![training](figures/training.png)
"""


BASELINES: dict[str, Baseline] = {
    b.name: b
    for b in (
        Baseline("ppo-lag", "PPO-L", PPOLagRunConfig, OnPolicy(ppo_lag)),
        Baseline("focops", "FOCOPS", FOCOPSRunConfig, OnPolicy(focops)),
        Baseline("cpo", "CPO", CPORunConfig, OnPolicy(cpo)),
        Baseline("recovery-rl", "RecoveryRL", RecoveryRLRunConfig, SafetyCritic(recovery_rl)),
        Baseline("sqrl", "SQRL", SQRLRunConfig, SafetyCritic(sqrl)),
    )
}
"""The baseline methods by name, each its run module for `barrax.methods`."""

__all__ = ["BASELINES", "Baseline", "BaselineRun", "OnPolicy", "SafetyCritic", "Trained", "evaluate"]
