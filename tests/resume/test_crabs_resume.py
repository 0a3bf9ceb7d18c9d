"""crabs: a run killed with SIGKILL at a chunk boundary (after the start) and mid-chunk (in epoch 1), then resumed, is
the uninterrupted run: its evaluation, every epoch's metrics and counts, the certificates and trajectories of every
epoch, and the final checkpoint."""

import json

import numpy as np
import pytest

from .crash import assert_same_run, barrax, killed_and_resumed

TINY = ["train", "crabs", "--env", "pendulum-upright", "--epochs", "2", "--init-episodes", "8", "--bc-steps", "300"]
TINY += ["--model-init-steps", "300", "--pretrain-iters", "200", "--label-steps", "200", "--label-samples", "2000"]
TINY += ["--label-horizon", "50", "--barrier.max-iters", "200", "--barrier.burn-in", "100", "--mala.chains", "200"]
TINY += ["--sac-updates", "200", "--q-warmup", "200", "--eval-episodes", "2", "--explore-noisy", "1", "--explore-uniform", "1"]
"""The budget of the shared tiny CRABS run (`crabs_tiny_config` in tests/conftest.py), through the CLI."""


def _rows(out):
    return [
        {k: v for k, v in json.loads(line).items() if k != "time"} for line in (out / "metrics.jsonl").read_text().splitlines()
    ]


@pytest.mark.xdist_group("resume_crabs")
def test_a_killed_and_resumed_crabs_run_is_the_uninterrupted_run(tmp_path):
    whole = barrax(*TINY, "--out", str(tmp_path / "whole"), "--checkpoint-every", "1")
    assert whole.returncode == 0, whole.stderr
    at = killed_and_resumed(TINY, tmp_path / "resumed")
    assert at == [1, 1]  # killed after the start's checkpoint, then while epoch 1 computed: the start resumed twice
    a, b = tmp_path / "whole", tmp_path / "resumed"
    assert_same_run(a, b)
    rows = _rows(a)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3] and rows[-1]["real_steps"] > rows[0]["real_steps"] > 0
    assert _rows(b) == rows  # every real step, violation and metric of every epoch, the restored ones included
    # the start ran once, in the first (killed) process: its row, wall time included, was restored, not made again
    first = json.loads((b / "training" / "checkpoints" / "1" / "host" / "metadata").read_text())["rows"][0]
    assert json.loads((b / "metrics.jsonl").read_text().splitlines()[0])["time"] == first["seconds"]
    assert (a / "history.eqx").read_bytes() == (b / "history.eqx").read_bytes()  # the certificate after every epoch
    with np.load(a / "trajectories.npz") as ta, np.load(b / "trajectories.npz") as tb:
        assert len(ta.files) == len(tb.files) == 3
        for name in ta.files:
            np.testing.assert_array_equal(ta[name], tb[name])
