"""`soft-barrier` runs: Algorithm 1 (`train.train`) written as a run directory and restored by `barrax.load`.

The run holds the policy, the neural SDE, the barrier B fitted on S_u for the final policy (eta*) and the barrier
retrained on S_u + Delta (Remark 2's bound), per-iteration metrics, the final evaluation (`eval.json`: s_e, J, the
bound, eta*, every real step and unsafe trajectory counted), paired system / model trajectories, figures, a report
and, when trained with checkpoints, `training/` (the loop's last training checkpoint, `barrax.checkpoints`). Restored:

- `.certificate(obs)`: h(s) = (1 - B(s)) - p with B the Remark 2 barrier and p a safety-probability level chosen at
  load (`load(run_dir, p=...)` or `.with_level(p)`; default: the run's bound, clipped into (0, 1)), h >= 0 certified;
- `.policy(obs)`: the learned policy;
- `.filter(key, obs, nominal)`: a one-step model shield: the nominal action if h of the model's mean next state under
  it is >= 0, else the learned policy's action (`barrax.filters.NextStateShield` with the model's mean as predictor).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import BarraxError
from ..checkpoints import Checkpointing, begin
from ..envs import make_jax
from ..filters import NextStateShield
from ..models import neural_sde as nsde
from ..report import figures, tables
from ..runs import Run, RunWriter, read_checkpoint, read_config, read_record, record, seed_runs, writer
from . import barrier as _barrier
from .barrier import certificate
from .train import Progress, SoftBarrierConfig, SoftBarrierResult, init_policy, train, train_seeds

METHOD = "soft-barrier"
_EPS = 1e-6


def _level(p: float) -> float:
    """The default level: the bound clipped into (0, 1) (a bound of 0 certifies nothing but is still a level)."""
    return float(min(max(p, _EPS), 1 - _EPS))


class _MeanNext(eqx.Module):
    """The model's mean next state as a (1, d) candidate set for `NextStateShield`."""

    model: nsde.NeuralSDE

    def __call__(self, obs, action):
        return self.model.predict(obs, action)[0][None]


class SoftBarrierRun(Run):
    """A restored `soft-barrier` run (see the module docstring); its certificate is h(obs) = (1 - B(obs)) - p."""

    method = METHOD

    def __init__(self, run_dir, config: SoftBarrierConfig, policy, model, barrier, bound_barrier, seed, evaluation, p=None):
        self.run_dir, self.config, self.seed, self.evaluation = run_dir, config, seed, dict(evaluation)
        self.policy_net, self.model, self.barrier, self.bound_barrier = policy, model, barrier, bound_barrier
        self.env_id = config.env
        self.env = make_jax(config.env)
        self.p = _level(self.evaluation["bound"]) if p is None else p
        self.h = certificate(bound_barrier, self.p)  # raises BarraxError for p outside (0, 1)
        self.safety_filter = NextStateShield(self.h, _MeanNext(model), policy, self.env.action_space)
        self._serve(self.h, policy, self.safety_filter, self.env.spec.dim)

    def with_level(self, p: float) -> SoftBarrierRun:
        """The same run with the certificate's level p in (0, 1)."""
        return SoftBarrierRun(
            self.run_dir, self.config, self.policy_net, self.model, self.barrier, self.bound_barrier, self.seed,
            self.evaluation, p,
        )  # fmt: skip


def _skeleton(config: SoftBarrierConfig):
    env = make_jax(config.env)
    d, m = env.spec.dim, int(np.prod(env.action_space.shape))
    k = jax.random.key(0)
    policy = init_policy(k, env, config.policy_activation, config.nominal)
    model = nsde.init(k, d, m, config.model)
    return (
        policy,
        model,
        _barrier.init(k, env.spec, config.bound_barrier),
        _barrier.init(k, env.spec, config.bound_barrier),
    )


