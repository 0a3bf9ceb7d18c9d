"""svf-offline: a run killed with SIGKILL at a chunk boundary and mid-chunk, then resumed, is the uninterrupted run,
its critic snapshots (`checkpoints/update-N.eqx`, Fig. 3) included."""

import pytest

from .crash import assert_same_run, barrax, killed_and_resumed

pytestmark = pytest.mark.xdist_group("svf-offline")  # with the offline tests: `offline_tiny`'s dataset is made once

SMALL = ["--cql.num-updates", "200", "--cql.chunk-updates", "50", "--cql.critic-hidden", "64", "64"]
SMALL += ["--cql.actor-hidden", "32", "32", "--checkpoints", "2", "--eval-episodes", "2", "--validity-states", "10"]
SMALL += ["--td3bc.num-updates", "200", "--td3bc.chunk-updates", "50"]
SMALL += ["--td3bc.critic-hidden", "64", "64", "--td3bc.actor-hidden", "32", "32"]
"""4 chunks of 50 updates, a snapshot after every second one (updates 100 and 200); the preset's TD3+BC trained beside
the critic runs 50 of its updates in each chunk, and resumes with it."""

KILLS = ("kill-after-save:2", "kill-during:3")
"""A kill right after chunk 2's checkpoint (the first snapshot is in it), then one while chunk 3 computes."""


def test_a_killed_and_resumed_svf_offline_run_is_the_uninterrupted_run(offline_tiny, tmp_path):
    args = ["train", "svf-offline", "--env", "hopper", "--dataset", "mixed", "--root", str(offline_tiny.root), *SMALL]
    whole = barrax(*args, "--out", str(tmp_path / "whole"), "--checkpoint-every", "1")
    assert whole.returncode == 0, whole.stderr[-3000:]
    at = killed_and_resumed(args, tmp_path / "resumed", KILLS)
    assert at == [2, 2]  # killed after chunk 2's checkpoint, then while chunk 3 computed: chunk 2 resumed twice
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    snapshots = sorted(p.name for p in (whole / "checkpoints").iterdir())
    assert snapshots == ["update-100.eqx", "update-200.eqx"]
    assert (whole / "checkpoint.eqx").read_bytes() == (whole / "checkpoints" / snapshots[-1]).read_bytes()
    for name in snapshots:  # the one restored from the checkpoint and the one trained after the resume
        assert (whole / "checkpoints" / name).read_bytes() == (resumed / "checkpoints" / name).read_bytes(), name
