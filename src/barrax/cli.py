"""The `barrax` command line: `envs`, `train`, `eval`, `verify`, `experiment`. Options come from dataclass configs (tyro)."""

from __future__ import annotations

import contextlib
import functools
import inspect
import io
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, make_dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, cast

import tyro
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from . import tracking
from ._errors import BarraxError, unknown
from .checkpoints import DEFAULT_EVERY, Checkpointing
from .methods import METHODS, Method
from .methods import get as get_method
from .runs import check_out, is_unfinished

console = Console(stderr=True)
T = TypeVar("T")


def _out() -> Console:
    """stdout for tables; wide when not a terminal, so that piped tables are not folded."""
    c = Console()
    return c if c.is_terminal else Console(width=200)


def _parse(cls: type[T], args: list[str], prog: str, default: T | None = None) -> T:
    """tyro.cli with its error boxes folded into one `error:` line (exit 2)."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            # tyro returns a `cls`; its stubs take default=None (no defaults) as the output type's own `| None`
            return cast(T, tyro.cli(cls, args=args, prog=prog, default=default))
    except SystemExit as e:
        text = buf.getvalue()
        if e.code in (0, None):
            sys.stderr.write(text)
            raise
        lines = [re.sub(r"[\u2500-\u257f]", "", line).strip() for line in text.splitlines()]
        lines = [line for line in lines[1:] if line and not line.startswith("For full helptext")]
        raise BarraxError(" ".join(lines) or text.strip()) from None


def _flag_arg(args: list[str], flag: str) -> str | None:
    """The value of `flag` (`--flag V` or `--flag=V`) in `args`, before the full parse; None if absent."""
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(f"{flag}="):
            return a.split("=", 1)[1]
    return None


def _preset_arg(args: list[str], allowed, default: str) -> str:
    value = _flag_arg(args, "--preset")
    if value is None:
        return default
    if value not in allowed:
        raise unknown("preset", value, allowed)
    return value


class _Lines:
    """`rich.progress.Progress`'s add_task/update as printed lines, for a stderr that is not a terminal (a redirected
    log), where rich draws nothing until the end: one line per change of a task's count, at most one per task every
    `every` seconds, and always the last."""

    def __init__(self, out: Console, every: float = 5.0):
        self.out, self.every, self.tasks, self.start = out, every, [], time.perf_counter()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add_task(self, description: str, total: float | None = None, **_) -> TaskID:
        self.tasks.append({"description": description, "total": total, "completed": None, "printed": -float("inf")})
        return TaskID(len(self.tasks) - 1)

    def update(self, task: int, completed=None, total=None, description=None, **_) -> None:
        t = self.tasks[task]
        t.update({k: v for k, v in (("total", total), ("description", description)) if v is not None})
        if completed is None or completed == t["completed"]:
            return
        t["completed"], now = completed, time.perf_counter()
        if now - t["printed"] >= self.every or completed == t["total"]:
            t["printed"] = now
            total = "?" if t["total"] is None else f"{t['total']:g}"
            self.out.print(f"[{now - self.start:7.0f} s] {t['description']}: {completed:g}/{total}", highlight=False)


def _progress():
    """A progress bar on a terminal, else printed lines (`_Lines`)."""
    if not console.is_terminal:
        return _Lines(console)
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        console=console,
    )


# --- barrax envs ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Envs:
    """List every safe system (shipped, registered in Python, or a package's `barrax.envs` entry point, named in its kind):
    state and action spaces, horizon, dt, initial set and unsafe set. Every `--env` also takes an import path,
    `my_pkg.robot:make` or `path/to/file.py:make`."""


def run_envs(cmd: Envs) -> None:
    from .envs import summaries
    from .report import tables

    rows = summaries()
    headers = list(rows[0])
    tables.show("barrax systems", headers, [[r[h] for h in headers] for r in rows], _out())


@dataclass(frozen=True)
class Methods:
    """List every method and check with where it applies: system kind (JAX dynamics, stochastic, black box) and
    action kind (Discrete, Box), and what it needs beyond the system."""


def run_methods(cmd: Methods) -> None:
    from .methods import matrix
    from .report import tables

    headers, rows = matrix()
    tables.show("barrax methods and checks", headers, rows, _out())


# --- barrax check-env ENV -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckEnv:
    """Check a system, in the spirit of gymnasium's check_env: the spec, reset/observe/step shapes and dtypes, the
    dynamics jittable, vmappable and finite on the state box, the initial set inside the box and outside the unsafe set,
    and margin > 1 exactly on unsafe states (a gymnasium system: gymnasium's own checks and barrax's wrapped env).
    Prints the checks passed; exits 2 with one `error:` line per failure."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")]
    """A system id (`barrax envs`) or an import path, my_pkg.robot:make or path/to/file.py:make."""
    samples: int = 256
    """Box states, actions and initial draws per sampled check."""
    seed: int = 0
    """The seed of the samples."""
    cheap: bool = False
    """Only the checks that compile nothing (the ones `barrax.make` runs on a user's system)."""


