"""A run of `capa adapt`: which run a stream continues, and the loop over its observations.

A stream is named by the chained digests of its observations (`Stream.digests`), so a rerun
over the same stream, or over one that grew, finds the run that took its beginning and goes on
from where it stopped; nothing is counted twice unless `again` says so. Observations commit in
groups of GROUP.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path

from capa.adapt.adapter import AdaptConfig, Adapter
from capa.adapt.streams import Stream, from_jsonl
from capa.core.errors import InputError
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.rl.nn.threads import torch_threads

# Observations a transaction takes: each step reads what the one before left, exactly as one
# transaction each would (`Adapter.steps`), and a killed run loses at most this many, which the
# rerun takes again from the last commit. One commit, one policy save per group, not per step.
GROUP = 16


def open_run(
    kb: KnowledgeBase,
    source: str,
    names: Mapping[str, int | None],
    config: AdaptConfig,
    total: int | None = None,
    again: bool = False,
) -> tuple[Adapter, int]:
    """The adapter of the run over a stream (with the settings it started with) and the position
    to go on from: `names` maps each digest the stream, or a beginning of it, may be stored under
    to how many observations it covers (None: a live stream, never finished), the stream's own
    digest the one that covers most. The run over the most of it goes on - an unfinished one from
    where it stopped, a finished one over a beginning of it from that beginning's end (the stream
    grew); a finished one over all of it stays finished, at its end. A new run when there is
    none, or with `again`."""
    digest = max(names, key=lambda d: names[d] or 0)
    with kb.begin() as conn:
        store.lock(conn)  # two services starting at once find one run, not make two
        found = None if again else store.find_run(conn, names)
        if found is None:
            run_id, position = store.new_run(conn, source, digest, total, asdict(config)), 0
        else:
            run_id, position = found["id"], found["position"]
            if found["source_hash"] != digest or (found["status"] != "running" and position != total):
                store.extend_run(conn, run_id, digest, total)
    return Adapter(kb, run_id, AdaptConfig(**found["config"]) if found else config), position


def run(
    kb: KnowledgeBase,
    stream: Stream | Path,
    config: AdaptConfig | None = None,
    again: bool = False,
    progress: Callable[[int, int], None] = lambda done, total: None,
    said: Callable[[str], None] = lambda message: None,
    group: int = GROUP,
) -> int:
    """Adapt over a stream (a JSONL path is read with `from_jsonl`). A rerun counts nothing twice:
    it resumes an unfinished run over the same stream, goes on where a finished one over its
    beginning ended, and does nothing over a stream a run finished (`said` tells why) - unless
    `again`, which starts a new run from the first observation. `group`: observations a
    transaction takes (`progress` is called after each). Returns the run's id."""
    config = config or AdaptConfig()
    if isinstance(stream, Path):
        stream = from_jsonl(stream)
    items = stream.items
    if not items:
        raise InputError(f"{stream.source}: no observations in it")
    adapter, start = open_run(kb, stream.source, stream.names(), config, len(items), again)
    if start:
        stored = "" if adapter.config == config else " (and with the settings it started with)"
        said(
            f"run {adapter.run_id} took the first {start} of these {len(items)} observations already; "
            + ("nothing left to do" if start == len(items) else f"going on from observation {start + 1}{stored}")
            + "; --again adapts over them all again"
        )
    with torch_threads():
        for first in range(start, len(items), group):
            taken = items[first : first + group]
            adapter.steps(taken)
            progress(first + len(taken), len(items))
    with kb.begin() as conn:
        store.advance(conn, adapter.run_id, len(items), done=True)
    return adapter.run_id
