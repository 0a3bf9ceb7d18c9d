"""`barrax train crabs-pretrain` then `barrax verify prove` / `sampled` on the run, and their bad-input errors
(in-process: the `cli` fixture; `tests/test_cli.py` runs the real entry point)."""

import json

import barrax


def test_pretrain_prove_and_sample_a_pendulum_certificate(cli, tmp_path):
    run_dir = tmp_path / "cert"
    cli("train", "crabs-pretrain", "--env", "pendulum-upright", "--steps", "3000", "--out", str(run_dir))
    run = barrax.load(run_dir)
    assert run.method == "crabs-pretrain" and float(run.certificate(run.barrier.s0[None])[0]) > 0
    out = cli("verify", "prove", str(run_dir), "--budget", "300").stdout
    assert out.startswith("PROVED"), out
    record = json.loads((run_dir / "verify" / "proof.json").read_text())
    assert record["result"]["status"] == "PROVED" and record["result"]["unresolved_fraction"] == 0.0
    out = cli("verify", "sampled", str(run_dir), "--samples", "5000", "--episodes", "10").stdout
    assert "validity(0.9)" in out and (run_dir / "verify" / "sampled-alpha0.9.json").is_file()
    # The run's shield keeps a random nominal policy safe on the true dynamics.
    assert json.loads((run_dir / "eval.json").read_text())["shielded_random"]["violations"] == 0


def test_verify_errors_are_one_line_and_nonzero(cli, tmp_path):
    for args, needle in [
        (("verify", "nonsense"), "unknown verify check"),
        (("verify", "prove", str(tmp_path / "missing")), "does not exist"),
        (("verify", "prove", str(tmp_path), "--budget", "-1"), "--budget"),
        (("verify", "sampled", str(tmp_path), "--alpha", "2"), "alpha"),
        (("train", "crabs-pretrain", "--env", "cartpole-balance", "--out", str(tmp_path / "x")), "needs a continuous action box"),
    ]:
        proc = cli(*args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert needle in proc.stderr and proc.stderr.count("\n") == 1, (args, proc.stderr)