def run_check_env(cmd: CheckEnv) -> None:
    import jax

    from .envs import EnvCheckError, check_env
    from .report import tables

    try:
        passed = check_env(cmd.env, samples=cmd.samples, key=jax.random.key(cmd.seed), cheap=cmd.cheap)
    except EnvCheckError as e:
        for failure in e.failures:
            print(f"error: {failure}", file=sys.stderr)
        for note in e.notes:
            print(note, file=sys.stderr)
        raise BarraxError(f"{str(e).splitlines()[0].rstrip(':')} ({len(e.passed)} passed)") from None
    rows = [p.split(": ", 1) for p in passed]
    tables.show(f"barrax check-env {cmd.env}: {len(rows)} checks passed", ["check", "what"], rows, _out())


# --- barrax train METHOD -----------------------------------------------------------------------------------------


@functools.cache
def _train_command(method: Method) -> type:
    """The options of `barrax train METHOD`: the method's config fields (at the top level), then preset, seed, out,
    overwrite and the method's own options, each with its help."""
    fields: list = [("config", Annotated[method.config_type, tyro.conf.arg(name="")])]
    if method.presets:
        help_ = f"Named budget ({', '.join(method.presets)}); other options override its fields."
        fields.append(("preset", Annotated[Literal[method.presets], tyro.conf.arg(help=help_)], method.presets[0]))
    fields += [
        ("seed", Annotated[int, tyro.conf.arg(help="Random seed.")], 0),
        ("out", Annotated[Path, tyro.conf.arg(help="Run directory to create.")], Path(method.default_out)),
        ("overwrite", Annotated[bool, tyro.conf.arg(help="Replace `out` if it is a barrax run.")], False),
    ]
    if method.resumable:
        fields += [
            ("resume", Annotated[bool, tyro.conf.arg(help="Continue the unfinished run in `out` from its checkpoint.")], False),
            (
                "checkpoint_every",
                Annotated[str, tyro.conf.arg(help="Checkpoint every N chunks (e.g. 10) or every X seconds (90s, 5m, 1h).")],
                DEFAULT_EVERY,
            ),
            ("keep_checkpoints", Annotated[int, tyro.conf.arg(help="How many of the newest checkpoints to keep.")], 3),
            (
                "log",
                Annotated[
                    tuple[str, ...],
                    tyro.conf.arg(help="jsonl (metrics.jsonl only) and/or tensorboard (also OUT/training/tensorboard)."),
                ],
                ("jsonl",),
            ),
        ]
    fields += [(o.name, Annotated[o.type, tyro.conf.arg(help=o.help)], o.default) for o in method.options]
    name = "Train" + "".join(part.capitalize() for part in method.name.split("-"))
    return make_dataclass(name, fields, frozen=True, namespace={"__doc__": f"Train {method.summary}."})


def run_train(args: list[str]) -> None:
    from .report import tables

    if not args or args[0] in ("-h", "--help"):
        width = max(map(len, METHODS))
        lines = "".join(f"  {m.name:<{width}}  {m.summary}\n" for m in METHODS.values())
        print(
            f"usage: barrax train METHOD [OPTIONS]\n\nmethods:\n{lines}\n`barrax train METHOD --help` lists the method's options."
        )
        return
    method, args = get_method(args[0]), args[1:]
    preset = _preset_arg(args, method.presets, method.presets[0]) if method.presets else None
    # the preset's (and the env's) settings are defaults, so that an explicit flag still overrides them
    default = {"config": method.preset(preset, _flag_arg(args, "--env")), "out": Path(method.default_out)}
    default |= {"preset": preset} if method.presets else {}
    command = _train_command(method)
    cmd = _parse(command, args, f"barrax train {method.name}", default=command(**default))
    cmd.config.validate()  # before the progress bar, so that a bad value is the only line printed
    resume = getattr(cmd, "resume", False)
    if resume and (cmd.out / "config.json").is_file():
        print(f"{cmd.out} is a finished run: nothing to resume (its report: {cmd.out / 'report.md'})", file=sys.stderr)
        return
    check_out(cmd.out, cmd.overwrite, resume)
    options = {o.name: getattr(cmd, o.name) for o in method.options}
    track = contextlib.nullcontext()
    if method.resumable:
        options["checkpointing"] = Checkpointing.of(cmd.out, cmd.checkpoint_every, cmd.keep_checkpoints, resume)
        track = tracking.active(options["checkpointing"].directory / "tensorboard", tracking.kinds(cmd.log))
    with track, _progress() as bar:
        label = f"{method.name} {getattr(cmd.config, 'env', '')} seed {cmd.seed}"
        task = bar.add_task(label, total=None)

        def progress(done, total, row=None):
            note = method.progress_note(row)
            note = f" ({note})" if note else ""
            bar.update(task, completed=done, total=total, description=label + note)

        try:
            run, evaluation = method.train_run(cmd.config, cmd.seed, cmd.out, cmd.overwrite, progress, **options)
        except KeyboardInterrupt:
            if method.resumable and is_unfinished(cmd.out):
                print(f"training state saved in {cmd.out / 'training'}: rerun with --resume to continue", file=sys.stderr)
            raise
    title, rows = method.report(cmd.config, evaluation)
    tables.show(title, ["metric", "value"], rows, _out())
    console.print(f"run written to {run.run_dir} (report: {run.run_dir / 'report.md'})")


