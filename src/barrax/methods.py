"""The method registry: every method as the CLI (`barrax train NAME`), `barrax.load` and the experiments see it.

Adding a method is one `Method` entry in `METHODS` plus its own package: the CLI's `train` command, its help and
`barrax.load` are generated from the entry.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from . import tuning
from ._config import merged
from ._errors import unknown
from .baselines import BASELINES
from .baselines import presets as baseline_presets
from .crabs import cotrain
from .crabs import run as crabs_pretrain
from .crabs import trained as crabs_trained
from .crabs.pretrain import PretrainConfig
from .soft_barrier import train as soft_barrier_train
from .soft_barrier import trained as soft_barrier_trained
from .svf import offline as svf_offline
from .svf import online as svf_online
from .svf import run as svf_run


@dataclass(frozen=True)
class Option:
    """An extra `barrax train` option of one method, passed to its `train_run` as a keyword."""

    name: str
    type: Any
    default: Any
    help: str


KINDS = ("JAX", "JAX stochastic", "black box", "Discrete actions", "Box actions")
"""The columns of the applicability matrix (`barrax methods`): system kinds (a `SafeEnv` with known dynamics, one with
a diffusion, a gymnasium `GymSystem`) and action kinds."""


@dataclass(frozen=True)
class Applies:
    """Where a method or check applies: one entry per `KINDS` column ("yes", "no" or a short qualification), and
    what it needs beyond the system."""

    cells: tuple[str, str, str, str, str]
    needs: str

    def row(self, name: str) -> list[str]:
        return [name, *self.cells, self.needs]


@dataclass(frozen=True)
class Method:
    """One method: its config, presets and run module.

    The run module provides `train_run(config, seed, out, overwrite, progress, **options) -> (run, evaluation)`
    (`progress(done, total, row=None)` is called as training advances; a resumable method's also takes
    `checkpointing=None`, a `barrax.checkpoints.Checkpointing`), `restore(run_dir, record) -> run` for
    `barrax.load`, `summary(config, evaluation) -> (title, rows)` for the CLI's table, and optionally
    `progress_note(row) -> str`. They are looked up when called, so the module stays the one place they live.

    Attributes:
        name: the CLI name (`barrax train NAME`) and the `method` of its run records.
        summary: one line for `barrax train --help`.
        config_type: the frozen dataclass of its config (every field is a CLI option).
        presets: named budgets; the first is the default (empty: the config's defaults).
        preset: `(preset name or None, env or None) -> config`.
        module: the run module (a module, or an object with the same functions: a `barrax.baselines.Baseline`).
        default_out: the default `--out`.
        options: extra CLI options, passed to `train_run` as keywords.
        applies: where it applies (`barrax methods`).
    """

    name: str
    summary: str
    config_type: type
    presets: tuple[str, ...]
    preset: Callable[[str | None, str | None], Any]
    module: ModuleType | Any
    default_out: str
    applies: Applies
    options: tuple[Option, ...] = ()

    def config(self, preset: str | None = None, env: str | None = None, **changes: Any) -> Any:
        """The config of `preset` (None: the method's default) on `env` (None: the preset's system): the preset's
        settings for that system, then `env` itself and `changes` (a field's value, or a dict of changes to a nested
        config), as `barrax train` makes it before its flags apply. The experiments make their configs here.

        Raises:
            BarraxError: an unknown preset (naming the method's) or field."""
        if preset is not None and preset not in self.presets:
            raise unknown(f"{self.name} preset", preset, self.presets or ["none: the config's defaults"])
        return merged(self.preset(preset, env), {"env": env} if env is not None else {}, changes)

    @property
    def resumable(self) -> bool:
        """Whether its `train_run` takes `checkpointing` (a `barrax.checkpoints.Checkpointing`): `--resume` and
        `--checkpoint-every` apply."""
        return "checkpointing" in inspect.signature(self.module.train_run).parameters

    @property
    def vmaps_seeds(self) -> bool:
        """Whether its run module has `train_runs(config, seeds, outs, checkpointing=None, progress=None)`: several
        seeds trained in one vmapped program (`barrax sweep --vmap-seeds`)."""
        return hasattr(self.module, "train_runs")

    def train_run(self, config, seed: int, out: Path, overwrite: bool, progress: Callable, **options):
        return self.module.train_run(config, seed, out, overwrite, progress, **options)

    def restore(self, run_dir: Path, record: dict):
        return self.module.restore(run_dir, record)

    def report(self, config, evaluation: dict) -> tuple[str, list[tuple[str, str]]]:
        return self.module.summary(config, evaluation)

    def progress_note(self, row: dict | None) -> str:
        """What the progress line shows after a step that reported `row` ('' if nothing)."""
        note = getattr(self.module, "progress_note", None)
        return note(row) if note and row else ""


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            name="svf",
            summary="safe value function (DQN, zero-one reward)",
            config_type=svf_online.SvfConfig,
            presets=("quick", "paper"),
            preset=lambda name, env: svf_online.preset(name or "quick"),
            module=svf_run,
            default_out="runs/svf",
            applies=Applies(("yes", "yes", "no", "yes", "discretised (box_actions)"), "nothing more"),
        ),
        Method(
            name="crabs-pretrain",
            summary="CRABS certificate of a safe controller (shipped, an LQR or the user's), fitted on the true dynamics",
            config_type=PretrainConfig,
            presets=(),
            preset=lambda name, env: PretrainConfig(),
            module=crabs_pretrain,
            default_out="runs/crabs-pretrain",
            applies=Applies(
                ("yes", "no", "no", "no", "yes"), "a safe controller: shipped, lqr (about an equilibrium) or an import path"
            ),
        ),
        Method(
            name="crabs",
            summary="CRABS: certificate, model and policy co-trained with zero-violation exploration",
            config_type=cotrain.CrabsConfig,
            presets=cotrain.PRESETS,
            preset=lambda name, env: cotrain.preset(name or "quick", env),
            module=crabs_trained,
            default_out="runs/crabs",
            applies=Applies(
                ("yes", "no", "MuJoCo twins of shipped tasks", "no", "yes"),
                "a safe controller: shipped, lqr (about an equilibrium) or an import path",
            ),
        ),
        Method(
            name="soft-barrier",
            summary="soft barrier with a neural SDE model (Algorithm 1), safety-probability bound",
            config_type=soft_barrier_train.SoftBarrierConfig,
            presets=soft_barrier_train.PRESET_NAMES,
            preset=lambda name, env: soft_barrier_train.preset(name or "quick", env or tuning.soft_barrier.DEFAULT_ENV),
            module=soft_barrier_trained,
            default_out="runs/soft-barrier",
            applies=Applies(
                ("no: needs a diffusion", "yes", "no", "no", "yes"), "nothing more (generic settings for a new system)"
            ),
        ),
        Method(
            name="svf-offline",
            summary="safe value function from offline data of a black-box system (CQL or TD3+BC critic)",
            config_type=svf_offline.OfflineConfig,
            presets=svf_offline.PRESETS,
            preset=lambda name, env: svf_offline.preset(name or "quick", env or tuning.svf_offline.DEFAULT_ENV),
            module=svf_offline,
            default_out="runs/svf-offline",
            applies=Applies(("no", "no", "yes", "no", "yes"), "a dataset (barrax data make, or any Minari dataset)"),
            options=(Option("root", Path | None, None, "Dataset store (default: $BARRAX_DATA, else the user cache dir)."),),
        ),
    )
}

