"""The baselines' cells in the papers' experiments at tiny budgets: softbarrier-table1's PPO-L and FOCOPS* rows (s_e
and J, no bound, the paper's rows, loadable runs, the comparison with the soft barrier) and crabs-fig2's CPO and SQRL
rows (real steps, unsafe episodes, the offline data apart, Fig. 2); black-box tasks are refused."""

from __future__ import annotations

import json

import pytest

import barrax
from barrax import BarraxError
from barrax.experiments import crabs_fig2, softbarrier_table1

from .test_runs import TINY


def cells(text: str) -> list[list[str]]:
    """The body rows of every markdown table in `text` as lists of cells (each table's header and rule left out)."""
    lines = text.splitlines()
    rows = []
    for i, line in enumerate(lines):
        rule = lambda j: j < len(lines) and lines[j].startswith("|---")  # noqa: E731
        if line.startswith("|") and not rule(i) and not rule(i + 1):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    """softbarrier-table1's baseline cells on sde2d, 2 seeds each (vmapped: the program of test_runs' `train_runs`
    test for PPO-L)."""
    out = tmp_path_factory.mktemp("table1") / "out"
    baselines = {m: TINY[m][1] for m in softbarrier_table1.BASELINES}
    return softbarrier_table1.run("quick", out, seeds=2, only=("sde2d", "ppo-lag", "focops"), baselines=baselines)


@pytest.mark.xdist_group("baselines-table1")  # one worker builds the fixture
def test_table1_has_the_baseline_rows_with_s_e_and_j_and_no_bound(table1):
    res = json.loads((table1 / "results.json").read_text())
    results = res["results"]
    assert {r["setting"] for r in results.values()} == {"PPO-L", "FOCOPS*"}
    for method, setting in softbarrier_table1.BASELINES.items():
        mine = {slug: r for slug, r in results.items() if r["setting"] == setting}
        assert sorted(mine) == [f"sde2d-{method}-seed0", f"sde2d-{method}-seed1"]
        for slug, r in mine.items():
            run = barrax.load(table1 / "runs" / slug)
            assert run.method == method and run.seed == r["seed"] and run.config.learner.total_steps == 4_000
            assert r["safe_rate"] == run.evaluation["safe_rate"] and r["eval_episodes"] == 500
            assert r["real_steps"] == r["train_steps"] + r["eval_steps"] and "bound" not in r
        assert res["baselines"][method]["sde2d"]["cost"] == "distance"  # the paper's cost, recorded
    report = (table1 / "report.md").read_text()
    rows = {(r[0], r[1]): r for r in cells(report) if len(r) == len(softbarrier_table1.HEADERS)}
    assert set(rows) == {("2D", "PPO-L"), ("2D", "FOCOPS*")}
    for setting in ("PPO-L", "FOCOPS*"):
        row = rows[("2D", setting)]
        rates = [100 * r["safe_rate"] for r in results.values() if r["setting"] == setting]
        returns = [r["return_mean"] for r in results.values() if r["setting"] == setting]
        assert row[2] == "2" and row[3].startswith(f"{sum(rates) / 2:.1f} (")  # s_e: mean (std) over the seeds
        assert row[6].startswith(f"{sum(returns) / 2:.1f} (")  # J
        assert row[4] == row[5] == row[7] == row[8] == "-"  # no bound, Delta or eta*
    assert "| 2D | PPO-L | 98.9 (0.08) | -66.3 (5.3) |" in report  # the paper's baseline rows
    assert "| 2D | FOCOPS* | 98.7 (0.18) | -69.8 (3.2) |" in report
    assert "## The CMDP baselines" in report and "`barrax train ppo-lag --preset quick`" in report
    assert "(the soft barrier was not run in this selection)" in report


@pytest.mark.xdist_group("baselines-table1")
def test_table1_describes_the_baselines_as_they_were_run(table1):
    report = (table1 / "report.md").read_text()
    recorded = json.loads((table1 / "results.json").read_text())["baselines"]
    for method in softbarrier_table1.BASELINES:
        run = barrax.load(table1 / "runs" / f"sde2d-{method}-seed0")
        assert recorded[method]["sde2d"]["learner"]["total_steps"] == run.config.learner.total_steps
        assert f"`barrax train {method} --preset quick`): {run.config.learner.total_steps:,} real training steps" in report
    ppo_l = next(line for line in report.splitlines() if line.startswith("- **PPO-L**"))
    assert "E[sum_t c]" not in ppo_l


@pytest.fixture(scope="module")
def table1_with_ours(tmp_path_factory, sde2d_tiny):
    """softbarrier-table1 on sde2d with the soft barrier at its tiny overrides (`sde2d_tiny`, one seed: the programs of
    tests/experiments/test_softbarrier.py) and PPO-L at its tiny budget."""
    out = tmp_path_factory.mktemp("table1-ours") / "out"
    only = ("sde2d", "soft-barrier", "ppo-lag")
    return softbarrier_table1.run("quick", out, seeds=1, only=only, baselines={"ppo-lag": TINY["ppo-lag"][1]}, **sde2d_tiny)


