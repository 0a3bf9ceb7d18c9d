"""CLI smoke runs: help, envs, a tiny training, eval, and one-line errors with non-zero exits. Most run in-process
(the `cli` fixture); the real entry point `python -m barrax.cli` runs in a subprocess for a training, an eval and an
error."""

import subprocess
import sys
from pathlib import Path

import pytest

import barrax


def cli_process(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "barrax.cli", *args], capture_output=True, text=True, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_help_lists_commands_and_each_command_has_help(cli):
    out = cli("--help").stdout
    for command in ("envs", "train", "eval", "experiment"):
        assert command in out
    assert "--dqn.total-steps" in cli("train", "svf", "--help").stdout
    assert "svf" in cli("train", "--help").stdout
    assert "RUN_DIR" in cli("eval", "--help").stdout.upper()
    assert "--preset" in cli("experiment", "--help").stdout


def test_the_cli_keeps_compiled_programs_in_the_user_cache_unless_told_otherwise(tmp_path, monkeypatch):
    import jax

    from barrax.cli import compilation_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        assert compilation_cache() == str(tmp_path / "barrax" / "xla")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "barrax" / "xla")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
        assert compilation_cache() == str(tmp_path / "mine")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "mine")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_progress_in_a_redirected_log_is_printed_lines_at_most_every_few_seconds(monkeypatch):
    import io

    from rich.console import Console

    from barrax import cli as cli_module

    buf = io.StringIO()
    monkeypatch.setattr(cli_module, "console", Console(file=buf, width=200))
    clock = iter([0.0, 0.0, 1.0, 6.0, 7.0, 8.0])
    monkeypatch.setattr(cli_module.time, "perf_counter", lambda: next(clock))
    with cli_module._progress() as bar:
        assert isinstance(bar, cli_module._Lines)
        task = bar.add_task("crabs epoch", total=10)
        bar.update(task, completed=1)  # t = 0: printed
        bar.update(task, completed=2)  # t = 1: within 5 s of the last line
        bar.update(task, completed=3, description="crabs (0 violations) epoch")  # t = 6: printed
        bar.update(task, completed=10)  # t = 7: the last, always printed
        bar.update(task, completed=10)  # unchanged: nothing
    lines = buf.getvalue().splitlines()
    assert lines == [
        "[      0 s] crabs epoch: 1/10",
        "[      6 s] crabs (0 violations) epoch: 3/10",
        "[      7 s] crabs (0 violations) epoch: 10/10",
    ]


@pytest.mark.parametrize(
    ("flags", "scale"),
    [
        (["--env", "cartpole-swing"], 100.0),
        (["--env=cartpole-swing-mujoco"], 100.0),  # the black-box twin takes its task's settings
        (["--env", "cartpole-swing", "--sac.reward-scale", "3"], 3.0),  # an explicit flag overrides the task's
        (["--env", "cartpole-move"], 1.0),
        ([], 1.0),
    ],
)
def test_train_crabs_applies_the_tasks_preset_settings_unless_a_flag_overrides_them(cli, tmp_path, monkeypatch, flags, scale):
    import types

    import barrax.crabs.trained as trained

    seen = {}

    def fake_train_run(config, seed, out, overwrite, progress, checkpointing=None):  # crabs resumes
        seen["config"] = config
        return types.SimpleNamespace(run_dir=out), {"real_steps": 0, "violations": 0, "eval_return": 0.0, "time": 0.0}

    monkeypatch.setattr(trained, "train_run", fake_train_run)
    cli("train", "crabs", "--preset", "standard", *flags, "--out", str(tmp_path / "run"))
    assert seen["config"].sac.reward_scale == scale
    assert seen["config"].epochs == 30  # still the standard budget


def test_envs_table_lists_every_system(cli):
    out = cli("envs").stdout
    for env_id in barrax.envs.env_ids():
        assert env_id in out
    assert "|x| > 2.4" in out and "0.05 s" in out


@pytest.mark.parametrize(
    "args,message",
    [
        (["train", "svf", "--env", "nope"], "unknown env 'nope'; allowed: cartpole-balance"),
        (["train", "svf", "--env", "hopper"], "unknown JAX env (this needs known dynamics) 'hopper'"),
        (["train", "svf", "--env", "pendulum-upright", "--box-actions", "1"], "bad box_actions 1; allowed: an integer >= 2"),
        (["train", "svf", "--preset", "huge"], "unknown preset 'huge'; allowed: paper, quick"),
        (["train", "svf", "--dqn.total-stepz", "5"], "--dqn.total-stepz"),
        (["train", "svf", "--dqn.total-steps", "many"], "many"),
        (
            ["train", "magic"],
            "unknown method 'magic'; allowed: cpo, crabs, crabs-pretrain, focops, ppo-lag, recovery-rl, soft-barrier, sqrl, "
            "svf, svf-offline",
        ),
        (["eval", "/nonexistent/run"], "run directory '/nonexistent/run' does not exist"),
        (
            ["experiment", "nope"],
            "unknown experiment 'nope'; allowed: crabs-fig2, crabs-fig3, softbarrier-fig3, softbarrier-table1, "
            "svf-cartpole-ablation, svf-fig3, svf-fig4, svf-table1, svf-table2, svf-table3, verify-table",
        ),
        (["experiment", "svf-cartpole-ablation", "--preset", "huge"], "unknown preset 'huge'"),
        (["frobnicate"], "unknown command 'frobnicate'"),
    ],
)
def test_bad_input_gives_one_error_line_and_exit_2(cli, args, message):
    proc = cli(*args, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr


@pytest.mark.xdist_group("tiny_svf_run")
def test_train_then_eval_a_tiny_run(cli, tmp_path):
    out = tmp_path / "tiny"
    # the `tiny_svf_run` fixture's config (and its worker): its programs come from the jit and compilation caches
    args = ["train", "svf", "--out", str(out), "--dqn.total-steps", "6000", "--dqn.learning-starts", "1000"]
    args += ["--dqn.chunk-steps", "3000", "--eval-episodes", "4", "--coverage-samples", "500"]
    proc = cli(*args)
    assert "filtered episode length" in proc.stdout and (out / "report.md").is_file()
    assert barrax.load(out).config.dqn.total_steps == 6000
    again = cli_process(*args, check=False)  # the installed entry point, as a process: its exit status
    assert again.returncode == 2 and "already exists" in again.stderr
    ev = cli("eval", str(out), "--episodes", "4", "--gym-episodes", "2")
    assert "CartPole-v1 (gymnasium, its own starts)" in ev.stdout


def test_methods_lists_every_method_and_check_with_where_it_applies(cli):
    from barrax.methods import CHECKS, KINDS, METHODS

    out = cli("methods").stdout
    for name in [*METHODS, *CHECKS]:
        assert f"│ {name} " in out
    for kind in KINDS:
        assert kind in out
    assert "discretised (box_actions)" in out  # svf on a Box system


def test_the_docs_show_the_matrix_barrax_methods_prints():
    from barrax.methods import matrix

    page = (Path(__file__).parents[1] / "docs" / "your-own-system.md").read_text()
    headers, rows = matrix()
    assert "| " + " | ".join(headers) + " |" in page
    for row in rows:
        assert "| " + " | ".join([f"`{row[0]}`", *row[1:]]) + " |" in page