_BASELINE_SUMMARIES = {
    "ppo-lag": "baseline: PPO-Lagrangian (CMDP; a cost and its limit)",
    "focops": "baseline: FOCOPS (CMDP; first-order constrained update)",
    "cpo": "baseline: CPO (CMDP; trust region with a linearised cost bound)",
    "recovery-rl": "baseline: RecoveryRL (safety critic and recovery policy, free offline data)",
    "sqrl": "baseline: SQRL (safety critic pretrained offline, rejection filter)",
}
_CMDP_APPLIES = Applies(("yes", "yes", "no", "no", "yes"), "a cost: indicator, or distance to S_u")
_CRITIC_APPLIES = Applies(("yes", "yes", "no", "no", "yes"), "a safe controller (the offline data)")


def _baseline(name: str) -> Method:
    b = BASELINES[name]
    return Method(
        name=name,
        summary=_BASELINE_SUMMARIES[name],
        config_type=b.config_type,
        presets=baseline_presets.PRESETS,
        preset=lambda preset, env: baseline_presets.preset(name, preset or "quick", env),
        module=b,
        default_out=f"runs/{name}",
        applies=_CMDP_APPLIES if name in ("ppo-lag", "focops", "cpo") else _CRITIC_APPLIES,
    )


METHODS.update({name: _baseline(name) for name in BASELINES})


CHECKS: dict[str, Applies] = {
    "verify sampled": Applies(("yes", "yes", "yes", "yes", "yes"), "a run"),
    "verify kernel": Applies(("yes, up to 4-D", "the drift's", "no", "yes", "yes (a grid of actions)"), "a system"),
    "verify prove": Applies(("yes", "the drift's", "no", "yes", "yes"), "an svf, crabs or crabs-pretrain run"),
}
"""Where each `barrax verify` check applies (`barrax methods`)."""


def matrix() -> tuple[list[str], list[list[str]]]:
    """The applicability matrix of every method and check: (headers, rows)."""
    rows = [m.applies.row(name) for name, m in METHODS.items()] + [a.row(name) for name, a in CHECKS.items()]
    return ["method or check", *KINDS, "needs"], rows


def get(name: str, kind: str = "method") -> Method:
    """The registered method `name`; a `BarraxError` listing the methods otherwise."""
    if name not in METHODS:
        raise unknown(kind, name, METHODS)
    return METHODS[name]