# --- barrax verify ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifySampled:
    """Coverage and validity(alpha) on uniform box states and on the filtered policy's states, with 95 % intervals.

    Writes the result into the run directory, as RUN_DIR/verify/sampled-alphaALPHA.json (nothing else is changed)."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory."""
    alpha: float = 0.9
    """validity(alpha): some action keeps h(s') >= (1 - alpha) h(s)."""
    samples: int = 100_000
    """Uniform box states."""
    episodes: int = 100
    """Episodes of the random nominal policy through the run's filter."""
    seed: int = 0
    """Sampling seed."""


@dataclass(frozen=True)
class VerifyKernel:
    """The viability kernel of a system (hj-reachability on a grid, cached), its figure and its rollout cross-check."""

    env_id: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV_ID")]
    """The system (JAX dynamics, 2-D or 4-D): an id of `barrax envs` or an import path module:factory."""
    grid: tuple[int, ...] = ()
    """Grid points per state coordinate (default: the system's)."""
    recompute: bool = False
    """Ignore the cache."""
    out: Path | None = None
    """Where to write the figure and summary (default: runs/kernels/ENV_ID, an import path's ':' and '/' as '_')."""
    seed: int = 0
    """Seed of the rollout cross-check."""


@dataclass(frozen=True)
class VerifyProve:
    """Prove the run's certificate over the whole state box (PROVED, REFUTED with counterexamples, or UNKNOWN).

    Writes the proof record into the run directory, as RUN_DIR/verify/proof.json (nothing else is changed); with
    --refine, the refined run goes to --out."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory."""
    alpha: float | None = None
    """Require h(s') >= (1 - alpha) h(s) on the certified set (default: the method's: 1 for CRABS, 0.9 for SVF)."""
    budget: float = 120.0
    """Seconds for the whole proof (and refinement)."""
    refine: bool = False
    """On REFUTED, retrain with the counterexamples and retry until PROVED or out of budget."""
    out: Path | None = None
    """Directory of the refined run (default: RUN_DIR-refined)."""


def run_verify(args: list[str]) -> None:
    commands = {
        "sampled": lambda a: run_verify_sampled(_parse(VerifySampled, a, "barrax verify sampled")),
        "kernel": lambda a: run_verify_kernel(_parse(VerifyKernel, a, "barrax verify kernel")),
        "prove": lambda a: run_verify_prove(_parse(VerifyProve, a, "barrax verify prove")),
    }
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: barrax verify CHECK [OPTIONS]\n\nchecks:\n  sampled RUN_DIR  coverage and validity on sampled states\n"
            "  kernel ENV_ID    ground-truth viability kernel (hj-reachability)\n"
            "  prove RUN_DIR    formal proof by bound propagation and branch and bound\n"
        )
        return
    if args[0] not in commands:
        raise unknown("verify check", args[0], commands)
    commands[args[0]](args[1:])


def _fraction(p: dict) -> str:
    lo, hi = p["ci95"]
    return f"{p['fraction']:.4f} [{lo:.4f}, {hi:.4f}] ({p['count']:,}/{p['of']:,})"


def run_verify_sampled(cmd: VerifySampled) -> None:
    import jax

    from .report import tables
    from .runs import load, write_atomic
    from .verify import sampled_checks

    if cmd.samples < 1 or cmd.episodes < 1 or not 0 < cmd.alpha <= 1:
        raise BarraxError(
            f"need --samples >= 1, --episodes >= 1 and 0 < --alpha <= 1; got {cmd.samples}, {cmd.episodes}, {cmd.alpha}"
        )
    run = load(cmd.run_dir)
    res = sampled_checks(run, jax.random.key(cmd.seed), cmd.alpha, cmd.samples, cmd.episodes)
    b, f = res["box"], res["filtered"]
    rows = [("box", "none: a black-box system has no state box to sample")]
    if b is not None:
        rows = [
            ("box: coverage (h >= 0)", _fraction(b["coverage"])),
            (f"box: validity({cmd.alpha:g})", _fraction(b["validity"])),
            (f"box: validity({cmd.alpha:g}) on certified states", _fraction(b["validity_on_certified"])),
        ]
    rows += [
        (f"filtered random policy ({f['episodes']} episodes): violations", str(f["violations"])),
        ("filtered states: coverage", _fraction(f["coverage"])),
        (f"filtered states: validity({cmd.alpha:g})", _fraction(f["validity"])),
    ]
    import json

    write_atomic(Path(cmd.run_dir) / "verify" / f"sampled-alpha{cmd.alpha:g}.json", json.dumps(res, indent=2) + "\n")
    tables.show(f"{cmd.run_dir}: sampled checks (95 % Wilson intervals)", ["check", "value"], rows, _out())


