"""What a task's name may be: one rule, applied wherever a name enters (a JSONL line's "task", a
folder of videos, `--label`, a label sent to `capa serve`) and again where a task is written.

A name is printable text of at most MAX_NAME_CHARS characters, without surrounding spaces: no
control characters (NUL, line breaks, tabs), no bidirectional overrides or isolates (they make
"gnikool" read as "looking" on screen), no other invisible format characters except the zero-width
joiners some scripts and emoji need. What is stored is exactly what was given, so a name reads
back the same from the database, the counts snapshot and every export.
"""

from __future__ import annotations

import unicodedata

from capa.core.errors import InputError

MAX_NAME_CHARS = 200  # the tasks.name column: PostgreSQL refuses a longer value
_JOINERS = frozenset("\u200c\u200d")  # zero-width non-joiner and joiner
_UNPRINTABLE = frozenset({"Cc", "Cs", "Co", "Cn", "Zl", "Zp"})


def problem(name: str) -> str | None:
    """What is wrong with `name` as a task name, or None."""
    if not name:
        return "is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"is {len(name)} characters long (at most {MAX_NAME_CHARS})"
    if name != name.strip():
        return "begins or ends with white space"
    for ch in name:
        category = unicodedata.category(ch)
        if category in _UNPRINTABLE or (category == "Cf" and ch not in _JOINERS):
            kind = (
                "a bidirectional control"
                if unicodedata.bidirectional(ch) in ("LRE", "RLE", "LRO", "RLO", "PDF", "LRI", "RLI", "FSI", "PDI")
                else "an unprintable character"
            )
            return f"holds {kind} (U+{ord(ch):04X})"
    return None


def task_name(name: str, where: str = "") -> str:
    """`name` if it may name a task; else one InputError line saying where and why."""
    wrong = problem(name)
    if wrong is not None:
        prefix = f"{where}: " if where else ""
        cut = name if len(name) <= 60 else f"{name[:60]}..."
        raise InputError(f"{prefix}task name {cut!r} {wrong}")
    return name
