"""The offline SVF experiments end to end on a tiny budget: every table and figure is written, each per-seed run
loads, and the table is what the saved evaluations say."""

import json
from dataclasses import replace

import pytest

import barrax
from barrax.experiments import _svf_offline as common
from barrax.experiments import svf_fig3, svf_fig4, svf_table1, svf_table2, svf_table3
from barrax.svf import offline

pytestmark = pytest.mark.xdist_group("svf-offline")


@pytest.fixture(scope="module")
def tiny(offline_tiny):
    """Every experiment at the offline tests' tiny budget (`offline_tiny`): one seed, 2 episodes per evaluation."""
    mp = pytest.MonkeyPatch()
    offline_tiny.patch(mp)
    real = common.cell_config

    def cell_config(*a, **k):
        cfg = real(*a, **k)
        return replace(offline_tiny.config(cfg), eval_episodes=cfg.eval_episodes)

    mp.setattr(common, "cell_config", cell_config)
    mp.setitem(common.PRESETS, "quick", common.Preset("quick", 1, 2))
    yield offline_tiny
    mp.undo()


@pytest.fixture(scope="module")
def table1(tiny, tmp_path_factory):
    """Table I on hopper/random, seed 0, at the tiny budget (its report test and the resume test read it)."""
    return svf_table1.run("quick", tmp_path_factory.mktemp("t1") / "t1", only=["hopper/random"])


def test_table1_report_runs_and_numbers(table1):
    out = table1
    data = json.loads((out / "results.json").read_text())
    cell = data["cells"]["hopper/random"]
    run = barrax.load(out / cell["runs"][0])
    assert isinstance(run, offline.SvfOfflineRun) and run.config.learner.num_updates == 200
    saved = json.loads((run.run_dir / "eval.json").read_text())["evaluation"]
    assert saved["filtered"]["length_mean"] == cell["per_seed"][0]["filtered"]["length_mean"]
    rows = svf_table1.summary_rows(out)
    assert rows[0][:2] == ["hopper", "random"] and rows[0][-2:] == list(common.PAPER_TABLE1[("hopper", "random")])
    assert float(rows[0][2]) == pytest.approx(cell["per_seed"][0]["filtered"]["length_mean"], abs=0.05)
    report = (out / "report.md").read_text()
    assert "figures/table1.png" in report and (out / "figures/table1.png").stat().st_size > 0
    assert "Deviations from the paper" in report
    assert "(trained here)" in report  # the tiny behaviour SAC; a shipped one says so


def test_table3_compares_both_learners(tiny, tmp_path):
    out = svf_table3.run("quick", tmp_path / "t3", only=["hopper/random"])
    rows = svf_table3.summary_rows(out)
    assert rows[0][:2] == ["hopper", "random"] and "-" not in rows[0][2:4]
    data = json.loads((out / "results.json").read_text())
    assert {barrax.load(out / c["runs"][0]).config.algo for c in data["cells"].values()} == {"cql", "td3bc"}


