"""A SQLite file that can only be read here (a read-only mount, a folder without write
permission): recognised, and opened so that reading works."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import sqlite3
    from collections.abc import Callable


def read_only(path: Path) -> bool:
    """Whether an existing SQLite file can only be read here: the file, or the folder its WAL
    and shared-memory files go in, is not writable (a read-only mount, a shared dataset)."""
    if not path.exists():
        return False
    folder = path.parent if str(path.parent) else Path(".")
    try:
        mounted_ro = bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        mounted_ro = False
    return mounted_ro or not os.access(path, os.W_OK) or not os.access(folder, os.W_OK)


def read_only_connector(path: Path) -> Callable[[], sqlite3.Connection]:
    """Connections that only read: `mode=ro`, and `immutable=1` when no WAL file holds pages the
    main file lacks (a WAL database otherwise needs a -shm file it cannot make here)."""
    import sqlite3
    from urllib.parse import quote

    wal = Path(f"{path}-wal")
    flags = "mode=ro" if wal.exists() and wal.stat().st_size else "mode=ro&immutable=1"
    uri = f"file:{quote(str(path.resolve()))}?{flags}"

    def connect() -> sqlite3.Connection:
        raw = sqlite3.connect(uri, uri=True, check_same_thread=False)
        raw.execute("PRAGMA query_only=ON")
        return raw

    return connect
