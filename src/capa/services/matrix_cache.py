"""The detectors' counts matrix, persisted between processes: a cold `capa detect` reads one
file instead of the whole AKB from SQL (1 000 tasks x 100 000 words: seconds -> a tenth).

Where: next to a SQLite file (`capa.db` -> `capa.db.counts.npz`); for a server database, in
the user's cache folder (`capa.core.files.user_cache_dir`),
named by a hash of the URL without its password. Each machine keeps its own copy, and
the database holds no blobs.

When: the file is keyed by the KB's counts token (`capa.kb.store.bump_revision`), which
changes with every write. A stale, foreign or damaged file is ignored and rewritten from SQL
(atomically: a reader never sees half a file); a KB without a token yet (written by an older
capa, or never) is not persisted until its next write. Only a process's first load writes
the file: `adapt`, whose every observation moves the revision, keeps its matrix in memory.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from capa.core.files import user_cache_dir
from capa.kb.base import KnowledgeBase
from capa.kb.db import sqlite_file
from capa.novelty.matrix import CountsMatrix

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

log = logging.getLogger(__name__)
FORMAT = 2  # 2: names as UTF-8 JSON bytes (a numpy str array strips trailing NULs)


def _texts(names: Iterable[str]) -> np.ndarray:
    return np.frombuffer(json.dumps(list(names), ensure_ascii=False).encode("utf-8"), dtype=np.uint8)


def _untexts(array: np.ndarray) -> list[str]:
    names = json.loads(array.tobytes().decode("utf-8"))
    if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        raise ValueError("names are not a list of strings")
    return names


def cache_path(url: str) -> Path | None:
    """Where the snapshot of `url` lives; None for an in-memory database."""
    if url in ("sqlite://", "sqlite:///:memory:") or ":memory:" in url:
        return None
    path = sqlite_file(url)
    if path is not None:
        return path.with_name(path.name + ".counts.npz")
    from sqlalchemy.engine import make_url

    plain = make_url(url).render_as_string(hide_password=True)
    return user_cache_dir() / f"{hashlib.sha256(plain.encode()).hexdigest()[:16]}.counts.npz"


def load(path: Path, token: str) -> CountsMatrix | None:
    """The matrix stored at `path` if it is for `token`; None if absent, stale or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != FORMAT or meta.get("token") != token:
                return None
            return CountsMatrix.from_columns(
                _untexts(data["task_names"]),
                data["task_ids"],
                _untexts(data["words"]),
                data["indptr"],
                data["task_index"],
                data["counts"],
                revision=int(meta["revision"]),
            )
    except FileNotFoundError:
        return None
    except Exception as err:  # any damage (cut, not a zip, wrong arrays): the cache is only a cache
        log.info("counts snapshot %s unreadable (%s); rebuilding it", path, err)
        return None


def save(path: Path, token: str, matrix: CountsMatrix) -> None:
    """Write atomically; a folder that cannot be written only costs the next cold start."""
    meta = json.dumps({"format": FORMAT, "token": token, "revision": matrix.revision})
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as handle:
            np.savez(
                handle,
                meta=np.array(meta),
                task_names=_texts(matrix.task_names),
                task_ids=matrix.task_ids,
                words=_texts(matrix.vocab),
                indptr=matrix.indptr,
                task_index=matrix.task_index.astype(np.int32),
                counts=matrix.counts,
            )
        os.replace(tmp, path)
    except OSError as err:
        log.info("counts snapshot %s not written (%s)", path, err)
        tmp.unlink(missing_ok=True)


def cached_matrix(
    kb: KnowledgeBase, revision: int, token: str | None, read: Callable[[], CountsMatrix]
) -> CountsMatrix:
    """The matrix at (revision, token): from the persisted snapshot, else `read()` and persist it."""
    path = cache_path(kb.url)
    if token is None or path is None:  # nothing to key a snapshot on, or nowhere to keep it
        return read()
    matrix = load(path, token)
    if matrix is not None and matrix.revision == revision:
        return matrix
    matrix = read()
    if matrix.revision == revision:  # another writer came in between: that state has another token
        save(path, token, matrix)
    return matrix
