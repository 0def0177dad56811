"""The keyword normaliser: every word that enters or queries the knowledge base passes here.

Steps, in order: Unicode NFKC, lower case, punctuation and symbols become spaces (so a
phrase "coffee-cup" yields two keywords), stop words dropped, each token lemmatised with
simplemma (with capa's exceptions, `data/lemmas.txt`), stop words dropped again (lemmas
such as "be"). Thus "Cups", "cup" and "cup." are all "cup".

The stop list is part of what a knowledge base means: words dropped at build time can never
match at detect time. So a KB stores the list it was built with (`capa.kb.vocabulary`), and
the normaliser in use is the one bound to the open KB (`use`).
"""

from __future__ import annotations

import hashlib
import json
import unicodedata
from collections.abc import Callable, Iterable
from functools import lru_cache
from importlib import resources
from pathlib import Path

from capa.kb import lemma_memo

DEFAULT_LIST = "stopwords.txt"
LEGACY_LIST = "stopwords-legacy.txt"


def parse_word_list(text: str) -> frozenset[str]:
    """Words of a list file: whitespace-separated, '#' to the end of a line is a comment."""
    return frozenset(w.lower() for line in text.splitlines() for w in line.split("#", 1)[0].split())


def _package_text(name: str) -> str:
    return resources.files("capa.data").joinpath(name).read_text("utf-8")


@lru_cache(maxsize=1)
def lemma_exceptions() -> dict[str, str]:
    pairs = (line.split("#", 1)[0].split() for line in _package_text("lemmas.txt").splitlines())
    return {p[0]: p[1] for p in pairs if len(p) == 2}


def _is_separator(ch: str) -> bool:
    # Apostrophes stay inside a token until the stop-word check ("don't"), then go.
    return ch != "'" and unicodedata.category(ch)[0] in "PSZC"


class Normaliser:
    """A stop list and lemma exceptions; `phrase` (raw phrase -> keywords) is cached per normaliser."""

    def __init__(self, stop_words: frozenset[str], lemmas: dict[str, str] | None = None, source: str = "capa") -> None:
        self.stop_words = stop_words
        self.lemmas = lemma_exceptions() if lemmas is None else lemmas
        self.source = source  # where the list came from, for messages
        self._spec: str | None = None
        self.phrase: Callable[[str], tuple[str, ...]] = lru_cache(maxsize=200_000)(self._phrase)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Normaliser) and self.spec() == other.spec()

    __hash__ = None  # type: ignore[assignment]

    def _phrase(self, phrase: str) -> tuple[str, ...]:
        text = unicodedata.normalize("NFKC", phrase).lower().replace("\u2019", "'")
        text = "".join(" " if _is_separator(ch) else ch for ch in text)
        stops = self.stop_words
        out: list[str] = []
        for token in text.split():
            if token in stops:
                continue
            token = token.replace("'", "")
            if not token or token in stops:
                continue
            lemma = self.lemmas.get(token) or lemma_memo.lemma(token)
            if lemma and lemma not in stops:
                out.append(lemma)
        return tuple(out)

    def spec(self) -> str:
        """What is stored with a KB: the sorted stop list and exceptions, as canonical JSON.
        Made once: every keyword write compares it with the stored one."""
        if self._spec is None:
            self._spec = json.dumps(
                {"stop_words": sorted(self.stop_words), "lemmas": dict(sorted(self.lemmas.items()))},
                separators=(",", ":"),
            )
        return self._spec

    def fingerprint(self) -> str:
        return hashlib.sha256(self.spec().encode()).hexdigest()[:12]

    @classmethod
    def from_spec(cls, spec: str, source: str = "the knowledge base") -> Normaliser:
        data = json.loads(spec)
        return cls(frozenset(data["stop_words"]), dict(data["lemmas"]), source)

    @classmethod
    def from_file(cls, path: Path) -> Normaliser:
        from capa.core.files import read_small_text

        return cls(parse_word_list(read_small_text(path, "--stopwords")), source=str(path))


@lru_cache(maxsize=2)
def packaged(name: str = DEFAULT_LIST) -> Normaliser:
    return Normaliser(parse_word_list(_package_text(name)), source=name)


_active: list[Normaliser] = []


def use(normaliser: Normaliser) -> None:
    """Normalise with `normaliser` from now on (bound when a command opens its KB)."""
    _active[:] = [normaliser]


def active() -> Normaliser:
    return _active[0] if _active else packaged()


def stop_words() -> frozenset[str]:
    return active().stop_words


def normalize_phrase(phrase: str) -> tuple[str, ...]:
    """The keywords one raw phrase stands for, in order, duplicates kept."""
    return active().phrase(phrase)


def normalize_keywords(phrases: Iterable[str]) -> list[str]:
    """Normalised keywords of many phrases, flattened, duplicates kept (they are counts)."""
    phrase = active().phrase
    return [word for p in phrases for word in phrase(str(p))]


def normalize_word(word: str) -> str | None:
    """The single keyword a word stands for, or None if it is a stop word or punctuation."""
    words = normalize_phrase(word)
    return words[0] if len(words) == 1 else None
