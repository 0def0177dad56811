"""`capa kb build`: isolated learning of the AKB from labelled observations.

Lines are stored and counted in batches, one transaction each; an observation already
stored (same content) is skipped, so building the same input twice counts nothing twice and
a build killed halfway is completed by running it again.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.queries import task_names
from capa.kb.responses import ensure_sets
from capa.kb.store import (
    BatchResult,
    add_observations,
    count_observations,
    pending_observation_count,
    pending_observation_ids,
)
from capa.services.jsonl import check_paths, read_lines

if TYPE_CHECKING:
    from capa.kb.records import ObservationRecord

BATCH = 5_000
INGESTED_KINDS = ("ingest",)

Progress = Callable[[int], None]  # advance by n lines / observations


@dataclass
class BuildReport:
    lines: int = 0
    bad_lines: int = 0
    totals: BatchResult = field(default_factory=BatchResult)
    seconds: float = 0.0
    tasks: int = 0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k not in ("totals", "problems")}
        out.update(asdict(self.totals))
        out["increments_per_second"] = self.totals.increments / self.seconds if self.seconds else None
        out["problems"] = self.problems
        return out


def build_from_jsonl(
    kb: KnowledgeBase,
    paths: list[Path],
    *,
    strict: bool = False,
    on_bad: Callable[[str], None] = lambda msg: None,
    progress: Progress = lambda n: None,
    on_warn: Callable[[str], None] = lambda msg: None,
) -> BuildReport:
    check_paths(paths)
    report = BuildReport()

    def bad(message: str) -> None:
        report.bad_lines += 1
        if len(report.problems) < 100:
            report.problems.append(message)
        on_bad(message)

    if strict:  # a bad line anywhere stops the build before anything is written
        for _ in read_lines(paths, need_task=True, strict=True, on_bad=bad):
            pass
    start = time.perf_counter()
    batch = []
    for line in read_lines(paths, need_task=True, strict=strict, on_bad=bad, on_warn=on_warn):
        batch.append(line.record)
        report.lines += 1
        if len(batch) >= BATCH:
            _write(kb, batch, report, progress)
            batch = []
    if batch:
        _write(kb, batch, report, progress)
    report.seconds = time.perf_counter() - start
    if report.lines == 0:
        raise InputError("no valid observation lines in the input; nothing was built")
    report.tasks = _task_count(kb)
    return report


def _write(kb: KnowledgeBase, batch: list[ObservationRecord], report: BuildReport, progress: Progress) -> None:
    with kb.begin() as conn:
        result, _ = add_observations(conn, batch, "jsonl", count=True)
        ensure_sets(conn)  # a new task gets its response set in the same transaction
    report.totals += result
    progress(len(batch))


def build_from_observations(kb: KnowledgeBase, *, progress: Progress = lambda n: None) -> BuildReport:
    """Count the labelled observations that `capa ingest` stored and no build has counted."""
    report = BuildReport()
    start = time.perf_counter()
    with kb.begin() as conn:
        pending = pending_observation_ids(conn, INGESTED_KINDS)
    for i in range(0, len(pending), BATCH):
        part = pending[i : i + BATCH]
        with kb.begin() as conn:
            report.totals += count_observations(conn, part)
            ensure_sets(conn)
        progress(len(part))
    report.lines = len(pending)
    report.seconds = time.perf_counter() - start
    report.tasks = _task_count(kb)
    return report


def pending_count(kb: KnowledgeBase) -> int:
    with kb.begin() as conn:
        return pending_observation_count(conn, INGESTED_KINDS)


def _task_count(kb: KnowledgeBase) -> int:
    with kb.begin() as conn:
        return len(task_names(conn))
