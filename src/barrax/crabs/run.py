"""`crabs-pretrain` runs: the CRABS certificate of a shipped safe controller, fitted on the true dynamics.

The run directory holds the config, the certificate checkpoint, an evaluation on the true dynamics and a
report; `barrax.load` restores it with `.certificate`, `.policy` (the controller), `.filter` (Algorithm 3 with
the true dynamics) and `.closed_loop(alpha)` for `barrax verify prove`.
"""

from __future__ import annotations

import dataclasses
import io
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from ..envs import make_jax
from ..evaluate import rollout, summarize
from ..filters import NextStateShield
from ..policies import Deterministic, Uniform
from ..report import figures, tables
from ..runs import Run, RunWriter, eval_seed, read_checkpoint, read_config, record
from ..verify.prove import ClosedLoop
from .certificate import Barrier
from .controllers import safe_controller
from .pretrain import PretrainConfig, fit

METHOD = "crabs-pretrain"


class PretrainRun(Run):
    """A restored `crabs-pretrain` run."""

    method = METHOD

    def __init__(self, run_dir: Path | None, config: PretrainConfig, barrier: Barrier, seed: int, refine_states=None):
        self.run_dir, self.config, self.barrier, self.seed = run_dir, config, barrier, seed
        self.refine_states = np.zeros((0, barrier.s0.shape[0]), np.float32) if refine_states is None else refine_states
        self.env_id = config.env
        self.env = make_jax(config.env)
        self.controller = safe_controller(config.env, config.controller, config.lqr_state)
        self.safety_filter = _true_shield(self.env, barrier, self.controller)
        self._serve(barrier, self.controller, self.safety_filter, self.env.spec.dim)

    def closed_loop(self, alpha: float = 1.0) -> ClosedLoop:
        """The proof obligation: h with the controller on the true dynamics (alpha = 1: h(s') >= 0)."""
        spec = self.env.spec
        return ClosedLoop(
            self.barrier, self.env.dynamics, spec.margin, spec.box_low, spec.box_high, alpha, policy=self.controller
        )

    def refine(self, counterexamples, out: Path | str, overwrite: bool = False, seed: int | None = None) -> PretrainRun:
        """Fine-tune the certificate with `counterexamples` added to its training states; writes a new run."""
        states = np.concatenate(
            [self.refine_states, np.asarray(counterexamples, np.float32).reshape(-1, self.refine_states.shape[1])]
        )
        cfg = dataclasses.replace(self.config, steps=max(1000, self.config.steps // 3), lr=self.config.lr / 3)
        seed = self.seed + len(states) if seed is None else seed
        run, _ = train_run(cfg, seed, out, overwrite, extra_states=states, init=self.barrier, base_config=self.config)
        return run


def _true_shield(env, barrier: Barrier, controller) -> NextStateShield:
    """Algorithm 3 with the true dynamics as the predictor (K = 1) and the controller as the fallback."""
    return NextStateShield(barrier, lambda s, a: env.dynamics(s, a)[None], controller, env.action_space)


def evaluate(env, barrier: Barrier, controller, key: jax.Array, episodes: int = 100) -> dict:
    """Safety and coverage of the certificate and its shield, measured on the true dynamics."""
    k_box, k_shield, k_raw = jax.random.split(key, 3)
    states = env.spec.sample_box(k_box, 100_000)
    h = jax.jit(jax.vmap(barrier))(states)
    certified = h >= 0
    loop = ClosedLoop(barrier, env.dynamics, env.spec.margin, env.spec.box_low, env.spec.box_high, 1.0, policy=controller)
    violated = jax.jit(jax.vmap(loop.violated))(states)
    own = summarize(rollout(env, Deterministic(controller), jax.random.key(0), 1), env.spec.horizon, env.id)
    shield = _true_shield(env, barrier, controller)
    nominal = Uniform(env.action_space)
    shielded = summarize(rollout(env, nominal, k_shield, episodes, safety_filter=shield), env.spec.horizon, env.id)
    raw = summarize(rollout(env, nominal, k_raw, episodes), env.spec.horizon, env.id)
    n_cert = int(certified.sum())
    return {
        "coverage": float(certified.mean()),
        "box_samples": int(states.shape[0]),
        "certified_samples": n_cert,
        "sampled_violations": int(violated.sum()),
        "sampled_validity": float(1 - int(violated.sum()) / max(n_cert, 1)),
        "controller": own,
        "shielded_random": shielded,
        "unfiltered_random": raw,
        "h_s0": float(barrier(barrier.s0)),
    }


def train_run(
    config: PretrainConfig,
    seed: int = 0,
    out: Path | str = "runs/crabs-pretrain",
    overwrite: bool = False,
    progress: Callable | None = None,
    extra_states: np.ndarray | None = None,
    init: Barrier | None = None,
    base_config: PretrainConfig | None = None,
) -> tuple[PretrainRun, dict]:
    """Fit, evaluate on the true dynamics and write the run directory; returns the run and its evaluation.

    `progress` is accepted for the method registry's uniform signature: the fit is one jitted program, so it is not
    called."""
    config.validate()
    with RunWriter(out, overwrite) as w:  # `out` is checked before training, and the run kept if `out` appears meanwhile
        env = make_jax(config.env)
        controller = safe_controller(config.env, config.controller, config.lqr_state)
        t0 = time.perf_counter()
        barrier, rows = fit(config, env, controller, jax.random.key(seed), extra_states=extra_states, init=init)
        wall = time.perf_counter() - t0
        evaluation = evaluate(env, barrier, controller, jax.random.key(eval_seed(seed)))
        refine_states = np.zeros((0, env.spec.dim), np.float32) if extra_states is None else np.asarray(extra_states, np.float32)
        w.json(
            "config.json", record(METHOD, base_config or config, seed, refine_states=np.asarray(refine_states, float).tolist())
        )
        rows = [dict(r, seed=seed) for r in rows]
        w.jsonl("metrics.jsonl", rows)
        buf = io.BytesIO()
        eqx.tree_serialise_leaves(buf, barrier)
        w.path("checkpoint.eqx").write_bytes(buf.getvalue())
        w.json("eval.json", dict(evaluation, train_wall_time=wall))
        figures.certificate_slices({"h": barrier}, env.spec, w.path("figures/certificate.png"))
        figures.training_curves(rows, ["loss", "invariance"], w.path("figures/training.png"), xlabel="Adam steps")
        w.text("report.md", report(config, seed, evaluation, wall, len(refine_states)))
        path = w.commit()
    return PretrainRun(path, base_config or config, barrier, seed, refine_states), dict(evaluation, train_wall_time=wall)


def summary(config: PretrainConfig, ev: dict) -> tuple[str, list[tuple[str, str]]]:
    """The CLI's title and metric rows for a finished run."""
    rows = [
        ("coverage (box fraction with h >= 0)", f"{ev['coverage']:.4f}"),
        ("sampled one-step violations", f"{ev['sampled_violations']} of {ev['certified_samples']} certified samples"),
        ("controller from s0: violations", f"{int(ev['controller']['violations'])}"),
        (
            "random nominal through the shield: violations / passthrough",
            f"{int(ev['shielded_random']['violations'])} / {ev['shielded_random']['passthrough']:.3f}",
        ),
    ]
    return f"crabs-pretrain on {config.env}: fitted in {ev['train_wall_time']:.0f} s", rows


def report(config: PretrainConfig, seed: int, ev: dict, wall: float, n_refine: int) -> str:
    c, s, r = ev["controller"], ev["shielded_random"], ev["unfiltered_random"]
    rows = [
        ("h(s0)", f"{ev['h_s0']:.4f}"),
        ("coverage (box fraction with h >= 0)", f"{ev['coverage']:.4f}"),
        ("sampled one-step violations among certified box samples", f"{ev['sampled_violations']} / {ev['certified_samples']}"),
        (
            "controller from s0: length / return / violations",
            f"{c['length_mean']:.0f} / {c['return_mean']:.2f} / {int(c['violations'])}",
        ),
        (
            "random nominal through the shield: length / violations / passthrough",
            f"{s['length_mean']:.1f} / {int(s['violations'])} / {s['passthrough']:.3f}",
        ),
        ("random nominal, no shield: length / violations", f"{r['length_mean']:.1f} / {int(r['violations'])}"),
    ]
    return (
        f"# CRABS certificate of the shipped controller on {config.env} (seed {seed})\n\n"
        f"h(s) = 1 - softplus(f(s) - f(s0)) - B_safe(s), f an MLP {list(config.hidden)} (tanh), fitted for "
        f"{config.steps:,} steps on the true dynamics in {wall:.1f} s; {n_refine} refinement counterexample(s) in its "
        f"training set. Every number below is measured on the true dynamics of `{config.env}`.\n\n"
        + tables.markdown(["metric", "value"], rows)
        + "\nSampled checks are not proofs: run `barrax verify prove` on this directory.\n\n"
        "![certificate](figures/certificate.png)\n\n![training](figures/training.png)\n"
    )


def restore(run_dir: Path, record: dict) -> PretrainRun:
    """Rebuild a `PretrainRun` from its directory (called by `barrax.load`)."""
    config = read_config(run_dir, record, PretrainConfig)
    env = make_jax(config.env)
    skeleton = Barrier(env.spec, env.reset(jax.random.key(0)).s, config.hidden, key=jax.random.key(0))
    barrier = read_checkpoint(run_dir, skeleton)
    states = np.asarray(record.get("refine_states", []), np.float32).reshape(-1, env.spec.dim)
    return PretrainRun(run_dir, config, barrier, int(record.get("seed", 0)), states)
