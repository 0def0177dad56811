"""`capa detect` as one call: what it looks at (frames, keywords or JSONL lines) turned into
observations, scored, logged, and judged against labels where the lines carry them."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from capa.core.errors import CapaError, InputError, shown
from capa.kb.base import KnowledgeBase
from capa.kb.queries import task_names
from capa.kb.records import ObservationRecord
from capa.novelty.clips import Segment, per_frame, segments
from capa.novelty.evaluate import accuracy, truth_of
from capa.novelty.methods import Method
from capa.services import detection
from capa.services.jsonl import check_paths, read_lines

if TYPE_CHECKING:  # OpenCV loads only when there are frames to look at
    from capa.perception.pipeline import PerceptionConfig

Warn = Callable[[str], None]


@dataclass(frozen=True)
class Inputs:
    """Exactly one of: image or video files, a keyword list, a JSONL file of observations."""

    media: list[Path] | None = None
    keywords: str | None = None
    observations: Path | None = None

    def check(self) -> Inputs:
        if sum(x is not None and x != [] for x in (self.media, self.keywords, self.observations)) != 1:
            raise InputError("give exactly one of: image or video files, --keywords, or --observations")
        lines = [str(m) for m in self.media or [] if Path(m).suffix.lower() in (".jsonl", ".ndjson", ".json")]
        if lines:  # a keyword file given where frames go: say what reads it
            raise InputError(
                f"{shown(lines[0])} holds observation lines, not frames: "
                f"`capa detect --observations {shown(lines[0])}` reads it"
            )
        return self


@dataclass(frozen=True)
class Outcome:
    found: detection.Detections
    raws: list[dict | None]  # per observation: its JSONL line, or where its frame came from
    summary: dict  # accuracy against the labels the lines carry (empty without labels)
    segments: list[Segment] = field(default_factory=list)  # per clip, one verdict per task in it
    clip_summary: dict = field(default_factory=dict)  # accuracy with each frame judged by its segment


def run(
    kb: KnowledgeBase,
    inputs: Inputs,
    method: Method,
    *,
    known: float | None = None,
    similar: float | None = None,
    record: bool = True,
    strict: bool = False,
    perception: PerceptionConfig | None = None,
    clip_field: str | None = "clip",
    alone: bool = False,
    warn: Warn = lambda message: None,
) -> Outcome:
    """Detect on `inputs`; `perception` is needed for media only. Observations that share
    `clip_field` (a JSONL field; for media, the video they came from) are also decided per clip.
    `alone`: each observation judged by itself, never pooled with others of the batch."""
    inputs.check()
    with kb.begin() as conn:  # before any model call: minutes of perception, then "no tasks", helps nobody
        known_tasks = set(task_names(conn))
    if not known_tasks:
        raise CapaError("the knowledge base has no tasks yet; build it first (capa kb build FILE.jsonl)")
    method, choice = detection.resolve(kb, method, known, similar)
    if alone:  # after resolving: the KB's own fit, with its pooling turned off
        method = method.alone()
    records, raws = _observations(inputs, perception, strict, warn)
    found = detection.detect(kb, method, [list(r.keywords) for r in records], choice)
    if record and kb.read_only:
        warn("the knowledge base can only be read here: these detections are not logged in it")
    elif record:
        detection.record(kb, records, found)
    truths = [truth_of(r, known_tasks) if r else None for r in raws]
    clip_of = [_clip(raw, clip_field, inputs) for raw in raws]
    segs = segments(
        found.matrix, found.batch, found.scores, found.results, found.method.params, clip_of, choice.thresholds
    )
    clip_summary = accuracy(per_frame(segs, len(raws)), truths) if segs else {}
    return Outcome(found, raws, accuracy(found.results, truths), segs, clip_summary)


def _clip(raw: dict | None, clip_field: str | None, inputs: Inputs) -> str | None:
    if raw is None or clip_field is None:
        return None
    value = raw.get("source") if inputs.media else raw.get(clip_field)
    return None if value is None else str(value)


def _observations(
    inputs: Inputs, perception: PerceptionConfig | None, strict: bool, warn: Warn
) -> tuple[list[ObservationRecord], list[dict | None]]:
    records: list[ObservationRecord] = []
    raws: list[dict | None] = []
    if inputs.media:
        from capa.perception.pipeline import perceive_paths

        assert perception is not None, "media need a perception config"
        for seen in perceive_paths(inputs.media, perception, strict=strict, warn=warn):
            record = seen.record(perception)
            if record is None:
                warn(f"{seen.frame.source} frame {seen.frame.index}: no keywords left after normalisation")
                continue
            records.append(record)
            raws.append({"source": str(seen.frame.source), "frame": seen.frame.index})
        if not records:
            raise InputError("no keyframe gave keywords to detect on")
    elif inputs.keywords is not None:
        words = detection.parse_keyword_list(inputs.keywords)
        records.append(ObservationRecord(keywords=Counter(words), source="--keywords"))
        raws.append(None)
    else:
        assert inputs.observations is not None  # Inputs.check
        check_paths([inputs.observations])
        for line in read_lines(
            [inputs.observations],
            need_task=False,
            strict=strict,
            on_bad=lambda message: warn(f"skipped {message}"),
            on_warn=warn,
        ):
            records.append(line.record)
            raws.append(line.raw)
        if not records:
            raise InputError(f"{inputs.observations} has no valid observation lines")
    return records, raws
