"""Ingest throughput against a local model server that answers after 200 ms.

Runs `capa ingest`'s service over the same seeded clips twice in one run, at concurrency 1
and 8 (a fresh database each time), against `fake_ollama` speaking Ollama's wire format on
127.0.0.1, in a process of its own. Prints keyframes per second and the ratio. Goal: >= 6x at 8.

    python benchmarks/ingest.py [--clips 12] [--delay 0.2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from fake_ollama import served  # noqa: E402

from capa.kb.base import KnowledgeBase  # noqa: E402
from capa.perception import backends  # noqa: E402
from capa.perception.backends.base import Prompts  # noqa: E402
from capa.perception.pipeline import PerceptionConfig  # noqa: E402
from capa.services.ingest import ingest  # noqa: E402
from capa.synth_video import write_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=6, help="clips per task (4 tasks)")
    ap.add_argument("--delay", type=float, default=0.2)
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 8])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, served(args.delay) as url:
        videos = Path(tmp) / "videos"
        write_dataset(videos, tasks=4, clips=args.clips, seed=0)
        rates = {}
        for level in args.levels:
            config = PerceptionConfig(
                vision=backends.resolve("vision", "ollama", url, "llava:7b"),
                text=backends.resolve("text", "ollama", url, "deepseek-r1:7b"),
                prompts=Prompts.load(), concurrency=level)
            with KnowledgeBase(f"sqlite:///{Path(tmp) / f'c{level}.db'}") as kb:
                report = ingest(kb, [videos], config)
            rates[level] = report.frames / report.seconds
            print(f"concurrency {level}: {report.count('done')} clips, {report.frames} keyframes"
                  f" ({2 * report.frames} requests of {args.delay * 1000:.0f} ms) in {report.seconds:.2f} s"
                  f" = {rates[level]:.2f} keyframes/s")
        low, high = min(args.levels), max(args.levels)
        if low == high:
            return
        ratio = rates[high] / rates[low]
        print(f"concurrency {high} vs {low}: {ratio:.1f}x   goal >= 6x: {'met' if ratio >= 6 else 'MISSED'}")


if __name__ == "__main__":
    main()
