"""One way to register things chosen by name: learners, detector methods, perception backends.

A `Registry` is a dict from name to entry (tests add their own entries with
`monkeypatch.setitem`), with aliases and the one error a user sees for an unknown name.
"""

from __future__ import annotations

from typing import Generic, TypeVar

from capa.core.errors import InputError

T = TypeVar("T")


class Registry(dict[str, T], Generic[T]):
    def __init__(self, kind: str, entries: dict[str, T], aliases: dict[str, str] | None = None) -> None:
        super().__init__(entries)
        self.kind = kind  # "learner", "method", "vision backend"...
        self.aliases = aliases or {}

    def canonical(self, name: str) -> str:
        """The registered name for `name` (case and aliases aside), or one clear InputError."""
        key = self.aliases.get(name.lower(), name.lower())
        if key not in self:
            raise InputError(f"unknown {self.kind} {name!r}; choose from {', '.join(self.choices())}")
        return key

    def choose(self, name: str) -> T:
        return self[self.canonical(name)]

    def choices(self) -> list[str]:
        return sorted([*self, *self.aliases])
