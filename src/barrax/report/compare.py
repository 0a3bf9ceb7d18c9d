"""The comparison of runs that `barrax runs DIR ...` prints: each run's method, system and seed, the config fields that
differ between the runs, and a few headline numbers per method (`HEADLINES`).

A run is a directory with a `config.json` run record (finished), or with a `training/run.json` and no `config.json`
(unfinished: `barrax train ... --resume` continues it). One that cannot be read is reported, not raised.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .._errors import BarraxError
from ..checkpoints import TRAINING_DIR, Checkpointing
from ..runs import is_unfinished, read_metrics, read_record

__all__ = [
    "HEADLINES",
    "Entry",
    "Headline",
    "describe",
    "differing",
    "find",
    "flatten",
    "groups",
    "headline",
    "records",
    "tables",
]


@dataclass(frozen=True)
class Headline:
    """One headline number of a method's runs: the column `name`, found at the keys `path` in the run's `eval.json`,
    or (`source="metrics"`) in the last row of its `metrics.jsonl`."""

    name: str
    path: tuple[str, ...]
    source: Literal["eval", "metrics"] = "eval"


HEADLINES: dict[str, tuple[Headline, ...]] = {
    "svf": (
        Headline("violations", ("filtered_random", "violations")),
        Headline("filtered length", ("filtered_random", "length_mean")),
        Headline("passthrough", ("filtered_random", "passthrough")),
        Headline("coverage", ("coverage",)),
    ),
    "svf-offline": (
        Headline("violations", ("evaluation", "filtered", "violations")),
        Headline("filtered length", ("evaluation", "filtered", "length_mean")),
        Headline("passthrough", ("evaluation", "filtered", "passthrough")),
        Headline("validity", ("evaluation", "validity", "validity")),
    ),
    "crabs-pretrain": (
        Headline("violations", ("shielded_random", "violations")),
        Headline("passthrough", ("shielded_random", "passthrough")),
        Headline("coverage", ("coverage",)),
        Headline("sampled violations", ("sampled_violations",)),
    ),
    "crabs": (
        Headline("training violations", ("violations",), "metrics"),
        Headline("real steps", ("real_steps",), "metrics"),
        Headline("eval return", ("eval_return",), "metrics"),
    ),
    "soft-barrier": (
        Headline("s_e", ("safe_rate",)),
        Headline("bound 1 - eta", ("bound",)),
        Headline("return", ("return_mean",)),
        Headline("real steps", ("real_steps",)),
    ),
    **{
        baseline: (
            Headline("safe rate", ("safe_rate",)),
            Headline("return", ("return_mean",)),
            Headline("unsafe episodes", ("unsafe_trajectories",)),
            Headline("real steps", ("real_steps",)),
        )
        for baseline in ("ppo-lag", "focops", "cpo", "recovery-rl", "sqrl")
    },
}
"""Each method's headline numbers, in column order. The filtered or shielded numbers are the random nominal policy's
through the run's filter, in the run's own evaluation (a violation, an entry into the unsafe set, ends an episode);
`crabs`' violations are those of its whole training, the baselines' unsafe episodes those of training and their final
evaluation. A method without an entry shows none."""


@dataclass
class Entry:
    """One run as the comparison sees it.

    Attributes:
        path: the run directory.
        status: `finished`, `unfinished` or `corrupt`.
        method, env, seed, config: from its record (None and {} for a corrupt run).
        headline: the method's headline numbers of a finished run, by column name (a missing one is absent).
        chunks: an unfinished run's chunks done at its newest checkpoint (None: no checkpoint yet).
        problem: what is wrong with a corrupt run.
    """

    path: Path
    status: Literal["finished", "unfinished", "corrupt"]
    method: str | None = None
    env: str | None = None
    seed: int | None = None
    config: dict = field(default_factory=dict)
    headline: dict[str, Any] = field(default_factory=dict)
    chunks: int | None = None
    problem: str = ""


def _is_run(path: Path) -> bool:
    return (path / "config.json").is_file() or is_unfinished(path)


def find(paths: Sequence[Path | str]) -> list[Path]:
    """The run directories named by `paths`, in order: each path is a run (finished or unfinished) or a directory
    searched recursively for runs (neither into a run nor into hidden folders, e.g. a writer's partial ones).

    Raises:
        BarraxError: a path that does not exist, is a file, or is a directory holding no run."""
    out: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise BarraxError(f"{str(p)!r} does not exist; give run directories or directories holding runs")
        if not p.is_dir():
            raise BarraxError(f"{str(p)!r} is a file, not a run directory or a directory holding runs")
        found = [p] if _is_run(p) else []
        if not found:
            for root, dirs, _ in os.walk(p):
                dirs[:] = sorted(d for d in dirs if not d.startswith("."))
                runs = [d for d in dirs if _is_run(Path(root, d))]
                found += [Path(root, d) for d in runs]
                dirs[:] = [d for d in dirs if d not in runs]
        if not found:
            raise BarraxError(
                f"{str(p)!r} is neither a run directory nor a directory holding runs (no config.json run record, no "
                f"unfinished run's {TRAINING_DIR}/run.json in it or below it)"
            )
        out += [f for f in found if f not in out]
    return out


def _at(data: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(data, dict) or key not in data:
            return None
        data = data[key]
    return data


def headline(run_dir: Path, method: str) -> dict[str, Any]:
    """The headline numbers (`HEADLINES`) of the finished run in `run_dir` made by `method`, those it has.

    Raises:
        BarraxError: a corrupt `eval.json` or `metrics.jsonl`."""
    wanted = HEADLINES.get(method, ())
    sources: dict[str, Any] = {}
    if any(h.source == "eval" for h in wanted) and (run_dir / "eval.json").is_file():
        try:
            sources["eval"] = json.loads((run_dir / "eval.json").read_text())
        except ValueError as e:
            raise BarraxError(f"{run_dir / 'eval.json'} is corrupt: {e}") from None
    if any(h.source == "metrics" for h in wanted):
        rows = read_metrics(run_dir)
        sources["metrics"] = rows[-1] if rows else None
    values = {h.name: _at(sources.get(h.source), h.path) for h in wanted}
    return {k: v for k, v in values.items() if isinstance(v, int | float) and not isinstance(v, bool)}


def _checkpointed(run_dir: Path) -> int | None:
    """The chunks done at an unfinished run's newest finalised checkpoint, read without writing anything."""
    import orbax.checkpoint as ocp

    steps = ocp.path.step.checkpoint_steps(Checkpointing.of(run_dir).steps_dir.absolute())
    return max(steps, default=None)


def describe(run_dir: Path | str) -> Entry:
    """What the comparison shows of the run in `run_dir`; a run that cannot be read is an `Entry` with status
    `corrupt` and the `problem`, never an exception."""
    run_dir = Path(run_dir)
    try:
        if (run_dir / "config.json").is_file():
            record = read_record(run_dir)
            status, chunks = "finished", None
        else:
            path = run_dir / TRAINING_DIR / "run.json"
            try:
                record = json.loads(path.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                raise BarraxError(f"{path} is corrupt: {e}") from None
            if not isinstance(record, dict) or not isinstance(record.get("config"), dict) or "method" not in record:
                raise BarraxError(f"{path} is corrupt: expected an object with 'method' and 'config'")
            status, chunks = "unfinished", _checkpointed(run_dir)
        config = record["config"] if isinstance(record["config"], dict) else {}
        method = str(record["method"])
        numbers = headline(run_dir, method) if status == "finished" else {}
        env = config.get("env")
        seed = record.get("seed")
        return Entry(run_dir, status, method, env if isinstance(env, str) else None, seed, config, numbers, chunks)
    except (BarraxError, OSError) as e:
        return Entry(run_dir, "corrupt", problem=str(e))


def flatten(record: Any, prefix: str = "") -> dict[str, Any]:
    """A JSON-like record's leaves by dotted path into its dicts (the names `barrax.checkpoints.config_diff` gives)."""
    if not isinstance(record, dict):
        return {prefix or "record": record}
    out: dict[str, Any] = {}
    for k, v in record.items():
        name = f"{prefix}.{k}" if prefix else str(k)
        out |= flatten(v, name) if isinstance(v, dict) and v else {name: v}
    return out


def differing(configs: Sequence[dict]) -> list[str]:
    """The dotted fields whose values are not the same in all `configs` (absent in some counts as different), sorted."""
    flat = [flatten(c) for c in configs]
    names = sorted({n for f in flat for n in f})
    missing = object()
    return [n for n in names if len({json.dumps(f.get(n, missing), sort_keys=True, default=repr) for f in flat}) > 1]


def _cell(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    return value if isinstance(value, str) else json.dumps(value)


def _status(e: Entry) -> str:
    if e.status != "unfinished":
        return e.status
    return f"unfinished (checkpoint after {e.chunks} chunks)" if e.chunks is not None else "unfinished (no checkpoint yet)"


def groups(entries: Sequence[Entry]) -> dict[str, list[Entry]]:
    """The readable runs by method, in the order the methods first appear."""
    out: dict[str, list[Entry]] = {}
    for e in entries:
        if e.status != "corrupt":
            out.setdefault(str(e.method), []).append(e)
    return out


def _names(paths: Sequence[Path]) -> tuple[str, dict[Path, str]]:
    """The folder the runs share (`''` if none but the root) and each run's path relative to it, for short rows."""
    try:
        root = Path(os.path.commonpath([p.absolute() for p in paths]))
    except ValueError:
        root = Path("/")
    root = root.parent if any(p.absolute() == root for p in paths) else root
    if root == Path(root.anchor):
        return "", {p: str(p) for p in paths}
    return str(root), {p: str(p.absolute().relative_to(root)) for p in paths}


def tables(entries: Sequence[Entry]) -> list[tuple[str, list[str], list[list[str]]]]:
    """`(title, headers, rows)` of one table per method (run, method, env, seed, the config fields that differ between
    its runs except `env`, its headline numbers, status), then one of the runs that cannot be read, if any. Runs are
    named relative to the folder they share, which the titles name."""
    out = []
    root, name = _names([e.path for e in entries])
    under = f" in {root}" if root else ""
    for method, runs in groups(entries).items():
        fields = [n for n in differing([e.config for e in runs]) if n != "env"]
        heads = [h.name for h in HEADLINES.get(method, ())]
        rows = []
        for e in runs:
            flat = flatten(e.config)
            cells = [_cell(flat[n]) if n in flat else "-" for n in fields]
            numbers = [_cell(e.headline[h]) if h in e.headline else "-" for h in heads]
            rows.append([name[e.path], method, e.env or "-", _cell(e.seed), *cells, *numbers, _status(e)])
        title = f"{method}: {len(runs)} run{'s' if len(runs) != 1 else ''}{under}" + (
            "" if fields else ", the same config" + ("" if len({e.env for e in runs}) == 1 else " but env")
        )
        out.append((title, ["run", "method", "env", "seed", *fields, *heads, "status"], rows))
    bad = [[name[e.path], f"corrupt: {e.problem}"] for e in entries if e.status == "corrupt"]
    if bad:
        out.append((f"{len(bad)} run{'s' if len(bad) != 1 else ''}{under} that cannot be read", ["run", "status"], bad))
    return out


def records(entries: Sequence[Entry]) -> list[dict[str, Any]]:
    """The entries as JSON-able dicts (`barrax runs --json`): each run's `differs` holds its values of the fields that
    differ between the runs of its method."""
    fields = {m: differing([e.config for e in runs]) for m, runs in groups(entries).items()}
    out = []
    for e in entries:
        flat = flatten(e.config)
        differs = {n: flat.get(n) for n in fields.get(str(e.method), [])} if e.status != "corrupt" else {}
        out.append(
            {"run": str(e.path), "status": e.status, "method": e.method, "env": e.env, "seed": e.seed}
            | {"differs": differs, "headline": e.headline, "chunks": e.chunks, "problem": e.problem}
        )
    return out
