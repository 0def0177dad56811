"""What `capa adapt` adapts over: a stream of observations, from keyword JSONL, from videos and
images through perception, or from what `capa ingest` stored; each with the digests that make a
rerun over the same stream (or over one that grew) go on from where the last run stopped."""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, cast

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.records import ObservationRecord
from capa.kb.store import add_observations
from capa.novelty.core import KNOWN, SIMILAR, UNFAMILIAR
from capa.services.jsonl import check_paths, read_lines

if TYPE_CHECKING:
    from sqlalchemy import Connection

    from capa.perception.pipeline import PerceptionConfig


@dataclass(frozen=True)
class Item:
    """One observation of the stream, with what feedback knows about it."""

    keywords: Counter
    label: str | None
    kind: str | None  # the stream's ground truth, if it has one
    similar_to: str | None
    record: ObservationRecord | Stored  # what is stored for it (already, for ingested ones)

    def identity(self) -> str:
        if isinstance(self.record, Stored):
            return f"observation:{self.record.id}"
        return self.record.identity("adapt")


@dataclass(frozen=True)
class Stream:
    """What `run` adapts over: the observations in order, and what identifies them."""

    source: str
    items: list[Item]
    legacy: str | None = None  # how earlier capa named the whole stream: a run it stored still resumes

    @cached_property
    def digests(self) -> list[str]:
        """digests[k] names the stream's first k observations: a chain of their identities, so a
        stream that grew (a log appended to, more ingested) starts with the digests of what it was."""
        chain = [hashlib.sha256(b"capa-stream-1").hexdigest()]
        for item in self.items:
            chain.append(hashlib.sha256(f"{chain[-1]}\x1f{item.identity()}".encode()).hexdigest())
        return chain

    @property
    def digest(self) -> str:
        return self.digests[-1]

    def names(self) -> dict[str, int]:
        """Every digest a run over this stream, or over a beginning of it, may be stored under ->
        how many of its observations that run covers."""
        known = {d: k for k, d in enumerate(self.digests) if k}
        if self.legacy is not None:
            known[self.legacy] = len(self.items)
        return known


def from_jsonl(path: Path) -> Stream:
    """Keyword JSONL; the whole file is checked before anything is done."""
    check_paths([path])
    items = []
    for line in read_lines([path], need_task=False, strict=True, on_bad=lambda m: None):
        kind = line.raw.get("kind")
        items.append(
            Item(
                line.record.keywords,
                line.record.label,
                kind if kind in (KNOWN, SIMILAR, UNFAMILIAR) else None,
                line.raw.get("similar_to"),
                line.record,
            )
        )
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return Stream(str(path), items, digest.hexdigest())


def from_media(paths: list[Path], config: PerceptionConfig, warn: Callable[[str], None] = lambda m: None) -> Stream:
    """Videos and images through perception, one observation per keyframe, files in sorted
    order; a file under a folder given as `videos/<task>/<clip>` is labelled <task>, as
    `capa ingest` labels it."""
    from capa.perception.frames import file_hash, walk
    from capa.perception.pipeline import perceive_paths
    from capa.services.ingest import Labelling

    roots = {}
    for root in paths:
        for f in walk([root]):
            roots[str(f)] = root
    items = []
    for seen in perceive_paths(paths, config, warn=warn):
        path = Path(seen.frame.source)
        label = Labelling().label(path, roots.get(str(path), path))
        record = seen.record(config, label=label)
        if record is None:
            warn(f"{path} frame {seen.frame.index}: no keywords left after normalisation")
            continue
        items.append(Item(record.keywords, label, None, None, record))
    if not items:
        raise InputError("no keyframe gave keywords to adapt on")
    digest = hashlib.sha256(config.fingerprint().encode())
    for name in sorted(roots):
        digest.update(f"{name}\x1f{file_hash(Path(name))}".encode())
    return Stream(" ".join(map(str, paths)), items, digest.hexdigest())


def from_observations(kb: KnowledgeBase) -> Stream:
    """The observations `capa ingest` stored, in the order they were stored; labels as stored."""
    from capa.kb.queries import observations_of_kind

    rows = []
    with kb.begin() as conn:
        rows = observations_of_kind(conn, "ingest")
    if not rows:
        raise InputError("no ingested observations in the KB; `capa ingest videos/` stores some")
    items = [Item(Counter(words), label, None, None, Stored(oid)) for oid, label, words in rows]
    digest = hashlib.sha256(("ingest:" + ",".join(str(oid) for oid, _, _ in rows)).encode()).hexdigest()
    return Stream("ingested observations", items, digest)


def open_stream(
    kb: KnowledgeBase,
    sources: Sequence[Path],
    ingested: bool,
    perception: Callable[[], PerceptionConfig],
    announce: Callable[[PerceptionConfig], None] = lambda config: None,
    warn: Callable[[str], None] = lambda m: None,
) -> Stream:
    """What `capa adapt SOURCES` reads: one JSONL file, videos and images (described through
    `perception()`, set up only then), or the observations `capa ingest` stored."""
    if bool(sources) == ingested:
        raise InputError(
            "give a JSONL stream, videos or images, or --from-observations (one of them); "
            "--list and --report N show stored runs"
        )
    if ingested:
        return from_observations(kb)
    if len(sources) == 1 and sources[0].suffix.lower() in (".jsonl", ".json", ".ndjson"):
        return from_jsonl(sources[0])
    missing = [str(p) for p in sources if not p.exists()]
    if missing:  # before the models are set up: a typo is said at once, alone
        raise InputError(f"no such file or folder: {', '.join(missing)}")
    config = perception()
    announce(config)
    return from_media(list(sources), config, warn=warn)


@dataclass(frozen=True)
class Stored:
    """An observation already in the KB (adapting over ingested ones stores nothing new)."""

    id: int


def stored_together(conn: Connection, items: Sequence[Item]) -> list[Item]:
    """A group's new observations stored in one insert (ids in the group's order, as one insert
    each would give them), so each step of the group only reads its id."""
    fresh = [item.record for item in items if not isinstance(item.record, Stored)]
    if len(fresh) < 2:
        return list(items)
    _, ids = add_observations(conn, fresh, "adapt", count=False)
    given = iter(ids)
    return [
        item if isinstance(item.record, Stored) else replace(item, record=Stored(cast(int, next(given))))
        for item in items
    ]
