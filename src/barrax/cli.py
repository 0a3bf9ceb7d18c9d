"""The `barrax` command line: `envs`, `train`, `eval`, `experiment`. Options come from dataclass configs (tyro)."""

from __future__ import annotations

import contextlib
import io
import re
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from ._errors import BarraxError, unknown
from .svf import PRESETS as SVF_PRESETS
from .svf import SvfConfig

console = Console(stderr=True)


def _out() -> Console:
    """stdout for tables; wide when not a terminal, so that piped tables are not folded."""
    c = Console()
    return c if c.is_terminal else Console(width=200)


def _parse(cls, args: list[str], prog: str, default=None):
    """tyro.cli with its error boxes folded into one `error:` line (exit 2)."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            return tyro.cli(cls, args=args, prog=prog, default=default)
    except SystemExit as e:
        text = buf.getvalue()
        if e.code in (0, None):
            sys.stderr.write(text)
            raise
        lines = [re.sub(r"[\u2500-\u257f]", "", line).strip() for line in text.splitlines()]
        lines = [line for line in lines[1:] if line and not line.startswith("For full helptext")]
        raise BarraxError(" ".join(lines) or text.strip()) from None


def _preset_arg(args: list[str], allowed, default: str) -> str:
    for i, a in enumerate(args):
        value = (
            args[i + 1] if a == "--preset" and i + 1 < len(args) else a.split("=", 1)[1] if a.startswith("--preset=") else None
        )
        if value is not None:
            if value not in allowed:
                raise unknown("preset", value, allowed)
            return value
    return default


def _progress():
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} chunks"),
        TimeElapsedColumn(),
        console=console,
    )


# --- barrax envs ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Envs:
    """List every safe system: state and action spaces, horizon, dt, initial set and unsafe set."""


def run_envs(cmd: Envs) -> None:
    from .envs import summaries
    from .report import tables

    rows = summaries()
    headers = list(rows[0])
    tables.show("barrax systems", headers, [[r[h] for h in headers] for r in rows], _out())


# --- barrax train svf ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainSvf:
    """Train a safe value function: DQN on the zero-one safety reward, h = max_a Q - R."""

    config: Annotated[SvfConfig, tyro.conf.arg(name="")]
    preset: Literal["quick", "paper"] = "quick"
    """Named budget: quick (minutes) or paper (the paper's 2M steps); other options override its fields."""
    seed: int = 0
    """Random seed."""
    out: Path = Path("runs/svf")
    """Run directory to create."""
    overwrite: bool = False
    """Replace `out` if it exists."""


def run_train(args: list[str]) -> None:
    methods = {"svf": run_train_svf}
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: barrax train METHOD [OPTIONS]\n\nmethods:\n  svf    safe value function (DQN, zero-one reward)\n\n"
            "`barrax train METHOD --help` lists the method's options."
        )
        return
    if args[0] not in methods:
        raise unknown("method", args[0], methods)
    methods[args[0]](args[1:])


def run_train_svf(args: list[str]) -> None:
    from .report import tables
    from .svf import train_run
    from .svf.run import metric_rows

    name = _preset_arg(args, SVF_PRESETS, "quick")
    cmd = _parse(TrainSvf, args, "barrax train svf", default=TrainSvf(config=SVF_PRESETS[name], preset=name))
    cfg = cmd.config
    cfg.validate()  # before the progress bar, so that a bad value is the only line printed
    if cmd.out.exists() and not cmd.overwrite:
        raise BarraxError(f"{cmd.out} already exists; choose another --out or pass --overwrite")
    with _progress() as bar:
        task = bar.add_task(f"svf {cfg.train_env_id} seed {cmd.seed}", total=None)
        run, evaluation = train_run(cfg, cmd.seed, cmd.out, cmd.overwrite, lambda i, n: bar.update(task, completed=i, total=n))
    title = f"svf on {cfg.eval_env_id}: trained {evaluation['train_steps']:,} steps in {evaluation['train_wall_time']:.0f} s"
    tables.show(title, ["metric", "value"], metric_rows(evaluation, cfg.validity_alpha), _out())
    console.print(f"run written to {run.run_dir} (report: {run.run_dir / 'report.md'})")


# --- barrax eval --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Eval:
    """Re-evaluate a run on the true dynamics, and its filter on the gymnasium version of the system."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory."""
    episodes: int = 200
    """Episodes per nominal policy (JAX rollouts)."""
    gym_episodes: int = 20
    """Episodes of the filtered random policy on gymnasium's own version of the system (e.g. CartPole-v1); 0 skips."""
    seed: int = 0
    """Evaluation seed."""