def test_fig3_and_fig4(tiny, tmp_path, monkeypatch):
    trained = []
    real = offline.train

    def counted(cfg, seeds, *a, **k):
        trained.append((cfg.dataset, list(seeds)))
        return real(cfg, seeds, *a, **k)

    monkeypatch.setattr(offline, "train", counted)
    f4 = svf_fig4.run("quick", tmp_path / "f4", only=["hopper"])
    sweep = json.loads((f4 / "results.json").read_text())["sweeps"]["hopper/mixed"][0]
    assert [r["fraction"] for r in sweep] == list(svf_fig4.FRACTIONS)
    assert sweep[0]["passthrough"] == 1.0 and sweep[-1]["passthrough"] == 0.0  # Q >= 0 always, Q < 1/(1-gamma) always
    assert (f4 / "figures/fig4_threshold_sweep.png").exists()
    out = svf_fig3.run("quick", tmp_path / "f3", only=["hopper"])
    points = json.loads((out / "results.json").read_text())["points"]["hopper/mixed"]
    assert [p["update"] for p in points] == [100, 200]  # every checkpoint (the tiny budget keeps 2)
    assert all(0 <= p["validity"] <= 1 for p in points)
    assert trained == [("mixed", [0]), ("mixed", [0])]
    # --reuse: Fig. 4's runs (same preset) are copied and their saved checkpoints give Fig. 3's points, untrained
    again = svf_fig3.run("quick", tmp_path / "f3r", only=["hopper"], reuse=f4)
    data = json.loads((again / "results.json").read_text())
    assert len(trained) == 2 and data["points"]["hopper/mixed"] == points and data["reused"] == {"hopper/mixed": [0]}
    assert barrax.load(again / "runs/hopper-mixed-cql-seed0").config.dataset == "mixed"
    assert f"Reused, not trained here (runs from `{f4 / 'runs'}`): hopper/mixed (seeds [0])" in (again / "report.md").read_text()
    t2 = svf_table2.run("quick", tmp_path / "t2", only=["hopper/ours"], reuse=again)
    assert len(trained) == 2 and len(json.loads((t2 / "results.json").read_text())["results"]["hopper/ours"]["per_seed"]) == 1


def test_reuse_refuses_runs_of_another_config(tiny, tmp_path, monkeypatch):
    f4 = svf_fig4.run("quick", tmp_path / "f4", only=["hopper"])
    tiny_config = common.cell_config

    def other(*a, **k):
        cfg = tiny_config(*a, **k)
        return replace(cfg, cql=replace(cfg.cql, num_updates=400))

    monkeypatch.setattr(common, "cell_config", other)
    with pytest.raises(barrax.BarraxError, match="differs in cql.*--reuse takes runs of the same --preset"):
        svf_fig3.run("quick", tmp_path / "f3", only=["hopper"], reuse=f4)
    assert not (tmp_path / "f3").exists()


def test_table2_baselines_use_the_same_number_of_real_steps(tiny, tmp_path):
    out = svf_table2.run("quick", tmp_path / "t2", only=["hopper/ppo", "hopper/sac"])
    res = json.loads((out / "results.json").read_text())["results"]
    assert res["hopper/ppo"]["steps"]["per_seed"][0]["steps"] == 3 * tiny.data.size
    assert res["hopper/sac"]["steps"]["per_seed"][0]["train_steps"] == 3 * tiny.data.size
    assert len(res["hopper/ppo"]["per_seed"][0]["returns"]) == svf_table2.EPISODES


def test_unknown_cells_and_presets_are_errors(tmp_path):
    with pytest.raises(barrax.BarraxError, match="unknown cell 'ant'"):
        svf_table1.run("quick", tmp_path / "x", only=["ant"])
    with pytest.raises(barrax.BarraxError, match="unknown preset 'huge'"):
        svf_fig4.run("huge", tmp_path / "y")


def test_table1_resume_reuses_finished_runs_and_refuses_another_config(table1, tmp_path, monkeypatch):
    import shutil

    first = table1
    out = tmp_path / "resumed"
    shutil.copytree(first / "runs", out / "runs")  # as if `barrax train svf-offline` had written the run there
    trained = []
    real = common.train_cell

    def counted(cfg, seeds, *a, **k):
        trained.append(list(seeds))
        return real(cfg, seeds, *a, **k)

    monkeypatch.setattr(common, "train_cell", counted)
    svf_table1.run("quick", out, seeds=2, only=["hopper/random"], resume=True)
    assert trained == [[1]]  # seed 0 was reused, seed 1 trained
    cell = json.loads((out / "results.json").read_text())["cells"]["hopper/random"]
    saved = json.loads((first / "results.json").read_text())["cells"]["hopper/random"]["per_seed"][0]
    assert cell["reused_seeds"] == [0] and cell["per_seed"][0] == saved and len(cell["per_seed"]) == 2
    assert [barrax.load(out / r).seed for r in cell["runs"]] == [0, 1]
    assert "(runs reused from earlier invocations: 1)" in (out / "report.md").read_text()
    # a run of another config is refused, naming what differs, and nothing is trained
    tiny_config = common.cell_config

    def other(*a, **k):
        cfg = tiny_config(*a, **k)
        return replace(cfg, cql=replace(cfg.cql, num_updates=400))

    monkeypatch.setattr(common, "cell_config", other)
    with pytest.raises(barrax.BarraxError, match="differs in cql"):
        svf_table1.run("quick", out, seeds=2, only=["hopper/random"], resume=True)
    assert trained == [[1]]
    with pytest.raises(barrax.BarraxError, match="resume keeps"):
        svf_table1.run("quick", out, overwrite=True, resume=True)


