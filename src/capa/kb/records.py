"""An observation as it enters the store: raw keywords in, normalised counts and an identity out."""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from capa.core.errors import InputError
from capa.kb.normalize import normalize_keywords, normalize_phrase

# (What an observation may hold as it arrives: capa.kb.incoming.)
MAX_KEYWORD_CHARS = 200  # the keywords.word column: PostgreSQL refuses a longer value


def keyword_counts(keywords: Sequence[str] | Mapping[str, int], *, drop_long: bool = False) -> Counter[str]:
    """Normalised keyword -> count. A mapping gives counts directly ({"cup": 600}). A word
    longer than MAX_KEYWORD_CHARS is no word: an InputError, or with `drop_long` (a model's
    output) left out."""
    counts: Counter[str] = Counter()
    if isinstance(keywords, Mapping):
        for phrase, n in keywords.items():
            for word in normalize_phrase(str(phrase)):
                counts[word] += int(n)
    else:
        counts.update(normalize_keywords(keywords))
    long = [w for w in counts if len(w) > MAX_KEYWORD_CHARS]
    if long and not drop_long:
        raise InputError(f"a keyword of {len(long[0])} characters ({long[0][:40]!r}...; at most {MAX_KEYWORD_CHARS})")
    for word in long:
        del counts[word]
    return counts


@dataclass(frozen=True, slots=True)
class ObservationRecord:
    """One observation: normalised keyword counts plus where it came from."""

    keywords: Counter[str]
    label: str | None = None
    source: str | None = None
    frame_index: int | None = None
    frame_time: float | None = None
    description: str | None = None
    backend: str | None = None
    model: str | None = None
    # Fields a caller wants carried along but not stored (e.g. synth ground truth).
    extra: dict = field(default_factory=dict, compare=False)
    content_hash: str | None = None
    clip_id: int | None = None

    def identity(self, kind: str) -> str:
        """Same content, same hash: what makes re-runs count nothing twice."""
        if self.content_hash:
            return self.content_hash
        # Fields joined by a separator no keyword or name contains after normalisation.
        words = "\x1e".join(f"{w}\x1f{n}" for w, n in sorted(self.keywords.items()))
        parts = (kind, self.label, self.source, self.frame_index, self.frame_time, words)
        blob = "\x1d".join("\x00" if p is None else str(p) for p in parts).encode()
        return hashlib.sha256(blob).hexdigest()
