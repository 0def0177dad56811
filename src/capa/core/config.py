"""Settings resolved once: command-line flags, then CAPA_* environment variables, then defaults."""

from __future__ import annotations

import os

DEFAULT_DB = "sqlite:///capa.db"


def db_url(flag: str | None) -> str:
    """`--db`, else CAPA_DB, else ./capa.db. A bare path is taken as a SQLite file.

    A password in `--db` shows in `ps` to every user of the machine, so a server URL without one
    takes CAPA_DB_PASSWORD when it is set; without either, PostgreSQL's own client looks in
    PGPASSWORD and the file PGPASSFILE names (~/.pgpass by default)."""
    url = flag or os.environ.get("CAPA_DB") or DEFAULT_DB
    if "://" not in url:
        return f"sqlite:///{url}"
    password = os.environ.get("CAPA_DB_PASSWORD")
    if password and not url.startswith("sqlite"):
        from sqlalchemy.engine import make_url

        try:
            parsed = make_url(url)
        except ValueError:  # not a URL: opening it says so
            return url
        if parsed.password is None:
            url = parsed.set(password=password).render_as_string(hide_password=False)
    return url
