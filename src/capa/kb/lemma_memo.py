"""simplemma's lemmas, remembered between processes.

simplemma reads its whole English dictionary (about 0.25 s) before its first answer, which is
most of what a short `capa detect --keywords "cup, chair"` would spend. The words a user
types are few, so each lemma simplemma gives is kept in a small SQLite file in the user's
cache folder (`capa.core.files.user_cache_dir`), named by simplemma's version: a later process
asks the file first and loads the dictionary only for a word it has never seen.

It is a cache and nothing else: answers are simplemma's own, a missing, locked or damaged
file means "ask simplemma", and new lemmas are written once, at exit (`INSERT OR IGNORE`, so
processes writing together agree). Once the dictionary is loaded, the file is no longer
asked: the dictionary is faster.
"""

from __future__ import annotations

import atexit
import logging
import sqlite3
import threading
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from capa.core.files import user_cache_dir

log = logging.getLogger(__name__)
LANG = "en"
MAX_SAVED = 200_000  # new lemmas written per process; a bulk build need not fill the cache


def memo_path() -> Path | None:
    try:
        version = metadata.version("simplemma")
    except metadata.PackageNotFoundError:
        return None
    return user_cache_dir() / f"lemmas-{LANG}-simplemma-{version}.sqlite"


class LemmaMemo:
    """`lemma(token)`: simplemma's lower-cased lemma of `token`, from the file when it has it."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._conn: sqlite3.Connection | None = None
        self._opened = False
        self._lemmatize: Callable[..., Any] | None = None  # simplemma's function, once its dictionary is needed
        self._new: dict[str, str] = {}
        self._lock = threading.Lock()

    def lemma(self, token: str) -> str:
        if self._lemmatize is None:
            stored = self._stored(token)
            if stored is not None:
                return stored
            import simplemma

            self._lemmatize = simplemma.lemmatize
            if self.path is not None:
                atexit.register(self.save)
        lemma = str(self._lemmatize(token, lang=LANG)).lower()
        if len(self._new) < MAX_SAVED:
            self._new[token] = lemma
        return lemma

    def _stored(self, token: str) -> str | None:
        conn = self._connection()
        if conn is None:
            return None
        try:
            with self._lock:
                row = conn.execute("SELECT lemma FROM lemma WHERE word = ?", (token,)).fetchone()
        except sqlite3.Error:
            return None
        return row[0] if row else None

    def _connection(self) -> sqlite3.Connection | None:
        if not self._opened:
            self._opened = True
            if self.path is not None and self.path.is_file():
                try:
                    # Read from whichever thread normalises (capa serve's workers), closed from the
                    # main thread at exit: the module's same-thread check would raise there.
                    self._conn = sqlite3.connect(
                        f"file:{self.path}?mode=ro", uri=True, timeout=0.2, check_same_thread=False
                    )
                except sqlite3.Error:
                    self._conn = None
        return self._conn

    def save(self) -> None:
        """Write the lemmas simplemma gave in this process (best effort: it is a cache)."""
        if not self._new or self.path is None:
            return
        rows, self._new = list(self._new.items()), {}
        if self._conn is not None:
            with self._lock:
                try:
                    self._conn.close()
                except sqlite3.Error:
                    pass
                self._conn = None
        for _attempt in range(2):
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                conn = sqlite3.connect(self.path, timeout=2)
                try:
                    with conn:
                        conn.execute("CREATE TABLE IF NOT EXISTS lemma (word TEXT PRIMARY KEY, lemma TEXT NOT NULL)")
                        conn.executemany("INSERT OR IGNORE INTO lemma VALUES (?, ?)", rows)
                finally:
                    conn.close()
                return
            except sqlite3.DatabaseError as err:
                if isinstance(err, sqlite3.OperationalError):  # locked, read-only, disk full: next time
                    log.debug("lemma cache %s not written: %s", self.path, err)
                    return
                self.path.unlink(missing_ok=True)  # not a database (damaged): start it again
            except OSError as err:
                log.debug("lemma cache %s not written: %s", self.path, err)
                return


_memo: list[LemmaMemo] = []


def lemma(token: str) -> str:
    """simplemma's English lemma of `token`, lower-cased, through the process's memo."""
    if not _memo:
        _memo.append(LemmaMemo(memo_path()))
    return _memo[0].lemma(token)