def test_table3_reuses_table1s_cql_runs_and_trains_only_td3bc(table1, tmp_path, monkeypatch, capsys):
    trained = []
    real = common.train_cell

    def counted(cfg, seeds, runs_dir, label, *a, **k):
        trained.append(label)
        return real(cfg, seeds, runs_dir, label, *a, **k)

    monkeypatch.setattr(common, "train_cell", counted)
    out = svf_table3.run("quick", tmp_path / "t3", only=["hopper/random"], reuse=table1)
    assert trained == ["hopper/random/td3bc"]
    data = json.loads((out / "results.json").read_text())
    first = json.loads((table1 / "results.json").read_text())["cells"]["hopper/random"]
    cql = data["cells"]["hopper/random/cql"]
    assert cql["per_seed"] == first["per_seed"] and data["reused"] == {"hopper/random/cql": [0]}
    run = barrax.load(out / cql["runs"][0])  # copied into this report's runs/, not linked to table1's
    assert run.config.algo == "cql" and run.run_dir.parent == out / "runs"
    assert "Reused, not trained here" in (out / "report.md").read_text()
    trained.clear()  # a Table III report's runs of both learners are reused: nothing is trained again
    t3r = svf_table3.run("quick", tmp_path / "t3r", only=["hopper/random"], reuse=out)
    again = json.loads((t3r / "results.json").read_text())
    assert trained == [] and again["cells"]["hopper/random/td3bc"]["per_seed"] == data["cells"]["hopper/random/td3bc"]["per_seed"]
    with pytest.raises(barrax.BarraxError, match="is not a directory of svf-offline runs"):
        svf_table3.run("quick", tmp_path / "t3b", only=["hopper/random"], reuse=tmp_path / "missing")
    from barrax.cli import main

    assert main(["experiment", "svf-table1", "--reuse", str(table1), "--out", str(tmp_path / "x")]) != 0
    assert "--reuse applies to svf-fig3, svf-fig4, svf-table2, svf-table3, not to svf-table1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "t3b").exists()


def test_table1_resume_continues_an_interrupted_cell_from_its_checkpoint(table1, tmp_path):
    out = tmp_path / "interrupted"

    def interrupt(label, done, total):
        if done == 1:  # as Ctrl-C after the first of the cell's 2 chunks: its state is saved, then the run stops
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        svf_table1.run("quick", out, only=["hopper/random"], progress=interrupt, resume=True)
    training = out / "runs" / "hopper-random-cql.training"
    assert (training / "run.json").is_file() and not (out / "runs" / "hopper-random-cql-seed0").exists()
    chunks = []
    svf_table1.run("quick", out, only=["hopper/random"], progress=lambda label, done, total: chunks.append(done), resume=True)
    assert chunks == [1, 2]  # chunk 1 restored, chunk 2 trained
    assert not training.exists()  # the cell's runs are written: nothing is left to resume
    cell = json.loads((out / "results.json").read_text())["cells"]["hopper/random"]
    first = json.loads((table1 / "results.json").read_text())["cells"]["hopper/random"]
    assert cell["reused_seeds"] == [] and cell["runs"] == first["runs"]
    strip = lambda ev: {k: v for k, v in ev.items() if k != "train_wall_time"}  # noqa: E731
    assert [strip(ev) for ev in cell["per_seed"]] == [strip(ev) for ev in first["per_seed"]]
    for name in ("checkpoint.eqx", "checkpoints/update-100.eqx", "checkpoints/update-200.eqx"):
        assert (out / cell["runs"][0] / name).read_bytes() == (table1 / first["runs"][0] / name).read_bytes(), name