def run_eval(cmd: Eval) -> None:
    import gymnasium
    import jax

    from . import gym, svf
    from .envs import SafetyWrapper, make
    from .evaluate import rollout_gym, summarize
    from .filters import ShieldWrapper
    from .policies import Uniform
    from .report import tables
    from .runs import load
    from .svf.run import metric_rows

    if cmd.episodes < 1 or cmd.gym_episodes < 0:
        raise BarraxError(f"--episodes must be >= 1 and --gym-episodes >= 0, got {cmd.episodes} and {cmd.gym_episodes}")
    run = load(cmd.run_dir)
    cfg = replace(run.config, eval_episodes=cmd.episodes)
    evaluation = svf.evaluate(cfg, run.q, jax.random.key(cmd.seed))
    rows = metric_rows(evaluation, cfg.validity_alpha)
    if cmd.gym_episodes:
        system = make(run.env_id)
        gym_id = system.reference_gym_id or run.env_id
        base = SafetyWrapper(gymnasium.make(gym_id), system.spec.is_unsafe) if system.reference_gym_id else gym.make(gym_id)
        eps = rollout_gym(
            ShieldWrapper(base, run.safety_filter, seed=cmd.seed), Uniform(system.action_space), cmd.gym_episodes, seed=cmd.seed
        )
        s = summarize(eps, system.spec.horizon, gym_id)
        rows.append(
            (
                f"{gym_id} (gymnasium, its own starts): filtered random length, {cmd.gym_episodes} episodes",
                f"{s['length_mean']:.1f}",
            )
        )
        rows.append((f"{gym_id} (gymnasium): passthrough", f"{s['passthrough']:.3f}"))
    tables.show(f"{cmd.run_dir}: {run.method} on {cfg.eval_env_id}", ["metric", "value"], rows, _out())


# --- barrax experiment ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Experiment:
    """Run a named reproduction of a paper's tables and figures and write its report."""

    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """The experiment: svf-cartpole-ablation."""
    preset: str = "quick"
    """quick (minutes) or paper (the paper's budget)."""
    seeds: int | None = None
    """Number of seeds (default: the preset's)."""
    out: Path | None = None
    """Report directory (default: runs/experiments/NAME-PRESET)."""
    overwrite: bool = False
    """Replace `out` if it exists."""
    only: tuple[str, ...] = ()
    """Run only these settings of the experiment (e.g. SIGMOID_SUP); default: all."""


def run_experiment(cmd: Experiment) -> None:
    from .experiments import EXPERIMENTS
    from .report import tables

    if cmd.name not in EXPERIMENTS:
        raise unknown("experiment", cmd.name, EXPERIMENTS)
    exp = EXPERIMENTS[cmd.name]
    if cmd.preset not in exp.PRESETS:
        raise unknown("preset", cmd.preset, exp.PRESETS)
    if cmd.seeds is not None and cmd.seeds < 1:
        raise BarraxError(f"--seeds must be >= 1, got {cmd.seeds}")
    out = cmd.out or Path("runs/experiments") / f"{cmd.name}-{cmd.preset}"
    if out.exists() and not cmd.overwrite:
        raise BarraxError(f"{out} already exists; choose another --out or pass --overwrite")
    with _progress() as bar:
        tasks: dict[str, int] = {}

        def progress(label, i, n):
            if label not in tasks:
                tasks[label] = bar.add_task(label, total=n)
            bar.update(tasks[label], completed=i)

        path = exp.run(cmd.preset, out, seeds=cmd.seeds, overwrite=cmd.overwrite, progress=progress, only=cmd.only)
    tables.show(cmd.name, exp.HEADERS, exp.summary_rows(path), _out())
    console.print(f"report written to {path / 'report.md'}")


# --- entry point ----------------------------------------------------------------------------------------------------

USAGE = """usage: barrax COMMAND [OPTIONS]

barrax: learn, use and verify barrier certificates for safe reinforcement learning.

commands:
  envs          list the safe systems
  train         train a certificate (`barrax train svf --help`)
  eval          re-evaluate a run on the true dynamics
  experiment    reproduce a paper's table or figure (svf-cartpole-ablation)

`barrax COMMAND --help` shows a command's options.
"""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "envs": lambda a: run_envs(_parse(Envs, a, "barrax envs")),
        "train": run_train,
        "eval": lambda a: run_eval(_parse(Eval, a, "barrax eval")),
        "experiment": lambda a: run_experiment(_parse(Experiment, a, "barrax experiment")),
    }
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    try:
        if args[0] not in commands:
            raise unknown("command", args[0], commands)
        commands[args[0]](args[1:])
    except BarraxError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; nothing half-written was kept", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