@pytest.mark.xdist_group("sde2d-tiny")  # with tests/experiments/test_softbarrier.py: the soft barrier's compiles shared
def test_table1_with_the_soft_barrier_compares_it_with_the_baseline(table1_with_ours):
    results = json.loads((table1_with_ours / "results.json").read_text())["results"]
    assert sorted(r["setting"] for r in results.values()) == ["PPO-L", "lambda=0", "ours"]
    report = (table1_with_ours / "report.md").read_text()
    assert "The paper's claim, checked on these runs" in report
    comparison = [r for r in cells(report) if len(r) == 5 and r[0] == "2D" and r[1] in ("PPO-L", "FOCOPS*")]
    ours = 100 * next(r["safe_rate"] for r in results.values() if r["setting"] == "ours")
    theirs = 100 * next(r["safe_rate"] for r in results.values() if r["setting"] == "PPO-L")
    assert comparison == [["2D", "PPO-L", f"{ours:.1f}", f"{theirs:.1f}", "yes" if ours >= theirs else "**no**"]]
    rows = {r[1] for r in cells(report) if len(r) == len(softbarrier_table1.HEADERS)}
    assert {"ours", "lambda=0", "PPO-L"} <= rows
    assert barrax.load(table1_with_ours / "runs" / "sde2d-ppo-lag-seed0").method == "ppo-lag"


def fig2_run(out, only, seeds: int = 1):
    """crabs-fig2 on the cells `only` with the baselines at their tiny budgets (CPO from a fresh actor: `TINY`)."""
    return crabs_fig2.run("quick", out, seeds=seeds, only=only, baselines={m: TINY[m][1] for m in ("cpo", "sqrl")})


def assert_baseline_rows(out, expected: dict[str, int]) -> dict:
    """Each baseline's line in results.json (slug -> variant in `expected`, with its offline steps) matches its run,
    and its row in the report's table and Fig. 2 exist. Returns the results."""
    results = json.loads((out / "results.json").read_text())["results"]
    assert sorted(results) == sorted(expected)
    for slug, r in results.items():
        run = barrax.load(out / "runs" / slug)
        ev = run.evaluation
        assert run.method == r["variant"] and r["offline_steps"] == ev["offline_steps"] == expected[slug]
        assert r["real_steps"] == ev["real_steps"] == ev["train_steps"] + ev["eval_steps"]
        assert r["unsafe_episodes"] == ev["unsafe_trajectories"] > 0 and r["episodes"] == ev["real_episodes"]
        assert r["curve"] and r["curve"][-1]["real_steps"] == ev["train_steps"]  # the training chunks' curve
    report = (out / "report.md").read_text()
    table = {(r[0], r[1]): r for r in cells(report) if len(r) == len(crabs_fig2.HEADERS)}
    for variant in {r["variant"] for r in results.values()}:
        runs = [r for r in results.values() if r["variant"] == variant]  # seeds in order
        row = table[(runs[0]["task"], crabs_fig2.LABELS[variant])]
        assert row[2] == str(len(runs)) and row[3] == ", ".join(str(r["unsafe_episodes"]) for r in runs)
        assert row[4] == f"{sum(r['real_steps'] for r in runs) / len(runs):,.0f}"
    assert (out / "figures" / "fig2.png").stat().st_size > 1000
    assert crabs_fig2.summary_rows(out) == list(table.values())
    return results


def test_fig2_has_a_cpo_row_with_its_real_steps_and_unsafe_episodes(tmp_path):
    out = fig2_run(tmp_path / "fig2", ("pendulum-upright/cpo",))
    (r,) = assert_baseline_rows(out, {"pendulum-upright-cpo-seed0": 0}).values()
    assert r["real_steps"] == 4_000 + barrax.load(out / "runs" / "pendulum-upright-cpo-seed0").evaluation["eval_steps"]


def test_fig2_has_an_sqrl_row_with_its_offline_data_apart(tmp_path):
    out = fig2_run(tmp_path / "fig2", ("pendulum-upright/sqrl",), seeds=2)
    assert_baseline_rows(out, {f"pendulum-upright-sqrl-seed{s}": 1_000 for s in (0, 1)})


def test_fig2_refuses_a_baseline_on_a_black_box_task(tmp_path):
    with pytest.raises(BarraxError, match=r"cpo runs on JAX systems only; cartpole-move-mujoco is a black box"):
        crabs_fig2.run("quick", tmp_path / "x", seeds=1, only=("cartpole-move-mujoco/cpo",))
    assert not (tmp_path / "x").exists()