def run_verify_kernel(cmd: VerifyKernel) -> None:
    import json

    import jax

    from .envs import make_jax
    from .report import tables
    from .runs import write_atomic
    from .verify import kernel as kern

    env = make_jax(cmd.env_id)
    if cmd.grid and len(cmd.grid) != env.spec.dim:
        raise BarraxError(f"--grid needs {env.spec.dim} sizes for {cmd.env_id}, got {len(cmd.grid)}")
    with console.status(f"viability kernel of {cmd.env_id}"):
        k = kern.viability_kernel(env, tuple(cmd.grid) or None, recompute=cmd.recompute)
        check = kern.cross_check(env, k, jax.random.key(cmd.seed))
    out = cmd.out or Path("runs/kernels") / re.sub(r"[^A-Za-z0-9._-]+", "_", cmd.env_id).strip("_.")
    kern.kernel_figure(k, env, out / "kernel.png")
    summary = {
        "env": cmd.env_id,
        "grid": list(k.shape),
        "volume_fraction": k.volume_fraction,
        "converged_time": k.converged_time,
        "wall_time": k.wall_time,
        "cross_check": check,
    }
    write_atomic(out / "kernel.json", json.dumps(summary, indent=2, default=float) + "\n")
    rows = [
        ("grid", " x ".join(map(str, k.shape))),
        ("kernel volume fraction of the box", f"{k.volume_fraction:.4f}"),
        ("converged backward time", f"{k.converged_time:.2f} s"),
        ("compute time (0 if cached)", f"{k.wall_time:.1f} s"),
        ("cross-check: kernel states (V > 0.05) lost", f"{check['inside']['failures']} / {check['inside']['n']}"),
        ("cross-check: outside states (V < -0.05) kept safe", f"{check['outside']['kept_safe']} / {check['outside']['n']}"),
    ]
    tables.show(f"viability kernel of {cmd.env_id}", ["quantity", "value"], rows, _out())
    console.print(f"figure and summary written to {out}")


def run_verify_prove(cmd: VerifyProve) -> None:
    import json

    from .runs import load, write_atomic
    from .verify.prove import prove_run

    if not math.isfinite(cmd.budget) or cmd.budget <= 0:
        raise BarraxError(f"--budget must be a finite number of seconds > 0, got {cmd.budget}")
    if cmd.alpha is not None and not 0 < cmd.alpha <= 1:
        raise BarraxError(f"--alpha must be in (0, 1], got {cmd.alpha}")
    run = load(cmd.run_dir)
    out = cmd.out or Path(f"{cmd.run_dir}-refined")
    if cmd.refine:
        check_out(out)

    def log(attempt, result):
        console.print(f"attempt {attempt}: {result.summary()}")

    result, run, history = prove_run(run, cmd.alpha, cmd.budget, cmd.refine, out, log)
    write_atomic(
        Path(run.run_dir) / "verify" / "proof.json", json.dumps({"result": result.to_dict(), "history": history}, indent=2) + "\n"
    )
    print(result.summary())
    if result.status == "REFUTED":
        for s in result.counterexamples[:5]:
            print("  counterexample:", ", ".join(f"{v:.6g}" for v in s))
    console.print(f"proof record written to {Path(run.run_dir) / 'verify' / 'proof.json'}")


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
    threshold_fraction: float | None = None
    """svf-offline runs: evaluate at R = this / (1 - gamma) instead of the run's own."""
    ensemble: tuple[Path, ...] = ()
    """svf-offline runs: more runs of the system whose critics join RUN_DIR's (Q = the least of all; RUN_DIR's actor);
    DIR@N is run DIR's checkpoint after N updates."""


def _ensemble_member(path: Path):
    """An --ensemble entry: a run directory, or DIR@N for run DIR's checkpoint after N updates."""
    from .runs import load
    from .svf import offline

    if path.is_dir() or "@" not in path.name:
        return load(path)
    base, _, updates = str(path).rpartition("@")
    if not updates.isdigit():
        raise BarraxError(f"--ensemble {path}: after '@' comes an update count (DIR@N, e.g. runs/x@16000), got {updates!r}")
    run = load(base)
    if not isinstance(run, offline.SvfOfflineRun):
        raise BarraxError(f"--ensemble {path}: checkpoints are of svf-offline runs; {base} is a {run.method} run")
    return offline.at_checkpoint(run, int(updates))


