"""Which normaliser a knowledge base speaks: the stop list and lemma exceptions stored with it.

Words dropped at build time can never match at detect time, so build, ingest, adapt and
detect must all normalise alike. The first write of keywords stores the normaliser's spec in
`kb_meta` (`capa.kb.store.record_normaliser`); opening a KB binds the stored one. A KB that
has keywords but no stored spec was built before specs were stored, with the legacy list.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Connection, select

from capa.core.errors import InputError
from capa.kb.models import Keyword, Meta
from capa.kb.normalize import LEGACY_LIST, Normaliser, packaged, use

META_KEY = "normaliser"


def stored(conn: Connection) -> Normaliser | None:
    """The KB's normaliser: the stored spec; the legacy list for an older KB with keywords; None if new."""
    spec = conn.scalar(select(Meta.value).where(Meta.key == META_KEY))
    if spec is not None:
        return Normaliser.from_spec(spec)
    if conn.scalar(select(Keyword.id).limit(1)) is not None:
        return packaged(LEGACY_LIST)
    return None


def resolve(conn: Connection, stopwords: Path | None) -> Normaliser:
    """The normaliser to use on this KB; `--stopwords FILE` must agree with a stored list."""
    have = stored(conn)
    wanted = Normaliser.from_file(stopwords) if stopwords is not None else None
    if have is None:
        return wanted or packaged()
    if wanted is not None and wanted.stop_words != have.stop_words:
        extra, missing = sorted(wanted.stop_words - have.stop_words), sorted(have.stop_words - wanted.stop_words)
        diff = ", ".join([f"+{w}" for w in extra[:3]] + [f"-{w}" for w in missing[:3]])
        raise InputError(
            f"--stopwords {stopwords}: this knowledge base was built with another stop list ({diff}, ...); "
            "its keywords would not match. Leave out --stopwords to use the stored list, or build a new KB"
        )
    return have


def bind(conn: Connection, stopwords: Path | None = None) -> Normaliser:
    normaliser = resolve(conn, stopwords)
    use(normaliser)
    return normaliser
