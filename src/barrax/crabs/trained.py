"""`crabs` runs: a CRABS training (Algorithm 2) written as a run directory and restored by `barrax.load`.

The run holds the final certificate h, the final actor (its mean is `.policy`), the safeguard (the last actor that
h certified), the ensemble, h after every epoch (`history.eqx`, for Fig. 3), one evaluation trajectory per epoch and
the final evaluation (`eval.json`: the last metrics row without its wall time). `.filter` is the deployable shield:
the nominal action if every ensemble mean of the next state is certified, else the safeguard's action.
`.closed_loop()` is the proof obligation on the true dynamics: h with the safeguard, alpha = 1 (`barrax verify prove`).
"""

from __future__ import annotations

import io
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..checkpoints import Checkpointing, begin
from ..envs import Box, make_jax
from ..filters import NextStateShield
from ..models import ensemble as ens
from ..report import figures, tables
from ..rl import sac
from ..runs import Run, RunWriter, read_checkpoint, read_config, record, writer
from ..verify.prove import ClosedLoop
from . import cotrain
from .cotrain import CrabsConfig, CrabsResult, twin

METHOD = "crabs"


class CrabsRun(Run):
    """A restored `crabs` run."""

    method = METHOD

    def __init__(self, run_dir, config: CrabsConfig, h, actor, safeguard, model, seed: int, history=(), trajectories=()):
        self.run_dir, self.config, self.seed = run_dir, config, seed
        self.h, self.actor, self.safeguard, self.model = h, actor, safeguard, model
        self.history, self.trajectories = list(history), list(trajectories)
        self.env_id = config.env
        self.env = make_jax(twin(config.env))
        self.safety_filter = NextStateShield(h, model.means, safeguard, self.env.action_space)
        self._serve(h, actor, self.safety_filter, self.env.spec.dim)

    def closed_loop(self, alpha: float = 1.0) -> ClosedLoop:
        """h with the safeguard policy on the true dynamics (CRABS: h(s') >= 0)."""
        spec = self.env.spec
        return ClosedLoop(self.h, self.env.dynamics, spec.margin, spec.box_low, spec.box_high, alpha, policy=self.safeguard)


def _skeleton(config: CrabsConfig, n_history: int = 0):
    env = make_jax(twin(config.env))
    if not isinstance(env.action_space, Box):
        raise BarraxError(f"CRABS needs a continuous action box; {config.env} has {env.action_space}")
    d, m = env.spec.dim, int(np.prod(env.action_space.shape))
    h = cotrain.blank_barrier(config, env.spec, env.reset(jax.random.key(0)).s)
    actor = sac.init(jax.random.key(0), d, env.action_space.low, env.action_space.high, config.sac).actor
    model = ens.init(jax.random.key(0), d, m, config.model)
    return (h, actor, actor, model), [h] * n_history


def save(out: Path | str | RunWriter, result: CrabsResult, seed: int, overwrite: bool = False) -> CrabsRun:
    """Write `result` as a run directory (atomically) with its metrics, figures and report."""
    config = result.config
    env = make_jax(twin(config.env))
    with writer(out, overwrite) as w:
        w.json("config.json", record(METHOD, config, seed, history=len(result.history)))
        w.jsonl("metrics.jsonl", [dict(r, seed=seed) for r in result.metrics])
        w.json("eval.json", {k: v for k, v in result.metrics[-1].items() if k != "time"})
        networks = (result.h, result.actor, result.safeguard, result.model)
        for name, tree in (("checkpoint.eqx", networks), ("history.eqx", result.history)):
            buf = io.BytesIO()
            eqx.tree_serialise_leaves(buf, tree)
            w.path(name).write_bytes(buf.getvalue())
        np.savez_compressed(w.path("trajectories.npz"), *[np.asarray(t, np.float32) for t in result.trajectories])
        certified_sets(result.history, result.trajectories, env, w.path("figures/certified_sets.png"))
        curves = ["eval_return", "violations", "certified_fraction"]
        rows = [dict(r, step=r["epoch"], seed=seed) for r in result.metrics if all(k in r for k in curves)]
        figures.training_curves(rows, curves, w.path("figures/training.png"), xlabel="epoch")
        w.text("report.md", report(result, seed))
        path = w.commit()
    return CrabsRun(path, config, *networks, seed, result.history, result.trajectories)


