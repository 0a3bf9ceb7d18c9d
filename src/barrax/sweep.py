"""Sweeps: one method over a grid of systems, field values and seeds, each cell a normal run, run on Ray.

`barrax sweep METHOD --env E1 E2 --seeds 0 1 2 --set FIELD=V1,V2 --out DIR` trains every cell of the grid as a run
directory `DIR/runs/<env>/<field=value,...>/seed-<s>` (checkpointed, `barrax.checkpoints`), records the grid, the
executor and each cell's state in `DIR/sweep.json` and tabulates the cells' headline metrics (mean and std over
seeds) in `DIR/report.md`. Cells run as Ray tasks: on a local Ray started in-process (nothing to set up), or on an
existing cluster (`--address auto` or its address). A cell whose task fails or whose worker is lost is retried (up
to `max_retries` times), resuming from its newest checkpoint; rerunning the same sweep skips the finished cells and
resumes the others.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import socket
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._config import from_dict, to_dict
from ._errors import BarraxError
from .checkpoints import DEFAULT_EVERY, Checkpointing, config_diff
from .methods import Method
from .runs import write_atomic

__all__ = ["SWEEP_FILE", "Cell", "Executor", "grid", "execute", "failures", "parse_set", "run", "train_cell", "train_group"]

SWEEP_FILE = "sweep.json"


@dataclass(frozen=True)
class Cell:
    """One run of the sweep: its system, field values and seed, the config they make, and its run directory."""

    name: str
    """Its key in the sweep's record (`env/field=value,.../seed-s`)."""
    env: str
    seed: int
    values: tuple[tuple[str, Any], ...]
    config: Any
    out: Path

    @property
    def group(self) -> str:
        """The cell's row in the report: system and field values (the seeds are averaged)."""
        return " ".join([self.env, *(f"{k}={v}" for k, v in self.values)])


@dataclass(frozen=True)
class Executor:
    """Where the cells run: `address` None starts a local Ray in this process; `auto` or `HOST:PORT` joins a cluster.

    Attributes:
        address: the Ray cluster, or None.
        cpus_per_task: CPUs a cell reserves (a local Ray gets all of this machine's).
        gpus_per_task: GPUs a cell reserves.
        max_retries: how many times a failed or lost cell is run again (resuming from its checkpoint).
        checkpoint_every: each cell's checkpoint interval (`barrax.checkpoints.Interval.parse`).
        vmap_seeds: one task trains all seeds of a group of cells vmapped (methods with `Method.vmaps_seeds`).
    """

    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    max_retries: int = 2
    checkpoint_every: str = DEFAULT_EVERY
    vmap_seeds: bool = False

    def validate(self) -> None:
        from .checkpoints import Interval

        if not (self.cpus_per_task > 0 and math.isfinite(self.cpus_per_task)):
            raise BarraxError(f"--cpus-per-task {self.cpus_per_task}: expected a number > 0")
        if not (self.gpus_per_task >= 0 and math.isfinite(self.gpus_per_task)):
            raise BarraxError(f"--gpus-per-task {self.gpus_per_task}: expected a number >= 0")
        if self.max_retries < 0:
            raise BarraxError(f"--max-retries {self.max_retries}: expected an integer >= 0")
        Interval.parse(self.checkpoint_every)


def parse_set(text: str) -> tuple[str, list[Any]]:
    """`FIELD=V1,V2,...` as (the field's dotted path, its values); a value is read as JSON where it parses (numbers,
    true/false, null, lists), else as a string. Dashes in the field (the CLI's spelling) are underscores.

    Raises:
        BarraxError: no `=`, an empty field or no value."""
    name, sep, values = text.partition("=")
    name = name.strip().lstrip("-").replace("-", "_")
    if not sep or not name or not values.strip():
        raise BarraxError(f"--set {text!r}: expected FIELD=V1,V2,... (e.g. dqn.total_steps=6000,12000)")

    def value(v: str) -> Any:
        try:
            return json.loads(v)
        except ValueError:
            return v

    return name, [value(v.strip()) for v in values.split(",")]


