"""`barrax runs DIR ...`: the comparison table of runs (`barrax.report.compare`)."""

import json

import jax.numpy as jnp
import pytest

from barrax._config import to_dict
from barrax.checkpoints import Checkpointing, Checkpoints, start_training
from barrax.report import compare


def _unfinished(out, config, seed: int, chunks: int) -> None:
    """What a run killed after its checkpoint of `chunks` chunks leaves in `out`: `training/run.json` and the checkpoint."""
    spec = Checkpointing.of(out)
    start_training(spec, {"method": "svf", "seed": seed, "config": to_dict(config)})
    with Checkpoints(spec) as ck:
        ck.save(chunks, {"w": jnp.zeros(3)}, [{"loss": 1.0}] * chunks)


@pytest.fixture
def runs(cli, tiny_svf_run, tmp_path):
    """Two finished tiny svf runs differing in `coverage_samples` only (the session's tiny run, and one trained by the
    CLI under `tmp_path/sweep`), an unfinished one (seed 3) and a corrupt one there too: (the two, the sweep folder)."""
    first, config, _, _ = tiny_svf_run
    sweep = tmp_path / "sweep"
    second = sweep / "cells" / "coverage-400"
    args = ["train", "svf", "--out", str(second), "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000"]
    cli(*args, "--dqn.chunk-steps", "3000", "--eval-episodes", "4", "--coverage-samples", "400")
    _unfinished(sweep / "cells" / "seed3", config, seed=3, chunks=2)
    (sweep / "broken").mkdir()
    (sweep / "broken" / "config.json").write_text("{not json")
    (sweep / ".broken.partial.1.x").mkdir()  # a writer's partial folder: never a run
    (sweep / ".broken.partial.1.x" / "config.json").write_text("{}")
    return first, second, sweep


@pytest.mark.xdist_group("tiny_svf_run")
def test_runs_shows_the_differing_field_the_headline_numbers_an_unfinished_and_a_corrupt_run(cli, runs):
    first, second, sweep = runs
    proc = cli("runs", str(first), str(sweep))
    table, unreadable = proc.stdout.split("that cannot be read")
    header = next(line for line in table.splitlines() if "coverage_samples" in line)
    assert "seed" in header and "filtered length" in header and "passthrough" in header
    for equal in ("eval_episodes", "total_steps", "dqn.", "threshold_fraction", "starts"):
        assert equal not in table  # the fields all runs share are left out
    assert "svf: 3 runs" in table and "unfinished (checkpoint after 2 chunks)" in table
    assert "broken" in unreadable and "corrupt" in unreadable and "partial" not in proc.stdout

    records = {r["run"]: r for r in json.loads(cli("runs", str(first), str(sweep), "--json").stdout)}
    assert set(records) == {str(first), str(second), str(sweep / "cells" / "seed3"), str(sweep / "broken")}
    assert [records[str(p)]["differs"] for p in (first, second)] == [{"coverage_samples": 500}, {"coverage_samples": 400}]
    evaluation = json.loads((second / "eval.json").read_text())["filtered_random"]
    assert records[str(second)]["headline"] == {
        "violations": evaluation["violations"],
        "filtered length": evaluation["length_mean"],
        "passthrough": evaluation["passthrough"],
        "coverage": json.loads((second / "eval.json").read_text())["coverage"],
    }
    unfinished = records[str(sweep / "cells" / "seed3")]
    assert (unfinished["status"], unfinished["chunks"], unfinished["seed"], unfinished["headline"]) == ("unfinished", 2, 3, {})
    assert (
        records[str(sweep / "broken")]["status"] == "corrupt"
        and "config.json is corrupt" in records[str(sweep / "broken")]["problem"]
    )


def test_differing_fields_are_dotted_paths_and_a_field_absent_from_one_config_differs():
    a = {"env": "e", "lr": 0.1, "net": {"hidden": [64, 64], "act": "elu"}}
    b = {"env": "e", "lr": 0.1, "net": {"hidden": [32], "act": "elu"}, "extra": 1}
    assert compare.differing([a, b]) == ["extra", "net.hidden"]
    assert compare.differing([a, a]) == []


@pytest.mark.parametrize("make", ["missing", "file", "empty"])
def test_a_path_that_is_neither_a_run_nor_holds_runs_is_one_error_line(cli, tmp_path, make):
    path = tmp_path / "x"
    if make == "file":
        path.write_text("")
    elif make == "empty":
        (path / "figures").mkdir(parents=True)
    proc = cli("runs", str(path), check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], proc.stderr
