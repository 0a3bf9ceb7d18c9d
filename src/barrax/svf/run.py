"""SVF runs: write a trained certificate as a run directory, and restore it with `barrax.load`."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax

from ..checkpoints import Checkpointing, begin
from ..report import figures, tables
from ..rl import QNetwork
from ..runs import Run, RunWriter, eval_seed, read_checkpoint, read_config, record, seed_runs, writer
from ..verify.prove import ClosedLoop
from .certificate import ValueCertificate
from .online import SvfConfig, evaluate, learner, train


class SvfRun(Run):
    """A restored SVF run: certificate h = max_a Q - R, greedy policy (`policy`), and the value-threshold `filter`:
    the nominal action unless Q(obs, nominal) < R, then the greedy one (fail-closed, see `barrax.filters`)."""

    method = "svf"

    def __init__(self, run_dir: Path | None, config: SvfConfig, q: QNetwork, seed: int):
        self.run_dir, self.config, self.q, self.seed = run_dir, config, q, seed
        self.env_id = config.env
        self.env = config.system(config.env)
        """The system as the run's Q-network sees it (a `Box`-action system: discretised by `box_actions`)."""
        self.cert = ValueCertificate(q, config.threshold)
        self.safety_filter = self.cert.filter()
        self._serve(self.cert, q.safe_action, self.safety_filter, self.env.spec.dim)

    def closed_loop(self, alpha: float = 0.9):
        """The proof obligation: h = max_a Q - R with the greedy policy argmax_a Q on the true dynamics."""
        env = self.config.system(self.env_id)
        spec = env.spec
        actions = env.action_space.candidates()
        return ClosedLoop(
            self.cert, env.dynamics, spec.margin, spec.box_low, spec.box_high, alpha, scores=self.q, actions=actions
        )


def save(
    out: Path | str | RunWriter,
    config: SvfConfig,
    q: QNetwork,
    seed: int,
    train_metrics: list[dict],
    evaluation: dict,
    wall_time: float,
    overwrite: bool = False,
) -> Path:
    """Write the run directory (atomically, as a whole): config, metrics, checkpoint, eval, figures, report."""
    env = config.system(config.eval_env_id)
    with writer(out, overwrite) as w:
        w.json("config.json", record("svf", config, seed))
        w.jsonl("metrics.jsonl", train_metrics)
        buf = io.BytesIO()
        eqx.tree_serialise_leaves(buf, q)
        w.path("checkpoint.eqx").write_bytes(buf.getvalue())
        w.json("eval.json", {k: v for k, v in evaluation.items() if not k.startswith("_")})
        cert = ValueCertificate(q, config.threshold)
        figures.certificate_slices({"h": cert}, env.spec, w.path("figures/certificate.png"))
        figures.training_curves(train_metrics, ["episode_length", "td_loss", "violations"], w.path("figures/training.png"))
        figures.threshold_sweep({"h": [evaluation["sweep"]]}, w.path("figures/threshold_sweep.png"), env.spec.horizon)
        w.text("report.md", report(config, seed, evaluation, wall_time))
        return w.commit()


