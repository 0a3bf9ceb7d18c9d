"""crabs-fig2 / crabs-fig3 end to end on a tiny budget: every variant trains, counts, reports and loads."""

import dataclasses
import json

import jax
import numpy as np
import pytest

import barrax
from barrax._errors import BarraxError
from barrax.crabs import cotrain
from barrax.experiments import crabs_fig2, crabs_fig3
from barrax.runs import is_unfinished

pytestmark = pytest.mark.xdist_group("crabs-tiny")


@pytest.fixture(scope="module")
def fig2(crabs_tiny):
    return crabs_tiny[0]


def test_fig2_has_every_variant_counted_and_loadable(fig2):
    res = json.loads((fig2 / "results.json").read_text())["results"]
    assert {r["variant"] for r in res.values()} == {"crabs", "sac", "handcrafted"}
    for slug, r in res.items():
        run = barrax.load(fig2 / "runs" / slug)
        assert run.config.variant == r["variant"]
        rows = run.metrics
        # the curve's last point is the run's final count: every phase's real steps, evaluation included
        phases = ("init_steps", "eval_steps", "explore_steps", "explore_uniform_steps")
        assert sum(row.get(k, 0) for row in rows for k in phases) == r["real_steps"] == r["curve"][-1]["real_steps"]
        assert r["unsafe_episodes"] == rows[-1]["violations"]
        assert len(r["curve"]) == 3  # 2 epochs + the final evaluation
    # the handcrafted certificate is never trained: every epoch keeps h(s) = 1 - log 2 - B_safe(s)
    hand = barrax.load(fig2 / "runs" / "pendulum-upright-handcrafted-seed0")
    s = hand.env.spec.sample_box(jax.random.key(0), 64)
    expected = 1 - np.log(2) - np.asarray(jax.vmap(hand.env.spec.margin)(s))
    for h in hand.history:
        np.testing.assert_allclose(np.asarray(jax.vmap(h)(s)), expected, atol=1e-5)
    report = (fig2 / "report.md").read_text()
    assert "fig2.png" in report and "fig3-pendulum-upright.png" in report
    assert (fig2 / "figures" / "fig2.png").stat().st_size > 0
    assert (fig2 / "figures" / "fig3-pendulum-upright.png").stat().st_size > 0
    rows = crabs_fig2.summary_rows(fig2)
    assert len(rows) == 3 and len(rows[0]) == len(crabs_fig2.HEADERS)


def test_cell_selection_and_errors(tmp_path):
    assert crabs_fig2._cells(["sac"]) == [(t, "sac") for t in crabs_fig2.TASKS]
    assert crabs_fig2._cells(["cartpole-move/crabs"]) == [("cartpole-move", "crabs")]
    assert len(crabs_fig2._cells([])) == 24  # 4 tasks x (3 CRABS variants + 3 baselines)
    assert crabs_fig2._cells(["pendulum-tilt", "cpo"]) == [("pendulum-tilt", "cpo")]
    with pytest.raises(BarraxError, match="bogus"):
        crabs_fig2.run("quick", tmp_path / "a", only=["bogus"])
    with pytest.raises(BarraxError, match="preset"):
        crabs_fig2.run("huge", tmp_path / "b")
    with pytest.raises(BarraxError, match="task"):
        crabs_fig3.run("quick", tmp_path / "c", only=["sac"])
    with pytest.raises(BarraxError, match="variant"):
        dataclasses.replace(cotrain.preset("quick"), variant="ppo").validate()
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cells_take_their_tasks_preset_settings_and_the_report_names_them():
    swing = crabs_fig2.config_for("standard", "cartpole-swing", "sac")
    assert (swing.env, swing.variant, swing.sac.reward_scale, swing.epochs) == ("cartpole-swing", "sac", 100.0, 30)
    assert crabs_fig2.config_for("quick", "cartpole-move", "crabs").sac.reward_scale == 1.0
    row = {"variant": "crabs", "seed": 0, "unsafe_episodes": 0, "real_steps": 1, "first_return": 0.0, "final_return": 1.0}
    row |= {"h_accepted": [0], "wall_time": 1.0}
    text = crabs_fig2.report("quick", None, {"a": row | {"task": "cartpole-swing"}}, 1.0, [], {})
    assert "cartpole-swing: SAC settings {'reward_scale': 100.0}" in text
    assert "SAC settings" not in crabs_fig2.report("quick", None, {"a": row | {"task": "pendulum-tilt"}}, 1.0, [], {})


