"""The README is the front door: at most 150 lines, and every headline number it shows is in the generated results
page it links to (which `tests/test_results_pages.py` checks against the committed report)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
NUMBER = re.compile(r"\d[\d,]*\.\d+|\d{1,3}(?:,\d{3})+")  # decimals and thousands: the measured figures


def headlines() -> list[tuple[str, Path]]:
    """(text, page) of each results link in the methods table."""
    section = README[README.index("## Methods") : README.index("## CLI")]
    table = "\n".join(line for line in section.splitlines() if line.startswith("|"))
    return [(text, ROOT / page) for text, page in re.findall(r"\[([^\]]+)\]\((docs/results/[^)]+\.md)\)", table)]


def test_readme_is_short():
    assert len(README.splitlines()) <= 150


def test_every_headline_number_is_in_its_results_page():
    found = headlines()
    assert found, "the methods table links no results page"
    for text, page in found:
        rows = "\n".join(line for line in page.read_text().splitlines() if line.startswith("|") or line.startswith("-"))
        numbers = NUMBER.findall(text)
        assert numbers, f"headline {text!r} shows no measured number"
        for n in numbers:
            assert re.search(rf"(?<![\d.]){re.escape(n)}(?![\d])", rows), f"{n} of {text!r} is not in {page.name}'s tables"


def test_readme_links_exist():
    for target in re.findall(r"\]\(((?:docs|results)/[^)#]+)", README):
        assert (ROOT / target).exists(), target
