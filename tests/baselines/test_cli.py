"""The baselines through the CLI: `barrax train ppo-lag` at a tiny budget prints its summary and writes a loadable
run with the system's settings and the flags applied; the help lists the nested flags; bad input is one `error:`
line naming the value and what is allowed, exit 2, nothing written; `barrax methods` lists the five baselines."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

import barrax
from barrax.baselines import BASELINES

TRAIN = ["train", "ppo-lag", "--env", "sde2d", "--preset", "quick", "--learner.total-steps", "8000"]
TRAIN += ["--learner.num-envs", "4", "--learner.num-steps", "200", "--learner.chunk-rollouts", "2", "--eval-episodes", "20"]


def test_train_ppo_lag_prints_its_summary_and_writes_the_run_it_describes(cli, tmp_path):
    out = tmp_path / "run"
    result = cli(*TRAIN, "--out", str(out))
    ev = json.loads((out / "eval.json").read_text())
    text = result.stdout
    assert "ppo-lag on sde2d" in text
    assert "safe rate (true system)" in text and f"{100 * ev['safe_rate']:.1f} % of 20 episodes" in text
    assert "real steps / unsafe episodes" in text and f"{ev['real_steps']:,} / {ev['unsafe_trajectories']:,}" in text
    assert f"{ev['train_unsafe_episodes']:,} of {ev['train_episodes']:,}" in text
    assert "free offline data" not in text  # a CMDP learner is given none
    assert f"run written to {out}" in " ".join(result.stderr.split())  # the path (wrapped) on stderr, the summary on stdout

    run = barrax.load(out)
    cfg = run.config
    assert (cfg.learner.total_steps, cfg.learner.num_envs, cfg.learner.num_steps, cfg.learner.chunk_rollouts) == (8000, 4, 200, 2)
    assert cfg.eval_episodes == 20 and ev["eval_episodes"] == 20
    # the paper's settings for sde2d came with the preset: distance cost, per-state constraint <= 0, continuing episodes
    assert (cfg.cost, cfg.learner.constraint, cfg.learner.cost_limit, cfg.continue_through_violations) == (
        "distance",
        "state",
        0.0,
        True,
    )
    assert len(run.metrics) == 5  # 8,000 steps in chunks of 2 rollouts of 4 x 200
    assert ev["train_steps"] == 8000 and ev["train_episodes"] == 80  # 100-step episodes run to the horizon
    assert ev["real_steps"] == 8000 + ev["eval_steps"]


def test_the_help_of_a_baseline_lists_its_nested_and_own_flags(cli):
    text = cli("train", "cpo", "--help").stdout
    for flag in ("--learner.cost-limit", "--learner.constraint", "--start", "--cost", "--cost-margin", "--env"):
        assert flag in text, flag
    assert "pendulum-upright" in text  # CPO's default system, the CRABS paper's first task
    critic = cli("train", "sqrl", "--help").stdout
    assert "--learner.eps-safe" in critic and "--learner.offline.steps" in critic and "--learner.sac.total-steps" in critic
    assert "--cost " not in critic  # a safety critic learns from violations, not from a cost


def train(method: str, *flags: str) -> tuple[str, ...]:
    return ("train", method, *flags, "--out", "new")


CASES = [
    ("cost", train("ppo-lag", "--cost", "nope"), ["unknown cost 'nope'", "allowed: distance, indicator"]),
    ("start", train("cpo", "--start", "nope"), ["unknown start 'nope'", "allowed: fresh, safe-controller"]),
    ("cost-margin", train("focops", "--cost-margin", "-1"), ["cost_margin=-1.0", "allowed: >= 0"]),
    ("constraint", train("ppo-lag", "--learner.constraint", "nope"), ["constraint='nope'", "allowed: episode, step, state"]),
    ("env", train("ppo-lag", "--env", "nope"), ["unknown env 'nope'", "allowed: cartpole-balance"]),
    ("num-envs", train("ppo-lag", "--learner.num-envs", "0"), ["num_envs=0", "allowed: an integer >= 1"]),
    ("black-box-env", train("focops", "--env", "hopper"), ["'hopper'", "this needs known dynamics"]),
    ("total-steps", train("cpo", "--learner.total-steps", "10"), ["total_steps=10", "num_envs * num_steps"]),
    ("cost-limit", train("cpo", "--learner.cost-limit", "nan"), ["cost_limit=nan", "a finite number"]),
    ("preset", train("ppo-lag", "--preset", "nope"), ["'nope'", "allowed: paper, quick, standard"]),
    ("eval-episodes", train("sqrl", "--eval-episodes", "0"), ["eval_episodes=0", "an integer >= 1"]),
    ("eps-safe", train("sqrl", "--learner.eps-safe", "2"), ["eps_safe=2.0", "in [0, 1]"]),
    ("offline-steps", train("recovery-rl", "--learner.offline.steps", "0"), ["steps=0", "an integer >= 1"]),
]
"""(case, argv, substrings of the one error line: the bad value and what is allowed)."""

FOUND_AT_TRAINING_START = [
    ("discrete-env", train("ppo-lag", "--env", "cartpole-balance"), ["cartpole-balance has Discrete(2)", "Box"]),
    ("no-safe-controller", train("sqrl", "--env", "sde2d"), ["sde2d has no shipped safe controller", "pendulum-upright"]),
]
"""Bad input found in the system itself (its action space, its safe controller): refused before anything is written."""


def snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(root.rglob("*"))
    }


def one_error_line(cli, argv, expected) -> None:
    result = cli(*argv, check=False)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
    assert "Traceback" not in result.stderr + result.stdout
    for text in expected:
        assert text in lines[0], (text, lines[0])


@pytest.mark.parametrize("case", CASES + FOUND_AT_TRAINING_START, ids=[c[0] for c in CASES + FOUND_AT_TRAINING_START])
def test_bad_input_is_one_error_line_naming_the_value_and_what_is_allowed(case, cli, tmp_path, monkeypatch):
    _, argv, expected = case
    monkeypatch.chdir(tmp_path)
    one_error_line(cli, argv, expected)
    if case in CASES:
        assert snapshot(tmp_path) == {}  # nothing written


@pytest.mark.parametrize("case", FOUND_AT_TRAINING_START, ids=[c[0] for c in FOUND_AT_TRAINING_START])
def test_bad_input_found_at_training_start_writes_nothing(case, cli, tmp_path, monkeypatch):
    _, argv, expected = case
    monkeypatch.chdir(tmp_path)
    one_error_line(cli, argv, expected)
    assert snapshot(tmp_path) == {}


def test_methods_lists_the_five_baselines_and_what_they_need(cli):
    text = cli("methods").stdout
    rows = {line.split("│")[1].strip(): line for line in text.splitlines() if line.count("│") > 2}
    for name in BASELINES:
        assert name in rows, name
    for name in ("ppo-lag", "focops", "cpo"):
        assert "a cost: indicator, or distance to S_u" in rows[name]
    for name in ("recovery-rl", "sqrl"):
        assert "a safe controller (the offline data)" in rows[name]
    assert len(BASELINES) == 5
