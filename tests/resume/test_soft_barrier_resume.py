"""soft-barrier: a run killed with SIGKILL at an iteration boundary and mid-iteration, then resumed, is the
uninterrupted run, with the same real steps and violations counted; a resumed loop reuses the compiled iteration."""

import json
import logging
import re
import shutil

import jax
import pytest

from barrax.checkpoints import Checkpointing, Interval
from barrax.soft_barrier import train as sbt
from barrax.soft_barrier import trained

from .crash import assert_same_run, killed_and_resumed

# the shared tiny budget (`sde2d_tiny`) at 3 iterations, as `barrax train` flags and as the config they make
TINY = ["train", "soft-barrier", "--env", "sde2d", "--iterations", "3", "--real-episodes", "4", "--policy-steps", "2"]
TINY += ["--policy-rollouts", "8", "--final-episodes", "4", "--final-model-steps", "50", "--bound-trajectories", "20"]
TINY += ["--eval-episodes", "20", "--model.steps", "20", "--barrier.steps", "10", "--barrier.rollouts", "4"]
TINY += ["--bound-barrier.steps", "20", "--bound-barrier.rollouts", "4"]
COUNTS = ("real_steps", "unsafe_trajectories", "real_episodes")

pytestmark = pytest.mark.xdist_group("resume_soft_barrier")


@pytest.fixture(scope="module")
def whole(sde2d_tiny, tmp_path_factory):
    """The uninterrupted run, trained in this process (its programs then come from the compilation cache in the
    crash test's processes), checkpointed every iteration."""
    cfg = sbt.preset("quick", "sde2d", **{**sde2d_tiny, "iterations": 3})
    out = tmp_path_factory.mktemp("sb") / "whole"
    trained.train_run(cfg, 0, out, checkpointing=Checkpointing.of(out, every="1"))
    return cfg, out


@pytest.fixture(scope="module")
def resumed(whole):
    """The same run trained by `barrax train`, killed after iteration 1's checkpoint, then while iteration 2
    computed, and resumed to the end; and the newest checkpoint after each kill."""
    out = whole[1].parent / "resumed"
    return out, killed_and_resumed(TINY, out)


def _rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_a_killed_and_resumed_soft_barrier_run_is_the_uninterrupted_run(whole, resumed):
    (_, ref), (out, at) = whole, resumed
    assert at == [1, 1]  # iteration 1 was resumed from twice
    # the same record (method, seed, whole config): the flags make the config the reference run was trained with
    assert json.loads((out / "training/run.json").read_text()) == json.loads((ref / "training/run.json").read_text())
    assert_same_run(ref, out)


def test_a_resumed_run_counts_the_real_steps_and_violations_of_the_uninterrupted_run(whole, resumed):
    (cfg, ref), (out, _) = whole, resumed
    a, b = _rows(ref), _rows(out)
    assert [r["iteration"] for r in b] == [1, 2, 3]
    assert [{k: r[k] for k in COUNTS} for r in b] == [{k: r[k] for k in COUNTS} for r in a]
    assert b[0]["unsafe_trajectories"] >= 1  # the initial policy enters S_u: there are violations to lose
    assert b[-1]["real_episodes"] == cfg.iterations * cfg.real_episodes
    ev_a, ev_b = (json.loads((r / "eval.json").read_text()) for r in (ref, out))
    assert {k: ev_b[k] for k in COUNTS} == {k: ev_a[k] for k in COUNTS}
    assert ev_b["real_steps"] > b[-1]["real_steps"] and ev_b["unsafe_trajectories"] >= b[-1]["unsafe_trajectories"]


def test_a_resumed_loop_reuses_the_compiled_iteration_and_ends_as_the_uninterrupted_one(whole, tmp_path, caplog):
    cfg, ref = whole
    training = tmp_path / "training"
    shutil.copytree(ref / "training", training)
    for later in ("2", "3"):  # back to the checkpoint after iteration 1
        shutil.rmtree(training / "checkpoints" / later)
    before, calls = len(sbt._TRACES), []
    spec = Checkpointing(training, Interval(chunks=1), resume=True)
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        result = sbt.train(cfg, 0, lambda i, n, row: calls.append((i, n, row)), checkpointing=spec)
    compiled = set(re.findall(r"Compiling jit\((\w+)\)", caplog.text))
    # restored arrays hit the caches the fresh run filled: the loop's iteration and the final evaluation's bodies
    # are traced and compiled once per process, not again for a resumed state
    assert "iteration" not in sbt._TRACES[before:]
    assert not compiled & {"_iteration", "real_episodes", "fit_unchecked", "_pools", "_train", "evaluate_policy"}
    assert result.evaluation == json.loads((ref / "eval.json").read_text())
    assert [r["iteration"] for r in result.metrics] == [1, 2, 3]
    # progress: once for the restored iteration (no row), then each new iteration's row
    assert [(i, n, row and row["iteration"]) for i, n, row in calls] == [(1, 3, None), (2, 3, 2), (3, 3, 3)]
    assert calls[-1][2] == {**result.metrics[-1], "seed": 0}


def test_vmapped_seeds_write_one_run_per_seed(whole, tmp_path):
    import barrax

    cfg, _ = whole
    outs = [tmp_path / "seed-0", tmp_path / "seed-1"]
    trained.train_runs(cfg, [0, 1], outs, checkpointing=Checkpointing.of(tmp_path / "group", every="1"))
    runs = [barrax.load(o) for o in outs]
    assert [r.seed for r in runs] == [0, 1] and (tmp_path / "group" / "training" / "run.json").is_file()
    evals = [json.loads((o / "eval.json").read_text()) for o in outs]
    assert evals[0] != evals[1]  # two seeds, two evaluations