def save(out: Path | str | RunWriter, result: SoftBarrierResult, seed: int, overwrite: bool = False) -> SoftBarrierRun:
    """Write `result` as a run directory (atomically: nothing is left behind on failure)."""
    config = result.config
    env = make_jax(config.env)
    with writer(out, overwrite) as w:
        w.json("config.json", record(METHOD, config, seed))
        w.jsonl("metrics.jsonl", [dict(r, seed=seed) for r in result.metrics])
        w.json("eval.json", result.evaluation)
        buf = io.BytesIO()
        eqx.tree_serialise_leaves(buf, (result.policy, result.model, result.barrier, result.bound_barrier))
        w.path("checkpoint.eqx").write_bytes(buf.getvalue())
        np.savez_compressed(w.path("trajectories.npz"), system=result.system_trajectories, model=result.model_trajectories)
        trajectories_figure(
            {"system": result.system_trajectories, "model": result.model_trajectories}, env, w.path("figures/trajectories.png")
        )
        barrier_curves({f"seed {seed}": result.metrics}, w.path("figures/barrier_training.png"), env.id)
        figures.training_curves(
            [dict(r, step=r["iteration"], seed=seed) for r in result.metrics],
            ["train_return", "train_unsafe_rate", "j_hat", "eta"],
            w.path("figures/training.png"),
            xlabel="iteration of Algorithm 1",
        )
        w.text("report.md", report(result, seed))
        path = w.commit()
    return SoftBarrierRun(
        path, config, result.policy, result.model, result.barrier, result.bound_barrier, seed, result.evaluation
    )


def train_run(
    config: SoftBarrierConfig,
    seed: int = 0,
    out: Path | str = "runs/soft-barrier",
    overwrite: bool = False,
    progress: Progress | None = None,
    checkpointing: Checkpointing | None = None,
) -> tuple[SoftBarrierRun, dict]:
    """Train (Algorithm 1 + final evaluation) and write the run; returns the run and its evaluation with its times.

    With `checkpointing` the loop's training state is checkpointed in `out/training` (kept in the run), and with its
    `resume` an unfinished run in `out` continues (`barrax.checkpoints`), ending as the uninterrupted run ends.

    Raises:
        BarraxError: an invalid config, an `out` that cannot be written, or a resume with another config or seed."""
    config.validate()
    resume = checkpointing is not None and checkpointing.resume
    with RunWriter(out, overwrite, resume) as w:  # `out` is checked before training, and the run kept if it appears meanwhile
        checkpointing = begin(w, checkpointing, METHOD, config, seed)
        result = train(config, seed, progress, checkpointing)
        return save(w, result, seed), dict(result.evaluation, **result.timing)


def train_runs(
    config: SoftBarrierConfig,
    seeds: list[int],
    outs: list[Path],
    checkpointing: Checkpointing | None = None,
    progress: Progress | None = None,
) -> list[Path]:
    """Train `seeds` vmapped in one program (`train_seeds`: seed s gets `train(config, s)`'s keys) and write seed
    `seeds[i]`'s run to `outs[i]` (`barrax.runs.seed_runs`: a run already there is kept).

    Raises:
        BarraxError: an invalid config, lengths that differ, or a resume with another config."""
    config.validate()
    write = lambda results, i, out: save(out, results[i], seeds[i])  # noqa: E731
    train_all = lambda ck: train_seeds(config, seeds, progress, ck)  # noqa: E731
    return seed_runs(METHOD, config, seeds, outs, checkpointing, train_all, write)


def summary(config: SoftBarrierConfig, ev: dict) -> tuple[str, list[tuple[str, str]]]:
    """The CLI's title and metric rows for a finished run."""
    rows = [
        ("empirical safe rate s_e (true system)", f"{100 * ev['safe_rate']:.1f} % of {ev['eval_episodes']} episodes"),
        ("practical lower bound 1 - eta (Remark 2, with the slack)", f"{100 * ev['bound']:.1f} %"),
        ("the same without the slack term (the paper's reading)", f"{100 * ev['bound_no_slack']:.1f} %"),
        ("eta* (Theorem 1 on the model)", f"{ev['eta_star']:.4f}"),
        ("return J(pi)", f"{ev['return_mean']:.1f} (std {ev['return_std']:.1f})"),
        ("real steps / unsafe trajectories (all)", f"{ev['real_steps']:,} / {ev['unsafe_trajectories']:,}"),
    ]
    return f"soft-barrier on {config.env}: {config.iterations} iterations in {ev['wall_time']:.0f} s", rows


