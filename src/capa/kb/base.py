"""A handle on one knowledge base: its engine, opened and migrated once."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Connection, exc

from capa.core.errors import CapaError
from capa.kb import vocabulary
from capa.kb.db import open_engine, sqlite_file
from capa.kb.readonly import read_only
from capa.kb.store import get_revision


class KnowledgeBase:
    """Opening a KB also binds its normaliser (`capa.kb.vocabulary`): keywords read and written
    from here on are normalised the way the KB's were. `stopwords` is `--stopwords FILE`."""

    def __init__(self, url: str, stopwords: Path | None = None) -> None:
        self.url = url
        path = sqlite_file(url)
        self.read_only = path is not None and read_only(path)  # read what it holds, write nothing
        self.engine = open_engine(url)
        try:
            with self.begin() as conn:
                self.normaliser = vocabulary.bind(conn, stopwords)
        except BaseException:
            self.engine.dispose()
            raise
        # Things derived from the store and keyed by its revision (the detectors' matrix).
        self.cache: dict = {}

    @contextmanager
    def begin(self) -> Iterator[Connection]:
        """One transaction: committed whole on success, rolled back whole on any error."""
        try:
            with self.engine.begin() as conn:
                yield conn
        except exc.OperationalError as err:
            reason = str(err.orig).splitlines()[0] if str(err.orig).strip() else type(err.orig).__name__
            if err.connection_invalidated:
                raise CapaError(
                    f"the connection to the database was lost ({reason}); what was committed is kept, "
                    "and a rerun goes on from there"
                ) from None
            if "readonly" in reason:
                raise CapaError(
                    "the knowledge base can only be read here, and this command writes to it "
                    "(copy it where it can be written)"
                ) from None
            raise CapaError(f"database error: {reason}") from None
        except (exc.IntegrityError, exc.DataError) as err:  # nothing was written; a re-run is safe
            raise CapaError(
                f"the database refused the write and kept what it had: {str(err.orig).splitlines()[0]}"
            ) from None

    def revision(self) -> int:
        with self.begin() as conn:
            return get_revision(conn)

    def is_empty(self) -> bool:
        """Nothing stored: every table but the schema's own bookkeeping has no rows."""
        from capa.kb.models import Base, Meta

        with self.engine.connect() as conn:
            return all(
                conn.execute(table.select().limit(1)).first() is None
                for table in Base.metadata.sorted_tables
                if table.name != Meta.__tablename__
            )

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> KnowledgeBase:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