def test_table1_resume_refuses_an_unfinished_cell_of_another_config(tiny, tmp_path):
    from barrax._config import to_dict
    from barrax.checkpoints import start_training

    cfg = common.cell_config(common.PRESETS["quick"], "hopper", "random", "cql")
    runs = tmp_path / "out" / "runs"
    spec, seeds = common.cell_training(cfg, [0], runs, "hopper/random/cql")
    assert (spec.resume, seeds) == (False, [0])  # nothing there: a fresh training
    start_training(spec, {"method": "svf-offline", "seeds": [0, 1], "config": to_dict(cfg)})
    spec, seeds = common.cell_training(cfg, [1], runs, "hopper/random/cql")
    assert (spec.resume, seeds) == (True, [0, 1])  # stopped while its runs were written: both seeds continue
    assert common.cell_training(cfg, [2], runs, "hopper/random/cql")[0].resume is False  # other seeds start over
    other = replace(cfg, cql=replace(cfg.cql, num_updates=400))
    with pytest.raises(barrax.BarraxError, match=r"another config \(saved -> now: cql\.num_updates: 200 -> 400\)"):
        common.cell_training(other, [0], runs, "hopper/random/cql")


def test_table1_on_ray_trains_its_runs_as_tasks_and_reports_them_as_the_local_table(table1, tmp_path):
    import ray

    from barrax.sweep import Executor

    out = tmp_path / "on-ray"
    try:
        svf_table1.run("quick", out, only=["hopper/random"], executor=Executor(max_retries=0))
    finally:
        ray.shutdown()
    cells = json.loads((out / "cells.json").read_text())
    assert cells["executor"]["engine"] == "ray" and [c["state"] for c in cells["cells"].values()] == ["finished"]
    cell = json.loads((out / "results.json").read_text())["cells"]["hopper/random"]
    first = json.loads((table1 / "results.json").read_text())["cells"]["hopper/random"]
    strip = lambda ev: {k: v for k, v in ev.items() if k != "train_wall_time"}  # noqa: E731
    assert cell["runs"] == first["runs"] and cell["reused_seeds"] == [0]  # trained by the task, then reused
    assert [strip(ev) for ev in cell["per_seed"]] == [strip(ev) for ev in first["per_seed"]]


def test_the_quick_check_counts_a_longer_filter_and_apart_one_at_the_horizon_with_its_fallback():
    def seed(length, passthrough, alone, horizon=1000):
        filtered = {"length_mean": length, "passthrough": passthrough, "horizon": horizon}
        return {"filtered": filtered, "actor": {"length_mean": alone}}

    cells = {
        "walker2d/expert": {"per_seed": [seed(1000, 0.01, 1000), seed(1000, 0.0, 1000), seed(990, 0.02, 980)]},
        "hopper/expert": {"per_seed": [seed(20, 1.0, 30), seed(999, 0.1, 1000), seed(40, 0.5, 30)]},
    }
    rows = svf_table1.check_rows(cells, "quick")
    # passing nothing is vacuous even at T; 999 steps is not "at T"
    assert rows == [
        ["walker2d", "expert", "1 of 3 seeds (and 1 at T, as their fallback alone)"],
        ["hopper", "expert", "1 of 3 seeds"],
    ]
