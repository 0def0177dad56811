"""The one keyword normaliser: every word that enters or queries the knowledge base passes here.

Steps, in order: Unicode NFKC, lower case, punctuation and symbols become spaces (so a
phrase "coffee-cup" yields two keywords), English stop words dropped, each token
lemmatised with simplemma, stop words dropped again (lemmas such as "be"). Thus "Cups",
"cup" and "cup." are all "cup".
"""

from __future__ import annotations

import unicodedata
from collections.abc import Iterable
from functools import lru_cache
from importlib import resources

import simplemma

_LANG = "en"


@lru_cache(maxsize=1)
def stop_words() -> frozenset[str]:
    text = resources.files("capa.data").joinpath("stopwords-en.txt").read_text("utf-8")
    words = (w for line in text.splitlines() if not line.startswith("#") for w in line.split())
    return frozenset(words)


def _is_separator(ch: str) -> bool:
    # Apostrophes stay inside a token until the stop-word check ("don't"), then go.
    return ch != "'" and unicodedata.category(ch)[0] in "PSZC"


@lru_cache(maxsize=200_000)
def normalize_phrase(phrase: str) -> tuple[str, ...]:
    """The keywords one raw phrase stands for, in order, duplicates kept."""
    text = unicodedata.normalize("NFKC", phrase).lower().replace("\u2019", "'")
    text = "".join(" " if _is_separator(ch) else ch for ch in text)
    stops = stop_words()
    out: list[str] = []
    for token in text.split():
        if token in stops:
            continue
        token = token.replace("'", "")
        if not token or token in stops:
            continue
        lemma = simplemma.lemmatize(token, lang=_LANG).lower()
        if lemma and lemma not in stops:
            out.append(lemma)
    return tuple(out)


def normalize_keywords(phrases: Iterable[str]) -> list[str]:
    """Normalised keywords of many phrases, flattened, duplicates kept (they are counts)."""
    return [word for phrase in phrases for word in normalize_phrase(str(phrase))]


def normalize_word(word: str) -> str | None:
    """The single keyword a word stands for, or None if it is a stop word or punctuation."""
    words = normalize_phrase(word)
    return words[0] if len(words) == 1 else None
