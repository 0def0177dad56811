"""Token budgets of the model answers, in a module the command line reads without loading
OpenCV or the HTTP clients (its --help says the defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from capa.core.errors import InputError

MAX_KEYWORDS = 15  # a frame needs no more; a small model at temperature 0 otherwise repeats to the cut-off
MAX_KEYWORD_CHARS = 40
# Tokens the schema's largest answer can take: braces and the key, then per keyword its
# characters (about 4 a token, rounded up) plus quotes and a comma. A server with the schema
# enforced stops well inside it.
KEYWORD_TOKENS = 16 + MAX_KEYWORDS * (MAX_KEYWORD_CHARS // 4 + 3)
DESCRIPTION_TOKENS = 320  # three or four sentences, with room


@dataclass(frozen=True)
class TokenBudget:
    """`max_tokens` per stage; a keyword answer cut off is retried once with twice the budget."""

    description: int = DESCRIPTION_TOKENS
    keywords: int = KEYWORD_TOKENS

    def __post_init__(self) -> None:
        if self.description < 16 or self.keywords < 16:
            raise InputError("--vision-max-tokens and --text-max-tokens must be at least 16")
