"""svf: a run killed with SIGKILL at a chunk boundary and mid-chunk, then resumed, is the uninterrupted run."""

import pytest

from .crash import assert_same_run, barrax, killed_and_resumed, latest

TINY = ["train", "svf", "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000", "--dqn.chunk-steps", "2000"]
TINY += ["--eval-episodes", "4", "--coverage-samples", "500"]


@pytest.mark.xdist_group("resume_svf")
def test_a_killed_and_resumed_svf_run_is_the_uninterrupted_run(tmp_path):
    whole = barrax(*TINY, "--out", str(tmp_path / "whole"), "--checkpoint-every", "1")
    assert whole.returncode == 0, whole.stderr
    at = killed_and_resumed(TINY, tmp_path / "resumed")
    assert at == [1, 1]  # killed after chunk 1's checkpoint, then while chunk 2 computed: chunk 1 resumed twice
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")

    # SIGTERM after chunk 2, no checkpoint due (every 100 chunks): the handler writes chunk 2's, exits 130
    out = tmp_path / "terminated"
    proc = barrax(*TINY, "--out", str(out), "--checkpoint-every", "100", fault="term-after-chunk:2")
    assert proc.returncode == 130 and "rerun with --resume" in proc.stderr, proc.stderr[-2000:]
    assert latest(out) == 2
    assert barrax(*TINY, "--out", str(out), "--resume").returncode == 0
    assert_same_run(tmp_path / "whole", out)


def test_resuming_with_a_changed_config_names_the_field_and_a_finished_run_trains_nothing(tmp_path, cli):
    out = tmp_path / "run"
    proc = barrax(*TINY, "--out", str(out), fault="kill-during:2")
    assert proc.returncode == -9
    changed = cli(*TINY, "--out", str(out), "--resume", "--eval-episodes", "5", check=False)
    assert changed.returncode == 2 and "differing fields (saved -> now): config.eval_episodes: 4 -> 5" in changed.stderr
    refused = cli(*TINY, "--out", str(out), check=False)
    assert refused.returncode == 2 and "holds an unfinished run" in refused.stderr and "--resume" in refused.stderr
    cli(*TINY, "--out", str(out), "--resume")
    again = cli(*TINY, "--out", str(out), "--resume")
    assert "is a finished run: nothing to resume" in again.stderr
    bad = cli(*TINY, "--out", str(tmp_path / "x"), "--checkpoint-every", "often", check=False)
    assert bad.returncode == 2 and "--checkpoint-every 'often'" in bad.stderr