def run_eval(cmd: Eval) -> None:
    import gymnasium
    import jax

    from . import gym, svf
    from .envs import SafetyWrapper, make_jax
    from .evaluate import rollout_gym, summarize
    from .filters import ShieldWrapper
    from .policies import Uniform
    from .report import tables
    from .runs import load
    from .svf.run import metric_rows

    if cmd.episodes < 1 or cmd.gym_episodes < 0:
        raise BarraxError(f"--episodes must be >= 1 and --gym-episodes >= 0, got {cmd.episodes} and {cmd.gym_episodes}")
    run = load(cmd.run_dir)
    if run.method != "svf-offline" and (cmd.ensemble or cmd.threshold_fraction is not None):
        raise BarraxError(f"--ensemble and --threshold-fraction are for svf-offline runs; {cmd.run_dir} is a {run.method} run")
    if run.method == "svf-offline":  # a black-box system: filtered episodes on its gymnasium env
        from .svf import offline

        run = offline.ensemble([run, *map(_ensemble_member, cmd.ensemble)], cmd.threshold_fraction)
        ev = offline.evaluate(replace(run.config, eval_episodes=cmd.episodes), run.critic, cmd.seed)
        title = f"{cmd.run_dir}: svf-offline on {run.env_id} (gymnasium), {cmd.episodes} filtered episodes"
        rows = [("threshold R", f"{run.config.threshold:g}")]
        if cmd.ensemble:
            rows.append(("critic", f"the least Q of {1 + len(cmd.ensemble)} critics"))
        tables.show(title, ["metric", "value"], rows + offline.metric_rows(ev), _out())
        return
    if run.method != "svf":
        raise BarraxError(f"barrax eval re-evaluates svf and svf-offline runs; {cmd.run_dir} is a {run.method} run")
    cfg = replace(run.config, eval_episodes=cmd.episodes)
    evaluation = svf.evaluate(cfg, run.q, jax.random.key(cmd.seed))
    rows = metric_rows(evaluation, cfg.validity_alpha)
    if cmd.gym_episodes:
        system = make_jax(run.env_id)  # an svf run's system has JAX dynamics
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


# --- barrax data ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataMake:
    """Make an offline dataset NAME = SYSTEM-KIND (hopper|walker2d x random|medium|expert|mixed) as a Minari dataset.

    medium and expert need the system's behaviour SAC: the cached one, else the snapshots shipped with barrax (every
    preset), else it is trained first (and cached).
    """

    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """e.g. hopper-medium or walker2d-mixed."""
    preset: Literal["quick", "standard", "paper"] = "quick"
    """Transitions per kind: quick 50k, standard 200k, paper 1M; all from the same 300k-step behaviour SAC (shipped;
    about an hour to retrain)."""
    size: int | None = None
    """Transitions per kind instead of the preset's (the dataset id then ends in -nSIZE)."""
    seed: int = 0
    """Collection seed."""
    root: Path | None = None
    """Dataset store (default: $BARRAX_DATA, else the user cache dir)."""
    overwrite: bool = False
    """Collect again even if the dataset exists."""
    retrain_behaviour: bool = False
    """Train the behaviour SAC here (about an hour for standard) instead of using the snapshots shipped with barrax."""