def _with(config: Any, values: Sequence[tuple[str, Any]]) -> Any:
    """`config` with each dotted field set, type-checked as a run record is, then validated.

    Raises:
        BarraxError: no such field (naming the allowed ones), a mistyped value or one out of range."""
    data = to_dict(config)
    for path, v in values:
        node = data
        *parents, leaf = path.split(".")
        for k in parents:
            if not isinstance(node.get(k), dict):
                raise BarraxError(f"--set {path}: {k!r} is not a nested config of {type(config).__name__}")
            node = node[k]
        if leaf not in node:
            raise BarraxError(f"--set {path}: no such field; allowed here: {', '.join(sorted(node))}")
        node[leaf] = v
    new = from_dict(type(config), data, "--set")
    new.validate()
    return new


def grid(method: Method, envs: Sequence[str], seeds: Sequence[int], preset: str | None, sets: Sequence[str], out: Path):
    """Every cell of the sweep (systems x field values x seeds), each config made and validated before any work.

    Raises:
        BarraxError: an unknown system, preset or field, a value of the wrong type or out of range, duplicates."""
    if not seeds:
        raise BarraxError("--seeds: give at least one seed")
    if len(set(seeds)) != len(seeds) or len(set(envs)) != len(envs):
        raise BarraxError(f"--seeds {list(seeds)} / --env {list(envs)}: each value once")
    parsed = [parse_set(s) for s in sets]
    names = [n for n, _ in parsed]
    if len(set(names)) != len(names):
        raise BarraxError(f"--set: each field once, got {names}")
    cells = []
    for env in envs or [None]:
        base = method.config(preset, env)
        env_id = getattr(base, "env", env) or "default"
        for combo in itertools.product(*(vs for _, vs in parsed)):
            values = tuple(zip(names, combo, strict=True))
            cfg = _with(base, values)
            folder = ",".join(f"{k}={v}" for k, v in values) or "default"
            for seed in seeds:
                name = f"{env_id}/{folder}/seed-{seed}"
                cells.append(Cell(name, str(env_id), int(seed), values, cfg, out / "runs" / name))
    return cells


@dataclass
class _State:
    """The sweep's record (`sweep.json`): the grid, the executor and each cell's state."""

    path: Path
    record: dict
    cells: dict[str, dict] = field(default_factory=dict)

    def write(self) -> None:
        write_atomic(self.path, json.dumps(self.record | {"cells": self.cells}, indent=2, sort_keys=True) + "\n")

    def set(self, name: str, **changes: Any) -> None:
        self.cells[name] |= changes
        self.write()


def _open_state(path: Path, grid_record: dict, cells: list[Cell], alone: bool) -> _State:
    """The record at `path`, new or the earlier invocation's (its cells' attempts and errors kept). With `alone` (a
    sweep's own directory), a different grid there is refused, and so is a directory that holds anything else; an
    experiment's record takes the new grid (another selection of its cells)."""
    out = path.parent
    state = _State(path, {"grid": grid_record})
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as e:
            raise BarraxError(f"{path} is corrupt ({e}); choose another --out") from None
        state.record["invocations"] = list(old.get("invocations", []))
        diff = config_diff(old.get("grid"), json.loads(json.dumps(grid_record)))
        if diff and alone:
            raise BarraxError(f"{out} holds another sweep; differing (saved -> now): {'; '.join(diff)}. Choose another --out")
        state.cells = {c.name: old.get("cells", {}).get(c.name, {}) for c in cells} if alone else dict(old.get("cells", {}))
    elif alone and out.exists() and any(out.iterdir()):
        raise BarraxError(f"{out} exists and is not a sweep (no {SWEEP_FILE}); choose another --out")
    for c in cells:
        state.cells.setdefault(c.name, {})
        state.cells[c.name] |= {"env": c.env, "seed": c.seed, "values": dict(c.values), "run": str(c.out.relative_to(out))}
        state.cells[c.name].setdefault("attempts", 0)
        state.cells[c.name]["state"] = "finished" if (c.out / "config.json").is_file() else "pending"
    return state