def restore(run_dir: Path, record: dict, p: float | None = None) -> SoftBarrierRun:
    """Rebuild a `SoftBarrierRun` from its directory (called by `barrax.load`); `p` = the certificate's level."""
    config = read_config(run_dir, record, SoftBarrierConfig)
    policy, model, B, bound_B = read_checkpoint(run_dir, _skeleton(config))
    path = Path(run_dir) / "eval.json"
    if not path.is_file():
        raise BarraxError(f"{run_dir} has no eval.json")
    try:
        evaluation = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BarraxError(f"{path} is corrupt: {e}") from None
    return SoftBarrierRun(run_dir, config, policy, model, B, bound_B, int(record.get("seed", 0)), evaluation, p)


def load(run_dir: Path | str, p: float | None = None) -> SoftBarrierRun:
    """`barrax.load` for a soft-barrier run, with the certificate's level p in (0, 1) (default: the run's bound)."""
    record = read_record(run_dir)
    if record["method"] != METHOD:
        raise BarraxError(f"{run_dir} is a {record['method']!r} run, not {METHOD!r}")
    return restore(Path(run_dir), record, p)


# --- figures ---------------------------------------------------------------------------------------------------


def _projection(env) -> tuple[int, int]:
    names = list(env.spec.state_names)
    if "theta" in names:
        return names.index("x"), names.index("theta")
    return 0, 1


def _unsafe_outline(ax, env, i, j):
    """The unsafe set on the (i, j) projection: its box where the spec gives one, else `is_unsafe` on a grid of the
    (i, j) plane through the first initial state."""
    from matplotlib.patches import Rectangle

    spec = env.spec
    box = spec.unsafe_box
    kw = {"color": "tab:red", "alpha": 0.25}
    if box is not None:
        low, high = np.asarray(box[0]), np.asarray(box[1])
        lo_i, hi_i = float(max(low[i], spec.box_low[i])), float(min(high[i], spec.box_high[i]))
        lo_j, hi_j = float(max(low[j], spec.box_low[j])), float(min(high[j], spec.box_high[j]))
        ax.add_patch(Rectangle((lo_i, lo_j), hi_i - lo_i, hi_j - lo_j, label="unsafe set", **kw))
        return
    u, v = np.meshgrid(*(np.linspace(spec.box_low[k], spec.box_high[k], 201, dtype=np.float32) for k in (i, j)))
    states = np.tile(np.asarray(spec.sample_initial(jax.random.key(0)), np.float32), (u.size, 1))
    states[:, i], states[:, j] = u.ravel(), v.ravel()
    unsafe = np.asarray(jax.vmap(spec.is_unsafe)(jnp.asarray(states))).reshape(u.shape)
    if unsafe.any():
        ax.contourf(u, v, unsafe.astype(float), levels=[0.5, 1.5], colors=[kw["color"]], alpha=kw["alpha"])
        ax.fill([], [], label="unsafe set", **kw)  # the legend's entry


def trajectories_figure(groups: dict[str, np.ndarray], env, path: Path, title: str | None = None) -> Path:
    """Fig. 3: trajectories (k, T + 1, d) per group (e.g. the system and the model under the same Brownian
    increments) on a 2-D projection (sde2d: s1, s2; cart-pole: x, theta; rocket, UAV: x, y), with the unsafe set."""
    plt = figures.plt
    i, j = _projection(env)
    fig, ax = plt.subplots(figsize=(5.2, 4.2), layout="constrained")
    colours = {"system": "tab:blue", "model": "tab:orange"}
    for n, (name, traj) in enumerate(groups.items()):
        traj = np.asarray(traj)
        c = colours.get(name, f"C{n + 2}")
        style = "--" if name == "model" else "-"
        for k, t in enumerate(traj):
            ax.plot(t[:, i], t[:, j], style, color=c, lw=0.9, alpha=0.8, label=name if k == 0 else None)
        if traj.size:
            ax.plot(traj[:, 0, i], traj[:, 0, j], "k.", ms=3)
    _unsafe_outline(ax, env, i, j)
    ax.set_xlabel(env.spec.label(i))
    ax.set_ylabel(env.spec.label(j))
    ax.legend(fontsize=8)
    ax.set_title(title or f"{env.id}: learned policy on the system and on the model", fontsize=9)
    return figures.save_figure(fig, path)