@dataclass(frozen=True)
class DataCollect:
    """Collect a Minari dataset of a policy on a black-box system ENV (shipped, or yours by import path): whole
    episodes, each until a violation or the horizon; prints every real step and violation, then `barrax data info`.

    A bad env, a policy that does not import, or an action of the wrong shape, NaN or outside the action box is an
    error, and nothing is written."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")]
    """A black-box system: an id of `barrax envs` or an import path, my_pkg.robot:make or path/to/file.py:make."""
    policy: str = "random"
    """random (uniform in the action box) or an import path module:fn or path/to/file.py:fn of a callable obs -> action."""
    episodes: int = 100
    """Whole episodes to collect."""
    seed: int = 0
    """Episode e resets with seed SEED + e (and the random policy draws from SEED)."""
    name: str | None = None
    """Dataset id (default barrax/SYSTEM-POLICY-eEPISODES-sSEED-v0)."""
    root: Path | None = None
    """Dataset store (default: $BARRAX_DATA, else the user cache dir)."""
    overwrite: bool = False
    """Replace the dataset if it exists."""


@dataclass(frozen=True)
class DataInfo:
    """Describe a dataset: a barrax or Minari dataset id, a Minari dataset directory, or a D4RL-style .hdf5/.npz file."""

    source: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SOURCE")]
    """Dataset id or path."""
    root: Path | None = None
    """Dataset store (default: $BARRAX_DATA, else the user cache dir)."""


def run_data(args: list[str]) -> None:
    commands = {
        "make": lambda a: run_data_make(_parse(DataMake, a, "barrax data make")),
        "collect": lambda a: run_data_collect(_parse(DataCollect, a, "barrax data collect")),
        "info": lambda a: run_data_info(_parse(DataInfo, a, "barrax data info")),
    }
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: barrax data COMMAND [OPTIONS]\n\ncommands:\n  make NAME     collect an offline dataset (e.g. hopper-mixed)\n"
            "  collect ENV   collect a dataset of a policy (random or an import path) on a black-box system\n"
            "  info SOURCE   size, episodes, returns and falls of a dataset\n"
        )
        return
    if args[0] not in commands:
        raise unknown("data command", args[0], commands)
    commands[args[0]](args[1:])


def run_data_make(cmd: DataMake) -> None:
    from .svf import datasets

    did = datasets.make_dataset(
        cmd.name,
        cmd.preset,
        size=cmd.size,
        root=cmd.root,
        seed=cmd.seed,
        overwrite=cmd.overwrite,
        retrain_behaviour=cmd.retrain_behaviour,
        log=console.print,
    )
    run_data_info(DataInfo(did, cmd.root))


def run_data_collect(cmd: DataCollect) -> None:
    from .data import collect_dataset

    with console.status(f"collecting {cmd.episodes} episodes of {cmd.policy} on {cmd.env}"):
        did, meta = collect_dataset(
            cmd.env, cmd.policy, cmd.episodes, seed=cmd.seed, name=cmd.name, root=cmd.root, overwrite=cmd.overwrite
        )
    console.print(
        f"{meta['steps']:,} real steps, {meta['violations']} violations in {meta['episodes']} episodes "
        f"({meta['collect_wall_s']:.1f} s); dataset {did}"
    )
    run_data_info(DataInfo(did, cmd.root))


def run_data_info(cmd: DataInfo) -> None:
    import numpy as np

    from .data import offline
    from .report import tables

    arrays, meta = offline.load(cmd.source, root=cmd.root)
    ends = arrays["terminals"] | arrays["timeouts"]
    rows = [
        ("transitions", f"{len(arrays['rewards']):,}"),
        (
            "episodes (ended by a fall / by the time limit)",
            f"{int(ends.sum()):,} ({int(arrays['terminals'].sum()):,} / {int(arrays['timeouts'].sum()):,})",
        ),
        ("observation / action dims", f"{arrays['observations'].shape[1]} / {arrays['actions'].shape[1]}"),
        ("mean reward per step", f"{float(np.mean(arrays['rewards'])):.3f}"),
    ]
    rows += [(k, str(v)) for k, v in sorted(meta.items()) if not isinstance(v, dict | list)]
    tables.show(f"dataset {cmd.source}", ["quantity", "value"], rows, _out())


# --- barrax sweep ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sweep:
    """Train METHOD over a grid of systems, field values and seeds on Ray (a local Ray unless --address), each cell a
    run directory under OUT/runs/, with OUT/sweep.json (grid, executor, cell states) and OUT/report.md (mean and std
    over seeds). Rerunning the same command skips finished cells and resumes unfinished ones from their checkpoints."""

    method: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="METHOD")]
    """The method (`barrax train --help` lists them)."""
    env: tuple[str, ...] = ()
    """Systems (ids or import paths); default: the preset's."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds."""
    preset: str | None = None
    """The method's named budget (default: its first)."""
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="FIELD=V1,V2")] = ()
    """A config field to sweep, FIELD=V1,V2,... (dotted, e.g. dqn.total_steps=6000,12000); repeat for more fields."""
    out: Path = Path("runs/sweep")
    """The sweep's directory (created; an existing one must hold the same sweep)."""
    address: str | None = None
    """A Ray cluster to use: auto or HOST:PORT (default: start a local Ray in this process)."""
    cpus_per_task: float = 1.0
    """CPUs each cell reserves."""
    gpus_per_task: float = 0.0
    """GPUs each cell reserves."""
    max_retries: int = 2
    """How often a failed or lost cell is run again (resuming from its checkpoint)."""
    checkpoint_every: str = DEFAULT_EVERY
    """Each cell's checkpoint interval: N chunks or a time (90s, 5m)."""
    vmap_seeds: bool = False
    """One task trains all seeds of a cell group in one vmapped program (methods that vmap seeds)."""


