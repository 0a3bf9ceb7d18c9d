"""svf: a run killed with SIGKILL at a chunk boundary and mid-chunk, then resumed, is the uninterrupted run."""

import pytest

from .crash import assert_same_run, barrax, killed_and_resumed

TINY = ["train", "svf", "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000", "--dqn.chunk-steps", "2000"]
TINY += ["--eval-episodes", "4", "--coverage-samples", "500"]


@pytest.mark.xdist_group("resume_svf")
def test_a_killed_and_resumed_svf_run_is_the_uninterrupted_run(tmp_path):
    whole = barrax(*TINY, "--out", str(tmp_path / "whole"), "--checkpoint-every", "1")
    assert whole.returncode == 0, whole.stderr
    at = killed_and_resumed(TINY, tmp_path / "resumed")
    assert at == [1, 1]  # killed after chunk 1's checkpoint, then while chunk 2 computed: chunk 1 resumed twice
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")