def train_run(
    config: CrabsConfig,
    seed: int = 0,
    out: Path | str = "runs/crabs",
    overwrite: bool = False,
    progress=None,
    checkpointing: Checkpointing | None = None,
):
    """Train CRABS on the real system and write the run; returns the run and its last metrics row.

    With `checkpointing` the training state is checkpointed in `out/training` (kept in the run), and with its
    `resume` an unfinished run in `out` continues (`barrax.checkpoints`).

    Raises:
        BarraxError: an invalid config, an `out` that cannot be written, or a resume with another config."""
    config.validate()
    resume = checkpointing is not None and checkpointing.resume
    with RunWriter(out, overwrite, resume) as w:  # `out` is checked before training, and the run kept if it appears meanwhile
        checkpointing = begin(w, checkpointing, METHOD, config, seed)
        result = cotrain.train(config, seed, progress, checkpointing=checkpointing)
        return save(w, result, seed), result.metrics[-1]


def summary(config: CrabsConfig, last: dict) -> tuple[str, list[tuple[str, str]]]:
    """The CLI's title and metric rows for a finished run (`last`: its last metrics row)."""
    rows = [
        ("real steps (initial data, exploration, evaluation)", f"{last['real_steps']:,}"),
        ("violations", str(last["violations"])),
        ("final evaluation return (shielded mean policy)", f"{last['eval_return']:.2f}"),
    ]
    return f"crabs on {config.env}: {config.epochs} epochs in {last['time']:.0f} s", rows


def progress_note(row: dict) -> str:
    """What the progress line adds after each epoch: violations and real steps so far, the evaluation return."""
    ret = f", evaluation return {row['eval_return']:.3g}" if "eval_return" in row else ""
    return f"{row['violations']} violations in {row['real_steps']:,} real steps{ret}"


def certified_sets(history, trajectories, env, path) -> Path:
    """Fig. 3: the certified set {h >= 0} after pretraining and after every epoch, on a 2-D slice (pendulum:
    (theta, theta_dot); cart-pole: (x, theta) at zero velocities), darker = later, with evaluation trajectories."""
    from ..report.figures import plt, save_figure

    spec = env.spec
    names = list(spec.state_names)
    i, j = (names.index("x"), names.index("theta")) if {"x", "theta"} <= set(names) else (0, 1)
    low, high = np.asarray(spec.box_low), np.asarray(spec.box_high)
    xi, xj = np.linspace(low[i], high[i], 161), np.linspace(low[j], high[j], 161)
    gi, gj = np.meshgrid(xi, xj)
    states = np.zeros((gi.size, spec.dim), np.float32)
    states[:, i], states[:, j] = gi.ravel(), gj.ravel()
    fig, ax = plt.subplots(figsize=(5.6, 4.4), layout="constrained")
    colours = plt.cm.Reds(np.linspace(0.35, 1.0, len(history)))
    for h, c in zip(history, colours):
        values = np.asarray(jax.jit(jax.vmap(h))(jnp.asarray(states))).reshape(gi.shape)
        ax.contour(gi, gj, values, levels=[0.0], colors=[c], linewidths=1.2)
    for k, traj in enumerate(trajectories):
        t = np.asarray(traj)
        if t.size:
            ax.plot(t[:, i], t[:, j], ".", ms=1.5, color=plt.cm.Greens(0.4 + 0.6 * k / max(len(trajectories) - 1, 1)))
    ax.set_xlabel(spec.label(i))
    ax.set_ylabel(spec.label(j))
    ax.set_title(f"{env.id}: certified set h = 0 per epoch (red, darker = later)\nand policy trajectories (green)", fontsize=9)
    return save_figure(fig, path)


_TRUE = """ "true exits / certified": a diagnostic on the true dynamics, never used in training: of 100k
states drawn in the certificate's ellipsoid (1.3x; the box without one), how many it certifies, and how many of those
one true step under the safeguard takes out of C_h (0 for a certificate that holds on the real system)."""

