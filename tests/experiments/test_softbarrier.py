"""The soft-barrier experiments at a tiny budget on sde2d: Table 1 (with the lambda = 0 row) and Figs. 3-7 write
their report, results and figures; bad names are rejected."""

import json

import pytest

import barrax
from barrax import BarraxError
from barrax.experiments import EXPERIMENTS, softbarrier_fig3, softbarrier_table1
from barrax.soft_barrier import train as sbt

pytestmark = pytest.mark.xdist_group("sde2d-tiny")  # with tests/soft_barrier/test_seeds.py: shared compiles


def test_table1_writes_both_rows_counts_and_figures(tmp_path, sde2d_tiny):
    out = softbarrier_table1.run("quick", tmp_path / "t1", seeds=1, only=("sde2d", "soft-barrier"), **sde2d_tiny)
    res = json.loads((out / "results.json").read_text())["results"]
    assert sorted(r["setting"] for r in res.values()) == ["lambda=0", "ours"]
    assert {r["lam"] for r in res.values()} == {0.0, sbt.preset("quick", "sde2d").lam}
    for r in res.values():
        assert 0 <= r["bound"] <= r["safe_rate"] or r["bound"] == 0  # never above the measured rate
        assert r["eval_episodes"] == 20 and r["real_steps"] > 0
    report = (out / "report.md").read_text()
    assert "| 2D | ours | 1 |" in report and "| 2D | lambda=0 | 1 |" in report
    assert "97.6 (1.3)" in report  # the paper's row for comparison
    assert "common random numbers" in report and "deviate from the paper" in report
    assert (out / "figures" / "sde2d-barrier.png").stat().st_size > 1000
    assert barrax.load(out / "runs" / "sde2d-ours-seed0").method == "soft-barrier"
    rows = softbarrier_table1.summary_rows(out)
    assert len(rows) == 2 and len(rows[0]) == len(softbarrier_table1.HEADERS)


def test_fig3_writes_trajectories_and_barrier_curves(tmp_path, sde2d_tiny):
    out = softbarrier_fig3.run("quick", tmp_path / "f3", only=("sde2d",), **sde2d_tiny)
    for name in ("sde2d-trajectories.png", "sde2d-barrier.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "same initial states" in report and "figures/sde2d-trajectories.png" in report
    res = json.loads((out / "results.json").read_text())["results"]
    assert len(res["sde2d-seed0"]["metrics"]) == 2


def test_experiments_are_registered_and_reject_bad_names(tmp_path):
    assert EXPERIMENTS["softbarrier-table1"] is softbarrier_table1
    assert EXPERIMENTS["softbarrier-fig3"] is softbarrier_fig3
    with pytest.raises(BarraxError, match="unknown preset 'huge'; allowed: paper, quick, standard"):
        softbarrier_table1.run("huge", tmp_path / "x")
    with pytest.raises(BarraxError, match="unknown system 'pendulum'; allowed: cartpole-sde, rocket, sde2d, uav"):
        softbarrier_fig3.run("quick", tmp_path / "y", only=("pendulum",))
    with pytest.raises(BarraxError, match="unknown system or method 'pendulum'; allowed: .*focops.*ppo-lag.*soft-barrier"):
        softbarrier_table1.run("quick", tmp_path / "z", only=("pendulum",))
    assert not any((tmp_path / name).exists() for name in ("x", "y", "z"))