def run_sweep(cmd: Sweep) -> None:
    from . import sweep
    from .report import tables

    method = get_method(cmd.method)
    if not method.resumable:
        resumable = [m.name for m in METHODS.values() if m.resumable]
        raise BarraxError(f"barrax sweep runs resumable methods ({', '.join(resumable)}), not {cmd.method}")
    executor = sweep.Executor(
        cmd.address, cmd.cpus_per_task, cmd.gpus_per_task, cmd.max_retries, cmd.checkpoint_every, cmd.vmap_seeds
    )
    executor.validate()
    cells = sweep.grid(method, cmd.env, cmd.seeds, cmd.preset, cmd.set, cmd.out)
    record = {"envs": list(cmd.env), "seeds": list(cmd.seeds), "preset": cmd.preset, "set": list(cmd.set)}
    with _progress() as bar:
        task = bar.add_task(f"sweep {method.name}: {len(cells)} cells", total=len(cells))
        report = sweep.run(method, cells, cmd.out, executor, record, progress=lambda d, n: bar.update(task, completed=d))
    state = json.loads((cmd.out / sweep.SWEEP_FILE).read_text())["cells"]
    rows = [[name, c["state"], str(c.get("attempts", 0))] for name, c in state.items()]
    tables.show(f"sweep of {method.name}", ["cell", "state", "attempts"], rows, _out())
    console.print(f"report written to {report}")


# --- barrax experiment ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Experiment:
    """Run a named reproduction of a paper's tables and figures and write its report."""

    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """The experiment: svf-cartpole-ablation, svf-table1/2/3, svf-fig3/4, verify-table,
    crabs-fig2/3, softbarrier-table1 or softbarrier-fig3."""
    preset: str = "quick"
    """quick (minutes), standard (where the experiment has it) or paper (the paper's budget)."""
    seeds: int | None = None
    """Number of seeds (default: the preset's)."""
    out: Path | None = None
    """Report directory (default: runs/experiments/NAME-PRESET)."""
    overwrite: bool = False
    """Replace `out` if it exists."""
    only: tuple[str, ...] = ()
    """Run only these settings or cells of the experiment (e.g. SIGMOID_SUP, svf/cartpole-balance); default: all."""
    epochs: int | None = None
    """Epochs per run, for the experiments that train in epochs (crabs-fig2, crabs-fig3); default: the preset's."""
    resume: bool = False
    """crabs-fig2/3 and svf-table1: keep the finished runs in `out` (same preset and epochs), train only the missing
    ones, writing each as soon as it finishes, and report over all of them."""
    reuse: Path | None = None
    """svf-fig3, svf-fig4, svf-table2 and svf-table3: take the CQL runs (same preset) of this earlier report (e.g.
    svf-table1's) instead of training them again; svf-table3 takes its TD3+BC runs too (e.g. an earlier svf-table3's)."""
    executor: Literal["local", "ray"] = "local"
    """local: cells train in this process; ray: as Ray tasks (`barrax sweep`'s), retried and resumed, on a local Ray
    or the cluster at --address (the experiments that train runs per cell)."""
    address: str | None = None
    """With --executor ray: a Ray cluster (auto or HOST:PORT); default: a local Ray."""
    cpus_per_task: float = 1.0
    """With --executor ray: CPUs each cell reserves."""
    gpus_per_task: float = 0.0
    """With --executor ray: GPUs each cell reserves."""
    max_retries: int = 2
    """With --executor ray: how often a failed or lost cell is run again."""
    vmap_seeds: bool = False
    """With --executor ray: one task trains a cell's seeds vmapped (svf-table1)."""


def run_experiment(cmd: Experiment) -> None:
    from .experiments import EXPERIMENTS
    from .report import tables

    if cmd.name not in EXPERIMENTS:
        raise unknown("experiment", cmd.name, EXPERIMENTS)
    exp = EXPERIMENTS[cmd.name]
    if cmd.preset not in exp.PRESETS:
        raise unknown("preset", cmd.preset, exp.PRESETS)
    if cmd.epochs is not None and "epochs" not in inspect.signature(exp.run).parameters:
        raise BarraxError(f"--epochs applies to crabs-fig2 and crabs-fig3, not to {cmd.name}")
    if cmd.seeds is not None and cmd.seeds < 1:
        raise BarraxError(f"--seeds must be >= 1, got {cmd.seeds}")
    if cmd.resume and "resume" not in inspect.signature(exp.run).parameters:
        raise BarraxError(f"--resume applies to crabs-fig2, crabs-fig3 and svf-table1, not to {cmd.name}")
    if cmd.reuse is not None and "reuse" not in inspect.signature(exp.run).parameters:
        takes = sorted(n for n, e in EXPERIMENTS.items() if "reuse" in inspect.signature(e.run).parameters)
        raise BarraxError(f"--reuse applies to {', '.join(takes)}, not to {cmd.name}")
    if cmd.executor == "ray" and "executor" not in inspect.signature(exp.run).parameters:
        takes = sorted(n for n, e in EXPERIMENTS.items() if "executor" in inspect.signature(e.run).parameters)
        raise BarraxError(f"--executor ray applies to {', '.join(takes)}, not to {cmd.name}")
    if cmd.executor != "ray" and (cmd.address is not None or cmd.vmap_seeds):
        raise BarraxError("--address and --vmap-seeds go with --executor ray")
    out = cmd.out or Path("runs/experiments") / f"{cmd.name}-{cmd.preset}"
    if not cmd.resume:
        check_out(out, cmd.overwrite)
    with _progress() as bar:
        tasks: dict[str, TaskID] = {}

        def progress(label, i, n):
            if label not in tasks:
                tasks[label] = bar.add_task(label, total=n)
            bar.update(tasks[label], completed=i)

        extra: dict[str, Any] = {"epochs": cmd.epochs} if cmd.epochs is not None else {}
        extra |= {"resume": True} if cmd.resume else {}
        extra |= {"reuse": cmd.reuse} if cmd.reuse is not None else {}
        if cmd.executor == "ray":
            from .sweep import Executor

            executor = Executor(cmd.address, cmd.cpus_per_task, cmd.gpus_per_task, cmd.max_retries, vmap_seeds=cmd.vmap_seeds)
            executor.validate()
            extra["executor"] = executor
        path = exp.run(cmd.preset, out, seeds=cmd.seeds, overwrite=cmd.overwrite, progress=progress, only=cmd.only, **extra)
    tables.show(cmd.name, exp.HEADERS, exp.summary_rows(path), _out())
    console.print(f"report written to {path / 'report.md'}")


