"""The CLI's bad-input matrix: every case exits 2 with one `error:` line naming the bad value and what is allowed, no
traceback, nothing written and nothing that existed changed (names, values, paths and corrupt files)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

pytestmark = pytest.mark.xdist_group("tiny_svf_run")  # the worker that has the tiny run

T = ("--dqn.total-steps", "2000", "--dqn.learning-starts", "500", "--dqn.chunk-steps", "1000")
T += ("--eval-episodes", "2", "--coverage-samples", "100", "--out", "new")
SVF = ("train", "svf", *T)

# (case id, argv, substrings the single error line must contain: the bad value and what is allowed)
CASES = [
    # unknown names
    ("command", ("nope",), ["'nope'", "allowed: check-env, data, envs"]),
    ("method", ("train", "nope"), ["'nope'", "allowed: cpo, crabs"]),
    ("svf-env", (*SVF, "--env", "nope"), ["'nope'", "allowed: cartpole-balance"]),
    ("svf-black-box-env", (*SVF, "--env", "hopper"), ["unknown JAX env (this needs known dynamics) 'hopper'"]),
    ("svf-preset", (*SVF, "--preset", "nope"), ["'nope'", "allowed: paper, quick"]),
    ("svf-starts", (*SVF, "--starts", "nope"), ["'nope'", "allowed: auto, default, diverse"]),
    ("crabs-env", ("train", "crabs", "--env", "nope", "--out", "new"), ["'nope'", "allowed:"]),
    ("crabs-preset", ("train", "crabs", "--preset", "nope", "--out", "new"), ["'nope'", "allowed: paper, quick"]),
    ("crabs-variant", ("train", "crabs", "--variant", "nope", "--out", "new"), ["'nope'", "allowed: crabs, handcrafted"]),
    ("sb-env", ("train", "soft-barrier", "--env", "nope", "--out", "new"), ["'nope'", "allowed: cartpole-balance"]),
    ("sb-preset", ("train", "soft-barrier", "--preset", "nope", "--out", "new"), ["'nope'", "allowed: paper"]),
    ("offline-env", ("train", "svf-offline", "--env", "nope", "--out", "new"), ["unknown env 'nope'", "hopper"]),
    ("offline-jax-env", ("train", "svf-offline", "--env", "sde2d", "--out", "new"), ["black-box gymnasium system 'sde2d'"]),
    ("offline-algo", ("train", "svf-offline", "--algo", "nope", "--out", "new"), ["'nope'", "allowed: cql, td3bc"]),
    ("offline-dataset", ("train", "svf-offline", "--dataset", "nope", "--out", "new"), ["'nope'", "allowed: expert"]),
    ("pretrain-env", ("train", "crabs-pretrain", "--env", "sde2d", "--out", "new"), ["sde2d has a diffusion"]),
    ("verify-check", ("verify", "nope", "run"), ["'nope'", "allowed: kernel, prove, sampled"]),
    ("kernel-env", ("verify", "kernel", "nope"), ["'nope'", "allowed: cartpole-balance"]),
    ("kernel-black-box", ("verify", "kernel", "hopper"), ["'hopper'", "allowed: cartpole-balance"]),
    ("experiment", ("experiment", "nope"), ["'nope'", "allowed: crabs-fig2"]),
    ("experiment-preset", ("experiment", "svf-cartpole-ablation", "--preset", "nope"), ["'nope'", "allowed: paper, quick"]),
    ("experiment-only", ("experiment", "svf-cartpole-ablation", "--only", "NOPE"), ["'NOPE'", "allowed: MLP"]),
    ("data-command", ("data", "nope"), ["'nope'", "allowed: collect, info, make"]),
    ("data-system", ("data", "make", "nope"), ["'nope'", "allowed: hopper, walker2d"]),
    # values out of range, up front
    ("num-envs-0", (*SVF, "--dqn.num-envs", "0"), ["num_envs=0", "allowed: an integer >= 1"]),
    ("activation", (*SVF, "--dqn.activation", "nope"), ["activation='nope'", "allowed: elu, relu"]),
    ("hidden-0", (*SVF, "--dqn.hidden", "0"), ["hidden=(0,)", "widths >= 1"]),
    ("starts-after-budget", (*SVF, "--dqn.learning-starts", "999999"), ["learning_starts=999999", "below total_steps"]),
    ("eps-2", (*SVF, "--dqn.eps-start", "2"), ["eps_start=2.0", "[0, 1]"]),
    ("lr-inf", (*SVF, "--dqn.learning-rate", "inf"), ["learning_rate=inf", "finite"]),
    ("lr-nan", (*SVF, "--dqn.learning-rate", "nan"), ["learning_rate=nan", "finite"]),
    ("lr-string", (*SVF, "--dqn.learning-rate", "abc"), ["'abc'", "FLOAT"]),
    ("supervised-coef-nan", (*SVF, "--supervised-coef", "nan"), ["supervised_coef=nan", "finite"]),
    ("sweep-fraction-2", (*SVF, "--sweep-fractions", "2"), ["sweep_fractions=(2.0,)", "(0, 1)"]),
    ("total-steps-negative", (*SVF, "--dqn.total-steps", "-5"), ["total_steps=-5", "allowed: an integer >= num_envs"]),
    ("gamma-1.5", (*SVF, "--dqn.gamma", "1.5"), ["gamma=1.5", "[0, 1)"]),
    ("buffer-7", (*SVF, "--dqn.buffer-size", "7"), ["buffer_size=7", "multiple of num_envs"]),
    ("threshold-nan", (*SVF, "--threshold-fraction", "nan"), ["threshold_fraction=nan", "finite"]),
    ("eval-episodes-0", (*SVF, "--eval-episodes", "0"), ["eval_episodes=0", "an integer >= 1"]),
    ("seed-string", (*SVF, "--seed", "abc"), ["'abc'", "INT"]),
    ("crabs-epochs", ("train", "crabs", "--epochs", "-1", "--out", "new"), ["epochs=-1", "an integer >= 1"]),
    ("crabs-model-lr", ("train", "crabs", "--model.learning-rate", "nan", "--out", "new"), ["learning_rate=nan", "finite"]),
    ("sb-iterations", ("train", "soft-barrier", "--iterations", "0", "--out", "new"), ["iterations=0", "an integer >= 1"]),
    ("sb-policy-lr", ("train", "soft-barrier", "--policy-lr", "nan", "--out", "new"), ["policy_lr=nan", "finite"]),
    ("sb-activation", ("train", "soft-barrier", "--policy-activation", "no", "--out", "new"), ["'no'", "allowed: elu"]),
    ("pretrain-steps", ("train", "crabs-pretrain", "--steps", "0", "--out", "new"), ["steps=0", "an integer >= 1"]),
    ("pretrain-lr", ("train", "crabs-pretrain", "--lr", "nan", "--out", "new"), ["lr=nan", "finite"]),
    ("offline-threshold", ("train", "svf-offline", "--threshold-fraction", "2", "--out", "new"), ["=2.0", "[0, 1]"]),
    ("eval-episodes", ("eval", "run", "--episodes", "0"), ["0", "--episodes must be >= 1"]),
    ("eval-gym-episodes", ("eval", "run", "--gym-episodes", "-1"), ["-1", "--gym-episodes >= 0"]),
    ("eval-offline-flag", ("eval", "run", "--threshold-fraction", "0.5"), ["svf run", "for svf-offline runs"]),
    ("sampled-alpha", ("verify", "sampled", "run", "--alpha", "nan"), ["nan", "0 < --alpha <= 1"]),
    ("sampled-samples", ("verify", "sampled", "run", "--samples", "0"), ["got 0", "--samples >= 1"]),
    ("budget-nan", ("verify", "prove", "run", "--budget", "nan"), ["got nan", "finite number of seconds > 0"]),
    ("budget-inf", ("verify", "prove", "run", "--budget", "inf"), ["got inf", "finite number of seconds > 0"]),
    ("prove-alpha", ("verify", "prove", "run", "--alpha", "-3"), ["-3.0", "(0, 1]"]),
    ("kernel-grid", ("verify", "kernel", "pendulum-upright", "--grid", "0", "0"), ["(0, 0)", "sizes >= 3"]),
    ("kernel-grid-length", ("verify", "kernel", "pendulum-upright", "--grid", "11"), ["got 1", "needs 2 sizes"]),
    ("experiment-seeds", ("experiment", "svf-cartpole-ablation", "--seeds", "0"), ["got 0", "--seeds must be >= 1"]),
    ("experiment-epochs", ("experiment", "crabs-fig2", "--epochs", "-1"), ["got -1", "epochs must be positive"]),
    ("reuse-nothing", ("experiment", "svf-table3", "--reuse", "run"), ["run holds no svf-offline run", "leave out --reuse"]),
    ("resume-unsupported", ("experiment", "svf-cartpole-ablation", "--resume"), ["svf-cartpole-ablation", "applies to"]),
    # output paths, checked before any work
    ("out-empty", ("train", "svf", *T[:-1], "", "--overwrite"), ["'.'", "names no new directory ('' and ."]),
    ("out-dot", ("train", "svf", *T[:-1], ".", "--overwrite"), ["'.'", "names no new directory"]),
    ("out-under-file", ("train", "svf", *T[:-1], "afile/run"), ["afile is a file", "not a directory"]),
    ("out-user-dir", ("train", "svf", *T[:-1], "mydata", "--overwrite"), ["mydata is not a barrax run", "replaces only"]),
    ("out-parent-of-runs", ("train", "svf", *T[:-1], "runs", "--overwrite"), ["runs is not a barrax run", "replaces only"]),
    ("out-a-file", ("train", "svf", *T[:-1], "afile", "--overwrite"), ["afile is not a directory", "replaces only"]),
    ("out-exists", ("train", "svf", *T[:-1], "run"), ["run already exists", "pass --overwrite"]),
    ("crabs-out-user-dir", ("train", "crabs", "--out", "mydata", "--overwrite"), ["mydata is not a barrax run", "only"]),
    ("experiment-out-user-dir", ("experiment", "svf-cartpole-ablation", "--out", "mydata", "--overwrite"), ["mydata", "only"]),
    ("refine-out-exists", ("verify", "prove", "run", "--refine", "--out", "runs"), ["runs already exists", "--out"]),
    # missing and corrupt runs
    ("eval-missing", ("eval", "missing"), ["'missing' does not exist"]),
    ("eval-a-file", ("eval", "afile"), ["'afile' is a file", "not a run directory"]),
    ("eval-no-config-fields", ("eval", "bad/cfg_noconfig"), ["cfg_noconfig/config.json:config is corrupt", "lacks the field"]),
    ("eval-config-truncated", ("eval", "bad/cfg_trunc"), ["cfg_trunc/config.json is corrupt"]),
    ("eval-format-2", ("eval", "bad/cfg_format2"), ["format 2", "reads format 1"]),
    ("eval-method", ("eval", "bad/cfg_method"), ["'magic'", "allowed: cpo, crabs"]),
    ("eval-bitflip", ("eval", "bad/ckpt_bitflip"), ["ckpt_bitflip/checkpoint.eqx is corrupt", "sha256"]),
    ("eval-trailing-bytes", ("eval", "bad/ckpt_extra"), ["ckpt_extra/checkpoint.eqx is corrupt", "sha256"]),
    ("eval-checkpoint-missing", ("eval", "bad/ckpt_missing"), ["has no checkpoint.eqx"]),
    ("sampled-no-config-fields", ("verify", "sampled", "bad/cfg_noconfig"), ["cfg_noconfig", "lacks the field"]),
    ("prove-bitflip", ("verify", "prove", "bad/ckpt_bitflip"), ["ckpt_bitflip", "sha256"]),
    ("data-info-missing", ("data", "info", "nothing.hdf5"), ["nothing.hdf5", "no such file"]),
]


def _corrupt(run: Path, root: Path) -> None:
    """Copies of `run` with one defect each, under `root`."""
    record = json.loads((run / "config.json").read_text())
    ckpt = (run / "checkpoint.eqx").read_bytes()
    edits = {
        "cfg_noconfig": lambda d: (d / "config.json").write_text(json.dumps(dict(record, config={}))),
        "cfg_trunc": lambda d: (d / "config.json").write_text((run / "config.json").read_text()[:200]),
        "cfg_format2": lambda d: (d / "config.json").write_text(json.dumps(dict(record, format=2))),
        "cfg_method": lambda d: (d / "config.json").write_text(json.dumps(dict(record, method="magic"))),
        "ckpt_bitflip": lambda d: (d / "checkpoint.eqx").write_bytes(ckpt[:300] + bytes([ckpt[300] ^ 0x40]) + ckpt[301:]),
        "ckpt_extra": lambda d: (d / "checkpoint.eqx").write_bytes(ckpt + bytes(1000)),
        "ckpt_missing": lambda d: (d / "checkpoint.eqx").unlink(),
    }
    for name, edit in edits.items():
        shutil.copytree(run, root / name)
        edit(root / name)


@pytest.fixture(scope="module")
def workspace(tiny_svf_run, tmp_path_factory) -> Path:
    """A working directory with a run, corrupt copies of it, other runs and a user's files."""
    root = tmp_path_factory.mktemp("bad-input")
    shutil.copytree(tiny_svf_run[0], root / "run")
    _corrupt(root / "run", root / "bad")
    (root / "afile").write_text("a user's file\n")
    (root / "mydata").mkdir()
    (root / "mydata" / "notes.txt").write_text("precious\n")
    shutil.copytree(tiny_svf_run[0], root / "runs" / "other-run")
    (root / "runs" / "thesis.tex").write_text("\\documentclass{article}\n")
    return root


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(root.rglob("*"))
    }


def test_the_matrix_holds_at_least_sixty_distinct_bad_inputs():
    assert len(CASES) >= 60 and len({c[0] for c in CASES}) == len(CASES) and len({c[1] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_error_line_exit_2_and_writes_nothing(case, cli, workspace, monkeypatch):
    _, argv, expected = case
    monkeypatch.chdir(workspace)
    before = _snapshot(workspace)
    result = cli(*argv, check=False)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
    assert "Traceback" not in result.stderr + result.stdout
    for text in expected:
        assert text in lines[0], (text, lines[0])
    assert _snapshot(workspace) == before  # nothing written, nothing that existed changed


def test_help_piped_into_a_closed_pipe_is_not_a_traceback(tmp_path):
    import subprocess
    import sys

    cmd = f"{sys.executable} -m barrax.cli train svf --help | head -1"
    proc = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
    assert proc.stdout.strip()
