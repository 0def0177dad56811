"""The figures the README and docs/ show from a command, kept in one place: each is stored in
tests/expected/docs/NAME.txt, made by running the command here, and tests/test_docs_tables.py
checks that every page showing it shows exactly that, and - for the commands quick enough to
run in CI - that the command still prints it. A change that moves a figure fails CI until the
docs follow: run this with --write, read the diff, and update the pages it names.

    python benchmarks/docs_tables.py            # run every quick entry, say which differ
    python benchmarks/docs_tables.py --write    # store what they print now (all, or --only NAME)

Slow entries (a 30-trial ABA run) are stored from the run the docs cite and only checked
against the pages; `--write --only NAME --slow` runs one again.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXPECTED = ROOT / "tests" / "expected" / "docs"


@dataclass(frozen=True)
class Entry:
    name: str
    commands: tuple[str, ...]  # shell lines, run in order in an empty folder
    pages: tuple[str, ...]  # where the figures are shown (paths from the repository's root)
    shown: Callable[[str], str]  # the part of the last command's output that the pages show
    quick: bool = True  # run by the tests (seconds); else only checked against the pages


def lines_matching(pattern: str) -> Callable[[str], str]:
    """The output's lines that match `pattern`, trailing spaces dropped."""
    rx = re.compile(pattern)
    return lambda text: "\n".join(line.rstrip() for line in text.splitlines() if rx.search(line))


def accuracy_lines(text: str) -> str:
    """`capa detect`'s accuracy lines (per frame, and per clip where there are clips)."""
    found = [" ".join(line.split()) for line in text.splitlines() if re.search(r"accuracy on \d+ labelled", line)]
    if not found:
        raise SystemExit(f"no accuracy line in:\n{text[-2000:]}")
    return "\n".join(found)


def adapt_table(text: str) -> str:
    """The rows of `capa adapt`'s summary that docs/adapt.md shows (the run's id and times left out)."""
    keep = (
        "observations (labelled)",
        "accuracy",
        "against the AKB",
        "when the truth",
        "decisions known",
        "tasks learned",
        "purity",
    )
    return "\n".join(
        line.rstrip() for line in text.splitlines() if line.startswith("│") and any(k in line for k in keep)
    )


ENTRIES = (
    Entry(
        "readme-kb",
        (
            "capa kb synth --split train --out train.jsonl",
            "capa kb build train.jsonl",
            "capa kb synth --split stream --sample-seed 1 --out stream.jsonl",
            "capa detect --observations stream.jsonl",
        ),
        ("README.md",),
        accuracy_lines,
    ),
    Entry(
        "readme-kb-activity",
        (
            "capa kb synth --world activity --split train --out train.jsonl",
            "capa kb build train.jsonl",
            "capa kb synth --world activity --split stream --sample-seed 1 --out stream.jsonl",
            "capa detect --observations stream.jsonl",
        ),
        ("README.md",),
        accuracy_lines,
    ),
    Entry(
        "adapt-walkthrough",
        (
            "capa kb synth --split train --out train.jsonl",
            "capa --db adapt.db kb build train.jsonl",
            "capa kb synth --split stream --sample-seed 1 --out stream.jsonl",
            "capa --db adapt.db adapt stream.jsonl",
        ),
        ("docs/adapt.md",),
        adapt_table,
    ),
    Entry(
        "readme-abatest",
        ("capa abatest --learner dqn --condition invsig",),
        ("README.md",),
        lines_matching(r"^[┏┃┡│└]"),
        quick=False,
    ),
)


def run(entry: Entry) -> str:
    """What the entry's pages should show, from running its commands now."""
    with tempfile.TemporaryDirectory(prefix=f"capa-docs-{entry.name}-") as folder:
        env = {**os.environ, "COLUMNS": "100", "NO_COLOR": "1", "TERM": "dumb"}
        env.pop("CAPA_DB", None)
        output = ""
        for line in entry.commands:
            done = subprocess.run(line, shell=True, cwd=folder, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"{entry.name}: `{line}` failed ({done.returncode}):\n{done.stderr[-2000:]}")
            output = done.stdout
        return entry.shown(output)


def stored(entry: Entry) -> str:
    return (EXPECTED / f"{entry.name}.txt").read_text().rstrip("\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="store what the commands print now")
    parser.add_argument("--only", help="one entry by name")
    parser.add_argument("--slow", action="store_true", help="run the slow entries too")
    args = parser.parse_args()
    chosen = [e for e in ENTRIES if (args.only in (None, e.name)) and (e.quick or args.slow)]
    if not chosen:
        raise SystemExit(f"no entry to run (names: {', '.join(e.name for e in ENTRIES)}; slow ones need --slow)")
    differ = 0
    for entry in chosen:
        now = run(entry)
        path = EXPECTED / f"{entry.name}.txt"
        if args.write:
            EXPECTED.mkdir(parents=True, exist_ok=True)
            path.write_text(now + "\n")
            print(f"{entry.name}: stored; the pages that show it: {', '.join(entry.pages)}")
        elif not path.exists() or stored(entry) != now:
            differ += 1
            print(f"{entry.name}: DIFFERS from {path.relative_to(ROOT)}:\n{now}\n")
        else:
            print(f"{entry.name}: as stored")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
