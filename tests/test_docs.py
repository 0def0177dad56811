"""The README and docs/ as a newcomer reads them: every link resolves, and the one table the
README shows from a run agrees with the docs page that holds the run."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_relative_link_in_the_readme_and_docs_resolves():
    broken = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not broken, broken


def test_the_readme_is_a_quick_start():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200


def test_the_readme_first_table_is_the_run_docs_reproduction_holds():
    """README command 1 (ddqn, invsig, 30 trials) against docs/reproduction.md's row for it."""
    readme = (ROOT / "README.md").read_text()
    shown = {m[0]: (m[1], m[2]) for m in re.findall(r"│ (A1|B|A2) +│ (\d+/30) +│ +([\d.]+) │", readme)}
    assert set(shown) == {"A1", "B", "A2"}
    row = next(
        line
        for line in (ROOT / "docs" / "reproduction.md").read_text().splitlines()
        if line.startswith("| ddqn | invsig |")
    )
    cells = [c.strip() for c in row.strip("|").split("|")][2:5]
    for phase, cell in zip(("A1", "B", "A2"), cells):
        reached, median = re.match(r"(\d+/30), ([\d.]+)", cell).groups()
        assert shown[phase][0] == reached and abs(float(shown[phase][1]) - float(median)) <= 0.5, phase