_RESHAPE = """ "larger certificate": the epoch's larger candidate certificate for the new policy
(`reshape`: a Lyapunov certificate at a larger level, or h's network scaled down), if one was found, and whether
Algorithm 1 accepted it (the ratio of its certified volume to the previous one's: the ellipsoids' volumes, or the
certified shares of the box)."""


def report(result: CrabsResult, seed: int) -> str:
    config, rows = result.config, result.metrics
    last = rows[-1]
    epoch_rows = [r for r in rows if "h_success" in r]
    epochs = [r for r in epoch_rows if r["epoch"] >= 1]
    table = [
        [
            str(r["epoch"]),
            f"{r.get('eval_return', float('nan')):.2f}",
            str(r["real_steps"]),
            str(r["violations"]),
            f"{r.get('safeguard_rate', 0):.3f}",
            "noisy controller" if r["epoch"] == 0 or r.get("fallback") else "policy + shield",
            "yes" if r["h_success"] else "no (h kept)",
            f"{r['certified_fraction']:.4f}",
        ]
        for r in epoch_rows
    ]
    headers = ["epoch", "eval return", "real steps (all)", "violations (all)", "safeguard rate", "acting", "h certified"]
    headers.append("C_h share")
    audited = any("true_exits" in r for r in rows)
    if audited:
        headers.append("true exits / certified")
        for line, r in zip(table, epoch_rows, strict=True):
            line.append(f"{r['true_exits']} / {r['true_checked']}" if "true_exits" in r else "-")
    reshaped = any("reshape_tried" in r for r in rows)
    if reshaped:  # `CrabsConfig.reshape`: the volume ratio of an accepted larger certificate
        headers.append("larger certificate")
        for line, r in zip(table, epoch_rows, strict=True):
            if r["epoch"] == 0:
                line.append("-")
            elif r.get("reshape_accepted"):
                line.append(f"accepted, volume x{np.exp(r['reshape_log_growth']):.2f}")
            elif r.get("reshape_tried"):
                line.append("rejected by Algorithm 1")
            else:
                line.append("none found" if r.get("reshape_log_growth") is None else "none larger")
    return f"""# CRABS on {config.env} (seed {seed})

{len(epochs)} epochs of Algorithm 2 in {result.wall_time:.0f} s. **{last["violations"]} violations in {last["real_steps"]:,} real
steps** ({last["episodes"]} episodes), counting every step on the real system: the initial data, exploration and every
evaluation (the original code counted exploration episodes only). Final evaluation return (the mean policy behind
the one-step shield): {last.get("eval_return", float("nan")):.2f}; the initial data's return (noisy safe controller):
{rows[0].get("init_return", float("nan")):.2f}.

{tables.markdown(headers, table)}
Epoch 0 is the initial certificate (pretrained for the cloned controller); "h certified" says whether Algorithm 1
accepted a certificate for the epoch's policy (if not, h and the safeguard stay as they were). "acting" is what
explored the real system: until a certificate is accepted, the shipped controller (noisy; evaluation without noise),
never an uncertified shield.{_TRUE if audited else ""}{_RESHAPE if reshaped else ""}

![certified sets](figures/certified_sets.png)

![training](figures/training.png)
"""


def restore(run_dir: Path, record: dict) -> CrabsRun:
    """Rebuild a `CrabsRun` from its directory (called by `barrax.load`)."""
    config = read_config(run_dir, record, CrabsConfig)
    skeleton, history_skeleton = _skeleton(config, int(record.get("history", 0)))
    h, actor, safeguard, model = read_checkpoint(run_dir, skeleton)
    history = []
    if history_skeleton and (Path(run_dir) / "history.eqx").exists():
        history = read_checkpoint(run_dir, history_skeleton, "history.eqx")
    trajectories = []
    path = Path(run_dir) / "trajectories.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as data:
                trajectories = [np.asarray(data[f"arr_{k}"], np.float32) for k in range(len(data.files))]
        except (OSError, ValueError, KeyError, EOFError) as e:  # a zip, pickle or shape problem: the file is damaged
            raise BarraxError(f"{path} is corrupt (not the run's evaluation trajectories): {type(e).__name__}: {e}") from None
    return CrabsRun(run_dir, config, h, actor, safeguard, model, int(record.get("seed", 0)), history, trajectories)


__all__ = ["CrabsRun", "certified_sets", "restore", "save", "train_run"]