# --- barrax runs ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Runs:
    """Compare runs: a table per method of each run's system and seed, the config fields that differ between the runs,
    its headline numbers, and whether it is finished, unfinished (resumable) or cannot be read."""

    dirs: Annotated[tuple[Path, ...], tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """Run directories, or directories holding runs (searched recursively)."""
    json: bool = False
    """Print the comparison as JSON instead of tables."""


def run_runs(cmd: Runs) -> None:
    import json

    from .report import compare, tables

    if not cmd.dirs:
        raise BarraxError("barrax runs needs at least one DIR: a run directory or a directory holding runs")
    entries = [compare.describe(d) for d in compare.find(cmd.dirs)]
    if cmd.json:
        print(json.dumps(compare.records(entries), indent=2))
        return
    for title, headers, rows in compare.tables(entries):
        tables.show(title, headers, rows, _out())


# --- entry point ----------------------------------------------------------------------------------------------------

USAGE = """usage: barrax COMMAND [OPTIONS]

barrax: learn, use and verify barrier certificates for safe reinforcement learning.

commands:
  envs          list the safe systems
  methods       list the methods and checks, and where each applies (system and action kinds)
  check-env     check a system's spec, shapes, dynamics, initial set and margin (`barrax check-env ENV`)
  train         train a certificate (`barrax train --help`)
  eval          re-evaluate a run on the true dynamics
  verify        sampled checks, viability kernels and formal proofs (`barrax verify --help`)
  data          make and inspect offline datasets (`barrax data --help`)
  experiment    reproduce a paper's table or figure (`barrax experiment --help`)
  sweep         train a method over systems, field values and seeds on Ray (`barrax sweep --help`)
  runs          compare runs: the config fields that differ and headline numbers (`barrax runs DIR [DIR ...]`)

`barrax COMMAND --help` shows a command's options.
"""


def compilation_cache() -> str:
    """Turn on JAX's persistent compilation cache for the CLI: `$JAX_COMPILATION_CACHE_DIR` if set, else
    `<cache>/barrax/xla` (`<cache>`: `$XDG_CACHE_HOME`, else `~/.cache`). A second run of the same command loads its programs
    instead of compiling them again (a quick CRABS run compiles for minutes on 2 cores). Returns the directory."""
    import jax

    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(cache, "barrax", "xla")
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "envs": lambda a: run_envs(_parse(Envs, a, "barrax envs")),
        "methods": lambda a: run_methods(_parse(Methods, a, "barrax methods")),
        "check-env": lambda a: run_check_env(_parse(CheckEnv, a, "barrax check-env")),
        "train": run_train,
        "eval": lambda a: run_eval(_parse(Eval, a, "barrax eval")),
        "verify": run_verify,
        "data": run_data,
        "experiment": lambda a: run_experiment(_parse(Experiment, a, "barrax experiment")),
        "sweep": lambda a: run_sweep(_parse(Sweep, a, "barrax sweep")),
        "runs": lambda a: run_runs(_parse(Runs, a, "barrax runs")),
    }
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    try:
        if args[0] not in commands:
            raise unknown("command", args[0], commands)
        compilation_cache()
        commands[args[0]](args[1:])
    except BarraxError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # stdout closed early (`barrax ... --help | head -1`): not an error of the command
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so that the exit flush does not raise again
        return 0
    except KeyboardInterrupt:
        print("interrupted; nothing half-written was kept (with --resume, the runs that had finished are)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