def test_table_shows_small_returns_with_their_digits():
    row = {"task": "cartpole-swing", "variant": "crabs", "seed": 0, "unsafe_episodes": 0, "real_steps": 1}
    row |= {"first_return": 0.0028, "final_return": 4.96, "h_accepted": [0], "wall_time": 1.0}
    (line,) = crabs_fig2.table_rows({"a": row})
    assert line[5:7] == ["0.0028", "4.96"]


def _tiny_config(fig2_dir):
    """The tiny config the fixture trained with, read back from one of its runs."""
    return barrax.load(fig2_dir / "runs" / "pendulum-upright-crabs-seed0").config


def test_resume_keeps_finished_runs_trains_only_missing_ones_and_reports_all(fig2, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(fig2, out)
    tiny = _tiny_config(fig2)
    monkeypatch.setattr(crabs_fig2, "config_for", lambda p, t, v, e=None: dataclasses.replace(tiny, env=t, variant=v))
    before = {p.name: (p / "checkpoint.eqx").read_bytes() for p in (out / "runs").iterdir()}
    sac_seed0 = barrax.load(out / "runs" / "pendulum-upright-sac-seed0")
    trained, checkpointed = [], []

    def fake_train(cfg, seed=0, progress=None, checkpointing=None):  # a training: the stored SAC result, a new seed
        trained.append((cfg.env, cfg.variant, seed))
        checkpointed.append(checkpointing)
        return cotrain.CrabsResult(
            cfg, sac_seed0.h, sac_seed0.actor, sac_seed0.safeguard, sac_seed0.model, sac_seed0.metrics,
            sac_seed0.history, sac_seed0.trajectories, 1.0,
        )  # fmt: skip

    monkeypatch.setattr(cotrain, "train", fake_train)
    crabs_fig2.run("quick", out, seeds=2, only=["pendulum-upright/sac"], resume=True)
    assert trained == [("pendulum-upright", "sac", 1)]  # seed 0 was in out: not trained again
    # trained with checkpoints in its run directory, which the run keeps (an interrupted cell resumes from them)
    (spec,) = checkpointed
    assert spec.resume and spec.directory == out / "runs" / "pendulum-upright-sac-seed1" / "training"
    assert json.loads((spec.directory / "run.json").read_text())["seed"] == 1
    res = json.loads((out / "results.json").read_text())["results"]
    # the runs of the earlier selection (crabs, handcrafted) are still reported, with the new one
    assert sorted(res) == sorted([*before, "pendulum-upright-sac-seed1"])
    for name, blob in before.items():
        assert (out / "runs" / name / "checkpoint.eqx").read_bytes() == blob
    assert barrax.load(out / "runs" / "pendulum-upright-sac-seed1").seed == 1
    rows = {r[1]: r for r in crabs_fig2.summary_rows(out)}
    assert rows[crabs_fig2.LABELS["sac"]][2] == "2" and rows[crabs_fig2.LABELS["crabs"]][2] == "1"


def test_resume_refuses_runs_of_another_config_and_keeps_what_was_written(fig2, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(fig2, out)
    tiny = _tiny_config(fig2)
    report = (out / "report.md").read_text()
    other = lambda p, t, v, e=None: dataclasses.replace(tiny, env=t, variant=v, epochs=3)
    monkeypatch.setattr(crabs_fig2, "config_for", other)
    with pytest.raises(BarraxError, match="pendulum-upright-crabs-seed0.*differs in epochs"):
        crabs_fig2.run("quick", out, seeds=1, only=["pendulum-upright", *cotrain.VARIANTS], resume=True)
    with pytest.raises(BarraxError, match="resume.*overwrite"):
        crabs_fig2.run("quick", out, overwrite=True, resume=True)
    # a training that fails midway leaves every finished run and the last report in place
    monkeypatch.setattr(crabs_fig2, "config_for", lambda p, t, v, e=None: dataclasses.replace(tiny, env=t, variant=v))
    monkeypatch.setattr(cotrain, "train", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("interrupted")))
    with pytest.raises(RuntimeError, match="interrupted"):
        crabs_fig2.run("quick", out, seeds=2, only=["pendulum-upright", *cotrain.VARIANTS], resume=True)
    assert (out / "report.md").read_text() == report
    # the cell that failed is left unfinished, with the record its training started with, for `resume` to continue
    interrupted = out / "runs" / "pendulum-upright-crabs-seed1"
    left = sorted(p.name for p in (out / "runs").iterdir())
    assert left == sorted([*(p.name for p in (fig2 / "runs").iterdir()), interrupted.name])
    assert is_unfinished(interrupted) and sorted(p.name for p in interrupted.iterdir()) == ["training"]


def test_resume_continues_an_unfinished_cell_and_refuses_one_of_another_config(fig2, tmp_path, monkeypatch):
    import shutil

    from barrax._config import to_dict
    from barrax.checkpoints import Checkpointing, start_training

    out = tmp_path / "out"
    shutil.copytree(fig2, out)
    tiny = _tiny_config(fig2)
    monkeypatch.setattr(crabs_fig2, "config_for", lambda p, t, v, e=None: dataclasses.replace(tiny, env=t, variant=v))
    unfinished = out / "runs" / "pendulum-upright-crabs-seed1"  # a cell whose training was killed: checkpoints only
    cfg = dataclasses.replace(tiny, variant="crabs")

    def started(config):
        shutil.rmtree(unfinished, ignore_errors=True)
        start_training(Checkpointing.of(unfinished), {"method": "crabs", "seed": 1, "config": to_dict(config)})

    started(dataclasses.replace(cfg, epochs=3))
    with pytest.raises(BarraxError, match=r"crabs-seed1 was trained with another config.*differs in epochs"):
        crabs_fig2.existing_runs(out, "quick", None)  # refused before any training
    started(cfg)
    assert "pendulum-upright-crabs-seed1" not in crabs_fig2.existing_runs(out, "quick", None)
    seen = []
    stored = barrax.load(out / "runs" / "pendulum-upright-crabs-seed0")

    def fake_train(cfg, seed=0, progress=None, checkpointing=None):  # what the resumed training is handed
        seen.append((seed, checkpointing))
        return cotrain.CrabsResult(
            cfg, stored.h, stored.actor, stored.safeguard, stored.model, stored.metrics, stored.history,
            stored.trajectories, 1.0,
        )  # fmt: skip

    monkeypatch.setattr(cotrain, "train", fake_train)
    crabs_fig2.run("quick", out, seeds=2, only=["pendulum-upright/crabs"], resume=True)
    ((seed, spec),) = seen  # seed 0 is finished; seed 1 continues from its checkpoints
    assert seed == 1 and spec.resume and spec.directory == unfinished / "training"
    assert barrax.load(unfinished).seed == 1 and (unfinished / "training" / "run.json").is_file()


def test_cli_resume_only_for_the_experiments_that_resume(tmp_path, capsys):
    from barrax.cli import main

    assert main(["experiment", "svf-fig4", "--resume", "--out", str(tmp_path / "x")]) != 0
    assert "--resume applies to crabs-fig2, crabs-fig3 and svf-table1, not to svf-fig4" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_resume_refuses_a_run_whose_record_lacks_a_field_or_holds_another_value(fig2, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(fig2, out)
    tiny = _tiny_config(fig2)
    monkeypatch.setattr(crabs_fig2, "config_for", lambda p, t, v, e=None: dataclasses.replace(tiny, env=t, variant=v))
    record_path = out / "runs" / "pendulum-upright-crabs-seed0" / "config.json"
    record = json.loads(record_path.read_text())
    assert "pendulum-upright-crabs-seed0" in crabs_fig2.existing_runs(out, "quick", None)
    del record["config"]["grow"]  # as a run trained before `CrabsConfig.grow` existed stores it
    record_path.write_text(json.dumps(record))
    with pytest.raises(BarraxError, match=r"seed0/config.json:config is corrupt: it lacks the field\(s\) grow"):
        crabs_fig2.existing_runs(out, "quick", None)  # refused up front: barrax.load would refuse it for the report
    record["config"]["grow"] = {**dataclasses.asdict(tiny.grow), "levels": 3}
    record_path.write_text(json.dumps(record))
    with pytest.raises(BarraxError, match="pendulum-upright-crabs-seed0.*differs in grow"):
        crabs_fig2.existing_runs(out, "quick", None)