def barrier_curves(runs: dict[str, list[dict]], path: Path, env_id: str) -> Path:
    """Figs. 4-7: per iteration, the supermartingale term mean(E[B(s')] - B(s)) on model states, max B on S_0 and
    min B on S_u, one line per run."""
    plt = figures.plt
    keys = [("supermartingale", "supermartingale term (Lie)"), ("b_init_max", "max B on S_0"), ("b_unsafe_min", "min B on S_u")]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2), layout="constrained")
    for ax, (key, label) in zip(axes, keys):
        for name, rows in runs.items():
            ax.plot([r["iteration"] for r in rows], [r[key] for r in rows], marker=".", label=name)
        ax.set_xlabel("iteration of Algorithm 1")
        ax.set_title(f"{env_id}: {label}", fontsize=9)
    axes[0].axhline(0.0, color="gray", lw=0.8, ls=":")
    axes[0].legend(fontsize=7)
    return figures.save_figure(fig, path)


def report(result: SoftBarrierResult, seed: int) -> str:
    """The run's report.md."""
    c, e, t = result.config, result.evaluation, result.timing
    rows = [
        ["empirical safe rate s_e", f"{100 * e['safe_rate']:.1f} % ({e['eval_unsafe']} unsafe of {e['eval_episodes']})"],
        ["practical lower bound 1 - eta (Remark 2, with the slack)", f"{100 * e['bound']:.1f} %"],
        ["the same without the slack term (the paper's reading)", f"{100 * e.get('bound_no_slack', float('nan')):.1f} %"],
        ["supermartingale slack of the Remark 2 barrier (sampled max)", f"{e.get('bound_slack', float('nan')):.2e}"],
        ["Delta (model vs system, same Brownian increments)", f"{e['delta']:.4f}"],
        ["max B on model trajectories / min B on S_u + Delta", f"{e['bound_b_max']:.4f} / {e['bound_b_unsafe_min']:.4f}"],
        ["eta* (Theorem 1 on the model, sampled)", f"{e['eta_star']:.4f} (slack {e['eta_slack']:.2e})"],
        ["return J(pi)", f"{e['return_mean']:.1f} (std {e['return_std']:.1f})"],
        ["real steps (training, final data, bound pairs, evaluation)", f"{e['real_steps']:,}"],
        ["real trajectories / unsafe ones", f"{e['real_episodes']:,} / {e['unsafe_trajectories']:,}"],
        [
            "wall time (training loop / this seed's share)",
            f"{t['train_time']:.0f} s / {t['wall_time']:.0f} s ({e.get('seeds_together', 1)} seeds vmapped)",
        ],
    ]
    it = [
        [
            str(r["iteration"]),
            f"{r['train_return']:.1f}",
            f"{r['train_unsafe_rate']:.3f}",
            f"{r['j_hat']:.1f}",
            f"{r['eta']:.3f}",
            f"{r['b_init_max']:.3f}",
            f"{r['b_unsafe_min']:.3f}",
            f"{r['supermartingale']:.2e}",
            f"{r['model_nll']:.2f}",
        ]
        for r in result.metrics
    ]
    headers = ["iteration", "real return", "real unsafe rate", "J_hat", "eta(theta)", "max B S_0", "min B S_u", "Lie"]
    headers.append("model NLL")
    return f"""# Soft barrier (Algorithm 1) on {c.env} (seed {seed}, lambda = {c.lam:g})

{c.iterations} iterations of Algorithm 1 ({c.real_episodes} real trajectories each, action noise {c.action_noise:g}), then
the final evaluation: model refit on {c.final_episodes} trajectories of the final policy, eta* (Theorem 1), the practical
bound of Remark 2 from {c.bound_trajectories} paired trajectories (common random numbers), and s_e, J over
{c.eval_episodes} initial states on the true stochastic system.

{tables.markdown(["quantity", "value"], rows)}
Per iteration (real = the noisy training trajectories on the true system; Lie = mean(E[B(s')] - B(s)) on model states):

{tables.markdown(headers, it)}
![trajectories](figures/trajectories.png)

![barrier training](figures/barrier_training.png)

![training](figures/training.png)
"""


__all__ = ["METHOD", "SoftBarrierRun", "barrier_curves", "load", "restore", "save", "train_run", "trajectories_figure"]
