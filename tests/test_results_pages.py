"""The docs' results pages (`scripts/results_pages.py`): the committed `docs/results/` is exactly what the committed
reports under `results/` give, and the generator's pages on a tiny synthetic report."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def pages():
    spec = importlib.util.spec_from_file_location("results_pages", ROOT / "scripts" / "results_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_pages_are_what_the_committed_reports_give(pages, capsys):
    # Fails if a page under docs/results/ was edited by hand, a report under results/ was added or changed without
    # running `python scripts/results_pages.py`, or a page is missing from mkdocs.yml's nav; stderr names the files.
    code = pages.main(["--check"])
    assert code == 0, capsys.readouterr().err


PROVENANCE = {
    "barrax_version": "0.1.0",
    "jax_version": "0.10.2",
    "python": "3.11.7",
    "git": {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": False},
    "command": "barrax experiment verify-table --preset quick --out /tmp/r",
    "hardware": {
        "machine": "x86_64",
        "cpu_model": "Some CPU",
        "cpu_count": 2,
        "cpus_usable": 1,
        "memory_total_bytes": 8 * 2**30,
        "jax_backend": "cpu",
        "jax_devices": ["cpu"],
    },
    "started": "2026-01-02T03:04:05+00:00",
    "finished": "2026-01-02T03:24:05+00:00",
    "wall_time_s": 1200.0,
}


def synthetic(root: Path) -> Path:
    d = root / "results" / "verify-table-quick"
    (d / "figures").mkdir(parents=True)
    (d / "figures" / "kernel.png").write_bytes(b"\x89PNG not really")
    (d / "runs" / "a").mkdir(parents=True)  # a report's runs/ is never copied into the docs
    (d / "runs" / "a" / "x.png").write_bytes(b"run figure")
    (d / "report.md").write_text(
        "# How good? (`verify-table`, preset `quick`)\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n"
        "![kernel](figures/kernel.png)\n\nThe [first run](runs/a/report.md); [paper](https://example.org/p).\n"
    )
    (d / "results.json").write_text(json.dumps({"preset": "quick", "results": {}, "provenance": PROVENANCE}))
    (root / "mkdocs.yml").write_text("nav:\n  - Results:\n      - results/index.md\n      - results/verify-table-quick.md\n")
    return d


def test_a_report_becomes_a_page_with_its_provenance_and_figures_and_is_indexed(pages, tmp_path, capsys):
    synthetic(tmp_path)
    assert pages.main(["--root", str(tmp_path)]) == 0
    out = tmp_path / "docs" / "results"
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == ["figures/verify-table-quick/kernel.png", "index.md", "verify-table-quick.md"]
    assert (out / "figures/verify-table-quick/kernel.png").read_bytes() == b"\x89PNG not really"

    page = (out / "verify-table-quick.md").read_text()
    assert page.startswith("# How good? (`verify-table`, preset `quick`)\n\n- **Experiment**: `verify-table`, preset `quick`\n")
    assert "- **Command**: `barrax experiment verify-table --preset quick --out /tmp/r`\n" in page
    assert "- **Commit**: `0123456789abcdef0123456789abcdef01234567` (clean tree)\n" in page
    assert "- **Hardware**: x86_64, Some CPU, 1 of 2 logical CPUs usable, 8.0 GiB RAM, JAX backend cpu\n" in page
    assert "- **Date**: 2026-01-02T03:04:05+00:00 to 2026-01-02T03:24:05+00:00 (UTC)\n" in page
    assert "- **Wall time**: 1,200 s (20.0 min)\n" in page
    assert "(`runs/`) are not committed" in page
    assert "| 1 | 2 |" in page and page.count("# ") == 1  # the report's body, its title once
    assert "![kernel](figures/verify-table-quick/kernel.png)" in page  # rewritten to the copy
    assert "The first run (`runs/a/report.md`, not committed);" in page  # no broken link in the site
    assert "[paper](https://example.org/p)" in page

    index = (out / "index.md").read_text()
    row = "| `verify-table` | `quick` | [verify-table-quick](verify-table-quick.md) | `0123456789` | 2026-01-02 |"
    assert row in index
    no_report = index.split("No committed report yet: ")[1]
    assert "`svf-cartpole-ablation`" in no_report and "`verify-table`" not in no_report

    # deterministic: --check agrees with what was just written; a hand edit or a changed report is named
    capsys.readouterr()
    assert pages.main(["--root", str(tmp_path), "--check"]) == 0
    (out / "verify-table-quick.md").write_text(page.replace("| 1 | 2 |", "| 1 | 3 |"))
    assert pages.main(["--root", str(tmp_path), "--check"]) == 1
    assert "docs/results/verify-table-quick.md differs" in capsys.readouterr().err
    assert pages.main(["--root", str(tmp_path)]) == 0 and (out / "verify-table-quick.md").read_text() == page


def test_a_report_linking_a_missing_figure_or_misnamed_is_an_error(pages, tmp_path, capsys):
    d = synthetic(tmp_path)
    (d / "figures" / "kernel.png").unlink()
    assert pages.main(["--root", str(tmp_path)]) == 2
    assert "links figures/kernel.png, which is not in its figures/" in capsys.readouterr().err
    d.rename(d.with_name("verify-table-fast"))
    assert pages.main(["--root", str(tmp_path), "--check"]) == 2
    assert "results/verify-table-fast: not <experiment>-<preset>" in capsys.readouterr().err
