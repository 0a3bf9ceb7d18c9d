"""barrax sweep: the grid and its errors; a 2 x 2 sweep on a local Ray whose workers are killed mid-cell still
finishes (each cell retried and resumed from its checkpoint), rerunning it trains nothing, and the runs load."""

import json
from pathlib import Path

import pytest
from resume.crash import barrax as barrax_process

import barrax
from barrax import BarraxError
from barrax.methods import get
from barrax.sweep import grid, parse_set

TINY = ["--set", "dqn.learning_starts=1000", "--set", "dqn.chunk_steps=2000", "--set", "eval_episodes=4"]
TINY += ["--set", "coverage_samples=500"]
GRID = ["sweep", "svf", "--env", "cartpole-balance", "--seeds", "0", "1", "--set", "dqn.total_steps=4000,6000", *TINY]


def test_set_values_are_read_as_json_where_they_parse_and_fields_are_dotted():
    assert parse_set("dqn.total-steps=4000,6000") == ("dqn.total_steps", [4000, 6000])
    assert parse_set("threshold=0.5,x") == ("threshold", [0.5, "x"])
    for bad in ("threshold", "=1", "threshold="):
        with pytest.raises(BarraxError, match="expected FIELD=V1,V2"):
            parse_set(bad)


def test_the_grid_is_systems_by_values_by_seeds_and_bad_fields_are_named(tmp_path):
    sets = ["dqn.total_steps=4000,6000", "dqn.learning_starts=1000"]
    cells = grid(get("svf"), ["cartpole-balance"], [0, 1], None, sets, tmp_path)
    assert [c.name for c in cells] == [
        f"cartpole-balance/dqn.total_steps={n},dqn.learning_starts=1000/seed-{s}" for n in (4000, 6000) for s in (0, 1)
    ]
    assert [c.config.dqn.total_steps for c in cells] == [4000, 4000, 6000, 6000]
    with pytest.raises(BarraxError, match="no such field; allowed here: .*total_steps"):
        grid(get("svf"), [], [0], None, ["dqn.total_stepz=1"], tmp_path)
    with pytest.raises(BarraxError, match="dqn.total_steps must be an integer"):
        grid(get("svf"), [], [0], None, ["dqn.total_steps=many"], tmp_path)
    with pytest.raises(BarraxError, match="each value once"):
        grid(get("svf"), [], [0, 0], None, [], tmp_path)


@pytest.mark.xdist_group("sweep")
def test_a_sweep_with_killed_workers_finishes_resumed_and_a_rerun_trains_nothing(tmp_path):
    out = tmp_path / "sweep"
    cmd = [*GRID, "--out", str(out), "--checkpoint-every", "1"]
    # every cell's first attempt is killed (SIGKILL) right after its chunk-1 checkpoint: the worker is lost
    proc = barrax_process(*cmd, fault="kill-after-save:1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((out / "sweep.json").read_text())
    cells = record["cells"]
    assert len(cells) == 4 and all(c["state"] == "finished" and c["attempts"] == 2 for c in cells.values())
    assert all("attempt 1:" in c["errors"][0] for c in cells.values())
    assert record["executor"]["engine"] == "ray" and record["executor"]["resources"]["CPU"] >= 1
    for name, c in cells.items():
        run = barrax.load(out / c["run"])
        assert run.config.dqn.total_steps == c["values"]["dqn.total_steps"] and run.seed == c["seed"], name
    report = (out / "report.md").read_text()
    assert "dqn.total_steps=4000" in report and "filtered length" in report and "(n=2)" in report

    # the retried cell resumed from its checkpoint: it is the uninterrupted run of its config
    one = next(n for n, c in cells.items() if c["seed"] == 1 and c["values"]["dqn.total_steps"] == 6000)
    whole = barrax_process(
        "train", "svf", "--seed", "1", "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000",
        "--dqn.chunk-steps", "2000", "--eval-episodes", "4", "--coverage-samples", "500", "--out", str(tmp_path / "whole"),
    )  # fmt: skip
    assert whole.returncode == 0, whole.stderr[-2000:]
    eval_of = lambda p: json.loads((Path(p) / "eval.json").read_text())  # noqa: E731
    assert eval_of(out / cells[one]["run"]) == eval_of(tmp_path / "whole")

    again = barrax_process(*cmd)
    assert again.returncode == 0, again.stderr[-2000:]
    record = json.loads((out / "sweep.json").read_text())
    assert record["invocations"][-1]["cells_to_train"] == 0 and len(record["invocations"]) == 2
    assert all(c["attempts"] == 2 for c in record["cells"].values())


def test_an_unreachable_address_and_another_grid_in_out_are_one_clear_error(cli, tmp_path):
    proc = cli(*GRID, "--out", str(tmp_path / "s"), "--address", "127.0.0.1:1", check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("error: --address 127.0.0.1:1: cannot reach the Ray cluster")
    (tmp_path / "s").mkdir(exist_ok=True)
    (tmp_path / "s" / "sweep.json").write_text(json.dumps({"grid": {"method": "svf", "seeds": [5]}, "cells": {}}))
    proc = cli(*GRID, "--out", str(tmp_path / "s"), check=False)
    assert proc.returncode == 2 and "holds another sweep; differing" in proc.stderr and "seeds" in proc.stderr


@pytest.mark.xdist_group("sweep")
def test_vmapped_seeds_train_a_cell_group_in_one_task_and_each_seed_is_a_run(tmp_path):
    out = tmp_path / "sweep"
    grid_ = ["sweep", "svf", "--seeds", "0", "1", "--set", "dqn.total_steps=4000", *TINY, "--vmap-seeds"]
    proc = barrax_process(*grid_, "--out", str(out), "--checkpoint-every", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    cells = json.loads((out / "sweep.json").read_text())["cells"]
    assert sorted(c["seed"] for c in cells.values()) == [0, 1] and all(c["state"] == "finished" for c in cells.values())
    runs = [barrax.load(out / c["run"]) for c in cells.values()]
    assert [r.seed for r in runs] == [0, 1]
    group = (out / next(iter(cells.values()))["run"]).parent
    assert len(list(group.glob("training-*-seeds-0-1/run.json"))) == 1  # the group's training state, one for both seeds
    q0, q1 = (r.q for r in runs)
    assert not all(bool((a == b).all()) for a, b in zip(jax_leaves(q0), jax_leaves(q1), strict=True))  # two seeds


def test_vmap_seeds_is_refused_for_a_method_that_trains_one_seed_per_run(cli, tmp_path):
    proc = cli("sweep", "crabs", "--vmap-seeds", "--out", str(tmp_path / "s"), check=False)
    assert proc.returncode == 2 and "error: --vmap-seeds: crabs trains one seed per run" in proc.stderr, proc.stderr
    proc = cli("sweep", "crabs-pretrain", "--out", str(tmp_path / "s"), check=False)
    assert proc.returncode == 2 and "error: barrax sweep runs resumable methods" in proc.stderr


def jax_leaves(tree):
    import equinox as eqx
    import jax

    return jax.tree.leaves(eqx.filter(tree, eqx.is_array))
