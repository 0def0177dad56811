"""Reading observation lines: one JSON object a line, each problem named by file and line."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from capa.errors import InputError
from capa.kb.records import ObservationRecord, keyword_counts

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Line:
    where: str  # "file:line"
    raw: dict
    record: ObservationRecord


def parse_line(text: str, where: str, *, need_task: bool) -> Line:
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{where}: not valid JSON ({err.msg})") from None
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected a JSON object")
    keywords = raw.get("keywords")
    if isinstance(keywords, dict):
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in keywords.values()):
            raise InputError(f"{where}: keyword counts must be whole numbers >= 0")
    elif not (isinstance(keywords, list) and all(isinstance(k, str) for k in keywords)):
        raise InputError(f"{where}: 'keywords' must be a list of strings or a {{word: count}} object")
    task = raw.get("task")
    if task is not None and (not isinstance(task, str) or not task.strip()):
        raise InputError(f"{where}: 'task' must be a non-empty string")
    if need_task and task is None:
        raise InputError(f"{where}: no 'task' label; the knowledge base learns from labelled lines")
    frame, time = raw.get("frame"), raw.get("time")
    if frame is not None and (not isinstance(frame, int) or isinstance(frame, bool)):
        raise InputError(f"{where}: 'frame' must be a whole number")
    if time is not None and not isinstance(time, (int, float)):
        raise InputError(f"{where}: 'time' must be a number of seconds")
    counts = keyword_counts(keywords)
    if not counts:
        raise InputError(f"{where}: no keywords left after normalisation (empty, or only stop words)")
    source = raw.get("source")
    record = ObservationRecord(
        keywords=counts,
        label=task.strip() if task else None,
        source=str(source) if source is not None else None,
        frame_index=frame,
        frame_time=float(time) if time is not None else None,
        description=raw.get("description") if isinstance(raw.get("description"), str) else None,
    )
    return Line(where, raw, record)


def read_lines(
    paths: list[Path],
    *,
    need_task: bool,
    strict: bool,
    on_bad: Callable[[str], None],
) -> Iterator[Line]:
    """Valid lines of `paths` in order; a bad one goes to `on_bad` (or raises, if strict)."""
    for path in paths:
        try:
            handle = path.open("r", encoding="utf-8")
        except OSError as err:
            raise InputError(f"cannot read {path}: {err.strerror}") from None
        with handle:
            try:
                for number, text in enumerate(handle, start=1):
                    if not text.strip():
                        continue
                    try:
                        yield parse_line(text, f"{path}:{number}", need_task=need_task)
                    except InputError as err:
                        if strict:
                            raise
                        on_bad(str(err))
            except UnicodeDecodeError:
                raise InputError(f"{path}: not UTF-8 text; expected JSON lines") from None


def check_paths(paths: list[Path]) -> list[Path]:
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise InputError(f"no such file: {', '.join(missing)}")
    return paths
