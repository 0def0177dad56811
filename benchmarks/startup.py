"""Start-up: wall time of short `capa` invocations, beside `python -c pass` in the same run.

Each command runs `--repeat` times as a fresh process; the table gives the median, the time
above the bare interpreter, and the goal (issue 12, a quiet 2-core machine): `--help` and an
argument error within 0.3 s, `detect --keywords` on a small KB within 0.6 s. The last row is
`detect` with words no earlier run has seen (the lemma memo cleared before each run). On a busy machine
compare the ratios, not the seconds.

Python's bytecode cache is on for the commands, as it is for a user (an installed package is
compiled at install; an editable one at its first import): with PYTHONDONTWRITEBYTECODE set, as
some sandboxes and CI images set it, every run compiles capa's own modules from source again,
which here added about 0.25 s to `detect`. Each command runs once untimed first.

With `--large` it also times `detect --keywords` on latency.py's KB of 1 000 tasks x 100 000
words once its counts snapshot exists (goal 0.7 s).

    python benchmarks/startup.py [--repeat 7] [--large]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOALS = {"--help": 0.3, "argument error": 0.3, "detect --keywords": 0.6, "detect, 1 000 x 100 000": 0.7}


def timed(argv: list[str], repeat: int, before=None) -> float:
    times = []
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # the bytecode cache written
    for _ in range(repeat):
        if before is not None:
            before()
        start = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def timed_large(capa: str, tmp: Path, repeat: int) -> float:
    """`detect --keywords` on latency.py's 1 000 x 100 000 KB, after a first detect has
    persisted its counts snapshot (as any later process finds it)."""
    import numpy as np

    sys.path.insert(0, str(Path(__file__).parent))
    from latency import make_kb, write_kb

    # As latency.py's: 1.7 M nonzero counts.
    names, words, rows, cols, counts = make_kb(np.random.default_rng(0), 1000, 100_000, 2000)
    url = f"sqlite:///{tmp / 'large.db'}"
    write_kb(url, names, words, rows, cols, counts).close()
    argv = [capa, "--db", url, "detect", "--keywords", "w1, w20, w300, w4000", "--no-record"]
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # the snapshot
    return timed(argv, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument(
        "--large", action="store_true", help="also time detect on a KB of 1 000 x 100 000 words (its snapshot made)"
    )
    args = ap.parse_args()
    capa = shutil.which("capa") or sys.exit("capa is not installed in this environment (pip install -e .)")
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        os.environ["CAPA_CACHE_DIR"] = str(cache)  # the lemma memo starts empty, as on a new machine
        os.environ.pop("PYTHONDONTWRITEBYTECODE", None)  # as a user's Python runs (see above)
        db = f"sqlite:///{Path(tmp) / 'capa.db'}"
        train = Path(tmp) / "train.jsonl"
        train.write_text(
            "".join(
                json.dumps({"task": t, "keywords": w}) + "\n"
                for t, w in [("drinking", ["cup", "coffee", "chair"]), ("walking", ["street", "shoes", "person"])]
            )
        )
        subprocess.run(
            [capa, "--db", db, "kb", "build", str(train), "--no-policy"],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        cases = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "--version": [capa, "--version"],
            "--help": [capa, "--help"],
            "argument error": [capa, "abatest", "--trials", "nan"],
            "detect --keywords": [capa, "--db", db, "detect", "--keywords", "cup, chair", "--no-record"],
        }
        results = {name: timed(argv, args.repeat) for name, argv in cases.items()}
        # A word no process has lemmatised before: simplemma's dictionary loads (about 0.25 s).
        results["detect, unseen words"] = timed(
            cases["detect --keywords"][:-2] + ["mugs, stools", "--no-record"],
            args.repeat,
            before=lambda: shutil.rmtree(cache, ignore_errors=True),
        )
        if args.large:
            results["detect, 1 000 x 100 000"] = timed_large(capa, Path(tmp), args.repeat)
    base = results["python -c pass"]
    print(f"{'command':<20} {'median s':>9} {'above python':>13} {'goal s':>7}")
    for name, seconds in results.items():
        goal = GOALS.get(name)
        print(f"{name:<20} {seconds:9.3f} {seconds - base:13.3f} {goal if goal else '':>7}")


if __name__ == "__main__":
    main()