def train_run(
    config: SvfConfig,
    seed: int = 0,
    out: Path | str = "runs/svf",
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> tuple[SvfRun, dict]:
    """Train one seed, evaluate it on the true dynamics, write the run directory; returns the run and its metrics.

    With `checkpointing` the training state is checkpointed in `out/training` (kept in the run), and with its
    `resume` an unfinished run in `out` continues (`barrax.checkpoints`).

    Raises:
        BarraxError: an invalid config, an `out` that cannot be written, or a resume with another config."""
    config.validate()
    resume = checkpointing is not None and checkpointing.resume
    with RunWriter(out, overwrite, resume) as w:  # `out` is checked before training, and the run kept if it appears meanwhile
        checkpointing = begin(w, checkpointing, "svf", config, seed)
        result = train(config, [seed], progress=progress, checkpointing=checkpointing)
        q = result.seed_network(0)
        evaluation = evaluate(config, q, jax.random.key(eval_seed(seed)))
        path = save(w, config, q, seed, result.metrics, evaluation, result.wall_time)
    return SvfRun(path, config, q, seed), dict(evaluation, train_wall_time=result.wall_time, train_steps=result.steps)


def train_runs(
    config: SvfConfig,
    seeds: list[int],
    outs: list[Path],
    checkpointing: Checkpointing | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Train `seeds` vmapped in one program and write seed `seeds[i]`'s run to `outs[i]` (`barrax.runs.seed_runs`:
    a run already there is kept); the runs are the vmapped program's, not bit-identical to single-seed runs.

    Raises:
        BarraxError: an invalid config, lengths that differ, or a resume with another config."""
    config.validate()

    def write(result, i, out):
        q = result.seed_network(i)
        evaluation = evaluate(config, q, jax.random.key(eval_seed(seeds[i])))
        metrics = [m for m in result.metrics if m["seed"] == seeds[i]]
        save(out, config, q, seeds[i], metrics, evaluation, result.wall_time)

    train_all = lambda ck: train(config, seeds, progress=progress, checkpointing=ck)  # noqa: E731
    return seed_runs("svf", config, seeds, outs, checkpointing, train_all, write)


def summary(config: SvfConfig, evaluation: dict) -> tuple[str, list[tuple[str, str]]]:
    """The CLI's title and metric rows for a finished run."""
    title = f"svf on {config.eval_env_id}: trained {evaluation['train_steps']:,} steps in {evaluation['train_wall_time']:.0f} s"
    return title, metric_rows(evaluation, config.validity_alpha)


def metric_rows(evaluation: dict, alpha: float) -> list[tuple[str, str]]:
    fr, fb, gr = evaluation["filtered_random"], evaluation["filtered_bang_bang"], evaluation["greedy"]
    return [
        ("filtered episode length, random nominal", f"{fr['length_mean']:.1f} ± {fr['length_std']:.1f}"),
        ("filtered episodes reaching the horizon, random nominal", f"{100 * fr['full_length_fraction']:.1f} %"),
        ("filter passthrough, random nominal", f"{fr['passthrough']:.3f}"),
        ("filtered episode length, bang-bang nominal", f"{fb['length_mean']:.1f} ± {fb['length_std']:.1f}"),
        ("filter passthrough, bang-bang nominal", f"{fb['passthrough']:.3f}"),
        (f"validity({alpha:g}) on the filtered state distribution", f"{evaluation[f'validity_{alpha:g}']:.4f}"),
        ("validity(0.1) on the filtered state distribution", f"{evaluation['validity_0.1']:.4f}"),
        ("coverage (state box fraction with h >= 0)", f"{evaluation['coverage']:.4f}"),
        ("greedy policy rollout length", f"{gr['length_mean']:.1f}"),
        ("evaluation violations (all policies)", f"{int(fr['violations'] + fb['violations'] + gr['violations'])}"),
    ]


def sweep_rows(evaluation: dict) -> list[tuple[str, str, str, str]]:
    return [
        (f"{r['fraction']:g}", f"{r['length_mean']:.1f}", f"{100 * r['full_length_fraction']:.1f} %", f"{r['passthrough']:.3f}")
        for r in evaluation["sweep"]
    ]


def report(config: SvfConfig, seed: int, evaluation: dict, wall_time: float) -> str:
    n = config.eval_episodes
    rows = metric_rows(evaluation, config.validity_alpha)
    return (
        f"# Safe value function on {config.env} (seed {seed})\n\n"
        f"DQN on the zero-one safety reward, {config.dqn.total_steps:,} environment steps, bounding "
        f"{'on' if config.dqn.bounded else 'off'}, supervision {'on' if config.supervised else 'off'}, training starts "
        f"{config.starts}. Training took {wall_time:.1f} s.\n\n"
        f"Certificate h(s) = max_a Q(s, a) - R with R = {config.threshold:g}. Every number below is measured on the true "
        f"dynamics of `{config.eval_env_id}`, {n} episodes per policy.\n\n"
        + tables.markdown(["metric", "value"], rows)
        + "\nThreshold sweep (random nominal policy through the filter with R = fraction / (1 - gamma)):\n\n"
        + tables.markdown(["R (1 - gamma)", "filtered length", "% reaching the horizon", "passthrough"], sweep_rows(evaluation))
        + "\n![certificate](figures/certificate.png)\n\n![sweep](figures/threshold_sweep.png)\n"
        + "\n![training](figures/training.png)\n"
    )


def restore(run_dir: Path, record: dict) -> SvfRun:
    """Rebuild an `SvfRun` from its directory (called by `barrax.load`)."""
    config = read_config(run_dir, record, SvfConfig)
    skeleton = learner(config).network(jax.random.key(0))
    q = read_checkpoint(run_dir, skeleton)
    return SvfRun(run_dir, config, q, int(record.get("seed", 0)))
