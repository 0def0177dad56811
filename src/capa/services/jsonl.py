"""Reading observation lines: one JSON object a line, each problem named by file and line."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from capa.core.errors import InputError, shown
from capa.core.limits import MAX_COUNT
from capa.kb.incoming import ObservationLine, one_line
from capa.kb.names import task_name
from capa.kb.records import ObservationRecord, keyword_counts

if TYPE_CHECKING:
    from typing import Any

log = logging.getLogger(__name__)
# One observation a line: a task's whole vocabulary with counts fits many times over (100 000
# words ~ 2 MB). A longer line is not an observation, and normalising it would take minutes.
MAX_LINE_CHARS = 8 * 2**20


@dataclass(frozen=True)
class Line:
    where: str  # "file:line"
    raw: dict
    record: ObservationRecord
    zero_counts: tuple[str, ...] = ()  # {"cup": 0}: ignored, an observation of nothing


def loads(text: str, where: str) -> Any:
    """One JSON value, or an InputError naming `where` ("file:line")."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{where}: not valid JSON ({err.msg})") from None
    except RecursionError:
        raise InputError(f"{where}: JSON nested too deeply") from None


def parse_line(text: str, where: str, *, need_task: bool, strict: bool = False) -> Line:
    raw = loads(text, where)
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected a JSON object")
    try:
        line = ObservationLine.model_validate(raw)
    except ValidationError as err:
        raise InputError(f"{where}: {one_line(err)}") from None
    # A count of 0 says the word was not seen: it must not make a task, nor a task of N = 0.
    zero = line.zero_counts
    if zero and strict:
        raise InputError(f"{where}: keyword count 0 for {', '.join(zero[:5])} (a word seen 0 times is not observed)")
    if need_task and line.task is None:
        raise InputError(f"{where}: no 'task' label; the knowledge base learns from labelled lines")
    try:
        counts = keyword_counts(line.observed())
    except (InputError, ValueError) as err:
        raise InputError(f"{where}: {err}") from None
    if not counts:
        raise InputError(f"{where}: no keywords left after normalisation (empty, or only stop words)")
    if max(counts.values()) > MAX_COUNT:  # phrases that normalise to one word add up
        raise InputError(f"{where}: a keyword's count passes 2**53")
    record = ObservationRecord(
        keywords=counts,
        label=task_name(line.task.strip(), where) if line.task else None,
        source=line.source,
        frame_index=line.frame,
        frame_time=line.time,
        description=line.description,
    )
    return Line(where, raw, record, zero)


def read_lines(
    paths: list[Path],
    *,
    need_task: bool,
    strict: bool,
    on_bad: Callable[[str], None],
    on_warn: Callable[[str], None] = lambda message: None,
) -> Iterator[Line]:
    """Valid lines of `paths` in order; a bad one goes to `on_bad` (or raises, if strict), a kept
    one with something ignored to `on_warn`."""
    for path in paths:
        try:
            handle = path.open("r", encoding="utf-8-sig")  # a BOM some editors write is not JSON
        except OSError as err:
            raise InputError(f"cannot read {shown(path)}: {err.strerror}") from None
        with handle:
            try:
                for number, text in enumerate(handle, start=1):
                    if not text.strip():
                        continue
                    try:
                        if len(text) > MAX_LINE_CHARS:  # before JSON: parsing it would take minutes
                            raise InputError(
                                f"{shown(path)}:{number}: a line of {len(text)} characters "
                                f"(at most {MAX_LINE_CHARS}); one observation per line"
                            )
                        line = parse_line(text, f"{path}:{number}", need_task=need_task, strict=strict)
                    except InputError as err:
                        if strict:
                            raise
                        on_bad(str(err))
                        continue
                    if line.zero_counts:
                        on_warn(f"{line.where}: ignored keywords with count 0: {', '.join(line.zero_counts[:5])}")
                    yield line
            except UnicodeDecodeError:
                raise InputError(f"{path}: not UTF-8 text; expected JSON lines") from None


def check_paths(paths: list[Path]) -> list[Path]:
    missing = [shown(p) for p in paths if not p.exists()]
    if missing:
        raise InputError(f"no such file: {', '.join(missing)}")
    other = [shown(p) for p in paths if not p.is_file()]
    if other:  # a FIFO nobody writes would hang the run, a device never end
        raise InputError(f"not a regular file: {', '.join(other)}")
    return paths
