"""No figure in two places: every README / docs figure that a command prints is stored once
(tests/expected/docs, written by `python benchmarks/docs_tables.py --write`); each page that
shows it must show exactly that, and the quick commands must still print it."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import docs_tables  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BY_NAME = {e.name: e for e in docs_tables.ENTRIES}


def flat(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("name", sorted(BY_NAME))
def test_every_page_shows_the_stored_figures(name):
    entry = BY_NAME[name]
    for page in entry.pages:
        text = (ROOT / page).read_text()
        missing = [line for line in docs_tables.stored(entry).splitlines() if flat(line) not in flat(text)]
        assert not missing, f"{page} does not show {name}'s {missing} (benchmarks/docs_tables.py stores them)"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(n for n, e in BY_NAME.items() if e.quick))
def test_the_command_still_prints_the_stored_figures(name):
    entry = BY_NAME[name]
    assert docs_tables.run(entry) == docs_tables.stored(entry), (
        f"{name}'s figures moved: `python benchmarks/docs_tables.py --write --only {name}`, then update "
        f"{', '.join(entry.pages)}"
    )
