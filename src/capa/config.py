"""Settings resolved once: command-line flags, then CAPA_* environment variables, then defaults."""

from __future__ import annotations

import os

DEFAULT_DB = "sqlite:///capa.db"


def db_url(flag: str | None) -> str:
    """`--db`, else CAPA_DB, else ./capa.db. A bare path is taken as a SQLite file."""
    url = flag or os.environ.get("CAPA_DB") or DEFAULT_DB
    if "://" not in url:
        url = f"sqlite:///{url}"
    return url
