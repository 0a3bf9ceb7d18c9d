"""The verify-table experiment end to end on the crabs-pretrain pendulum cell: train, check, prove, report."""

import json

import pytest

import barrax
from barrax._errors import BarraxError
from barrax.experiments import verify_table as exp
from barrax.verify import kernel as kern


def test_pendulum_cell_is_proved_sound_and_reported(tmp_path, monkeypatch):
    monkeypatch.setenv("BARRAX_CACHE", str(tmp_path / "cache"))
    cell = "crabs-pretrain/pendulum-upright"
    out = exp.run("quick", tmp_path / "vt", only=[cell], kernel_grid={"pendulum-upright": (101, 101)}, proof_budget=120)
    res = json.loads((out / "results.json").read_text())["results"]["crabs-pretrain-pendulum-upright-seed0"]
    # The shipped PD controller's certificate is proved (it was in the verify issue) and sound against the kernel.
    assert res["proof"]["status"] == "PROVED"
    assert res["alpha"] == 1.0
    score = res["kernel"]["scores"]["crabs-pretrain-pendulum-upright-seed0"]
    assert score["soundness"] == 1.0 and 0.2 < score["coverage"] < 1.0
    # The table's numbers are the checks' own: recompute the kernel score from the saved run.
    run = barrax.load(out / "runs" / "crabs-pretrain-pendulum-upright-seed0")
    expected = kern.compare(kern.viability_kernel("pendulum-upright", (101, 101)), run.certificate)
    assert score["coverage"] == expected["coverage"]
    assert res["sampled"]["filtered"]["violations"] == 0
    report = (out / "report.md").read_text()
    assert "| crabs-pretrain | pendulum-upright | 0 | 1 |" in report and "PROVED" in report
    assert (out / "figures" / "kernel_pendulum-upright_crabs-pretrain-pendulum-upright-seed0.png").stat().st_size > 10_000
    assert len(exp.summary_rows(out)) == 1


def test_unknown_cell_and_preset_are_named(tmp_path):
    with pytest.raises(BarraxError, match="svf/pendulum"):
        exp.run("quick", tmp_path / "x", only=["svf/pendulum"])
    with pytest.raises(BarraxError, match="fast"):
        exp.run("fast", tmp_path / "x")
    assert not (tmp_path / "x").exists()