def train_cell(method_name: str, config: Any, seed: int, out: str, every: str, options: dict) -> dict:
    """One cell, in a Ray worker: `train_run` with checkpoints, resuming the cell's newest one; returns its timings."""
    from .cli import compilation_cache
    from .methods import get

    compilation_cache()
    method, out_path = get(method_name), Path(out)
    if (out_path / "config.json").is_file():
        return {"skipped": True}
    start = time.time()
    checkpointing = Checkpointing.of(out_path, every, resume=True)
    method.train_run(config, seed, out_path, False, lambda *a, **k: None, checkpointing=checkpointing, **options)
    return {"wall_time": time.time() - start}


def _reachable(address: str | None, timeout: float = 5.0) -> None:
    """Fail fast on a `HOST:PORT` that accepts no connection (Ray itself retries for minutes).

    Raises:
        BarraxError: a malformed address or nothing listening there within `timeout` seconds."""
    if address is None or address == "auto" or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise BarraxError(f"--address {address!r}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise BarraxError(f"--address {address}: cannot reach the Ray cluster ({e})") from None


def _connect(executor: Executor) -> dict:
    """Start or join Ray; returns the executor's record (Ray version, address, cluster resources).

    Raises:
        BarraxError: Ray is not installed (the `barrax[ray]` extra), or the cluster cannot be reached."""
    try:
        import ray
    except ImportError:
        raise BarraxError('barrax sweep needs Ray: pip install "barrax[ray]"') from None
    if not ray.is_initialized():
        _reachable(executor.address)
        kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
        if executor.address is None:
            kwargs |= {"num_cpus": os.cpu_count(), "include_dashboard": False, "object_store_memory": 200 * 2**20}
        try:
            with warnings.catch_warnings():  # Ray's processes are fork-exec'ed: nothing of JAX runs in the child
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
                ray.init(address=executor.address, **kwargs)
        except (ConnectionError, ValueError, RuntimeError) as e:
            where = executor.address or "a local Ray"
            raise BarraxError(f"--address {where}: cannot reach the Ray cluster ({str(e).splitlines()[0]})") from None
    return {
        "engine": "ray",
        "ray_version": ray.__version__,
        "address": executor.address or "local",
        "resources": {k: v for k, v in ray.cluster_resources().items() if not k.startswith("node:")},
        "cpus_per_task": executor.cpus_per_task,
        "gpus_per_task": executor.gpus_per_task,
        "max_retries": executor.max_retries,
    }


def train_group(
    method_name: str, config: Any, seeds: list[int], outs: list[str], training: str, every: str, options: dict
) -> dict:
    """Several seeds of one cell group, in a Ray worker, vmapped in one program (`Method.train_runs`), the group's
    training state checkpointed in `training` and resumed from there; returns its timings."""
    from .checkpoints import Interval
    from .cli import compilation_cache
    from .methods import get

    compilation_cache()
    start = time.time()
    checkpointing = Checkpointing(Path(training), Interval.parse(every), resume=True)
    get(method_name).module.train_runs(config, seeds, [Path(o) for o in outs], checkpointing=checkpointing, **options)
    return {"wall_time": time.time() - start}


def _jobs(method: Method, cells: list[Cell], executor: Executor, options: dict) -> list[tuple[list[Cell], Callable]]:
    """The Ray tasks to run: one per cell, or with `vmap_seeds` one per group of cells that differ only in the seed."""
    import ray

    resources = {"num_cpus": executor.cpus_per_task, "num_gpus": executor.gpus_per_task}
    if not executor.vmap_seeds:
        one = ray.remote(train_cell).options(**resources, max_retries=0, retry_exceptions=False)
        every = executor.checkpoint_every
        return [([c], lambda c=c: one.remote(method.name, c.config, c.seed, str(c.out), every, options)) for c in cells]
    many = ray.remote(train_group).options(**resources, max_retries=0, retry_exceptions=False)
    groups: dict[str, list[Cell]] = {}
    for c in cells:
        groups.setdefault(c.group, []).append(c)
    jobs = []
    for key, group in groups.items():
        seeds, outs = [c.seed for c in group], [str(c.out) for c in group]
        slug = re.sub(r"[^A-Za-z0-9_.=,-]+", "-", key)
        training = str(group[0].out.parent / f"training-{slug}-seeds-{'-'.join(map(str, seeds))}")
        call = lambda g=group, s=seeds, o=outs, t=training: many.remote(  # noqa: E731
            method.name, g[0].config, s, o, t, executor.checkpoint_every, options
        )
        jobs.append((group, call))
    return jobs


def _execute(method: Method, cells: list[Cell], state: _State, executor: Executor, options: dict, progress) -> None:
    """Run the unfinished cells as Ray tasks, each retried up to `max_retries` times; the state follows every event."""
    import ray
    from ray.exceptions import RayError

    jobs = [
        (g, call)
        for g, call in _jobs(method, cells, executor, options)
        if any(state.cells[c.name]["state"] != "finished" for c in g)
    ]
    running: dict[Any, int] = {}
    attempts = [0] * len(jobs)

    def submit(j: int) -> None:
        attempts[j] += 1
        running[jobs[j][1]()] = j
        for c in jobs[j][0]:
            state.set(c.name, state="running", attempts=state.cells[c.name]["attempts"] + 1)

    for j in range(len(jobs)):
        submit(j)
    done = sum(state.cells[c.name]["state"] == "finished" for c in cells)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        j = running.pop(ready[0])
        try:
            result = ray.get(ready[0])
        except RayError as e:
            message = str(e).strip().splitlines()[-1][:500] if str(e).strip() else type(e).__name__
            failed = attempts[j] > executor.max_retries
            for c in jobs[j][0]:
                errors = [*state.cells[c.name].get("errors", []), f"attempt {state.cells[c.name]['attempts']}: {message}"]
                state.set(c.name, errors=errors, **({"state": "failed"} if failed else {}))
            if not failed:
                submit(j)
            continue
        for c in jobs[j][0]:
            state.set(c.name, state="finished", **result)
        done += len(jobs[j][0])
        if progress is not None:
            progress(done, len(cells))


def execute(
    method: Method,
    cells: list[Cell],
    path: Path,
    executor: Executor,
    grid_record: dict,
    options: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
    alone: bool = False,
) -> dict[str, dict]:
    """Train every unfinished cell on Ray (retried, resumed), recording the grid, the executor and each cell's state
    in the JSON file `path` (an experiment's cells, or a sweep's `sweep.json` with `alone`); returns the cells' states.

    Raises:
        BarraxError: another grid recorded at `path`, `--vmap-seeds` for a method that trains one seed per run, or Ray
            unreachable. Cells that fail every attempt are `failed` in the states, not an error here."""
    executor.validate()
    if executor.vmap_seeds and not method.vmaps_seeds:
        raise BarraxError(f"--vmap-seeds: {method.name} trains one seed per run; it applies to methods that vmap seeds")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = _open_state(path, grid_record | {"method": method.name}, cells, alone)
    unfinished = [c for c in cells if state.cells[c.name]["state"] != "finished"]
    invocations = state.record.setdefault("invocations", [])
    invocations.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "cells_to_train": len(unfinished)})
    if unfinished:
        state.record["executor"] = _connect(executor)
        state.write()
        _execute(method, cells, state, executor, options or {}, progress)
    state.record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    state.write()
    return {c.name: state.cells[c.name] for c in cells}


def failures(states: dict[str, dict], path: Path) -> None:
    """Raise a BarraxError naming the cells that failed every attempt (see `path` for their errors), if any."""
    failed = [n for n, c in states.items() if c["state"] != "finished"]
    if failed:
        raise BarraxError(f"{len(failed)} cell(s) failed every attempt: {', '.join(failed)} (see {path})")


def run(
    method: Method,
    cells: list[Cell],
    out: Path,
    executor: Executor,
    grid_record: dict,
    options: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Run the sweep: every unfinished cell on Ray (`execute`), then `report.md`; returns the report's path.

    Raises:
        BarraxError: another sweep in `out`, Ray unreachable, or cells that failed every attempt (named; the others
            are finished and kept, and rerunning the command retries only those)."""
    from .sweep_report import write_report

    states = execute(method, cells, out / SWEEP_FILE, executor, grid_record, options, progress, alone=True)
    report = write_report(method, cells, states, out)
    failures(states, out / SWEEP_FILE)
    return report
