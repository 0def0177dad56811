"""Presets: named learner settings, built into capa (`capa.rl.presets`) or stored by `capa tune`.

`abatest --preset NAME` takes the learner's settings from the preset, then `--set` on top.
A stored preset may not take a built-in's name, so a name always means one thing.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from capa.core.errors import InputError
from capa.kb import presets as store
from capa.kb.base import KnowledgeBase
from capa.rl.presets import BUILTIN

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(name: str) -> str:
    if not NAME.match(name):
        raise InputError(f"preset or study name {name!r}: letters, digits, '.', '_' and '-', at most 64")
    return name


def lookup(kb: KnowledgeBase, name: str) -> dict[str, dict]:
    """{learner: {"settings", "source"}} of preset `name`, or one clear InputError."""
    if name in BUILTIN:
        return {
            learner: {"settings": dict(entry.settings), "source": "built into capa (capa.rl.presets)"}
            for learner, entry in BUILTIN[name].items()
        }
    with kb.begin() as conn:
        found = store.load(conn, name)
    if not found:
        known = sorted({*BUILTIN, *(r["name"] for r in list_all(kb))})
        raise InputError(f"no preset {name!r}; known: {', '.join(known)} (`capa tune` stores more)")
    return found


def settings_for(kb: KnowledgeBase, name: str, learner: str) -> dict[str, str]:
    preset = lookup(kb, name)
    if learner not in preset:
        raise InputError(f"preset {name!r} has no settings for learner {learner}; it has {', '.join(preset)}")
    return {k: str(v) for k, v in preset[learner]["settings"].items()}


def covering(kb: KnowledgeBase, name: str, learners: Sequence[str]) -> tuple[dict[str, dict[str, str]], list[str]]:
    """Preset `name`'s settings for each of `learners` it has, and the learners it lacks (they
    run with their defaults: the seed's table, say, has nothing for PPO). One that has none of
    them is an error, as for a single learner."""
    preset = lookup(kb, name)
    given = {
        learner: {k: str(v) for k, v in preset[learner]["settings"].items()}
        for learner in learners
        if learner in preset
    }
    if not given:
        settings_for(kb, name, learners[0])  # the error: what the preset has instead
    return given, [learner for learner in learners if learner not in preset]


def save(kb: KnowledgeBase, name: str, learner: str, settings: dict[str, str], source: str) -> None:
    check_name(name)
    if name in BUILTIN:
        raise InputError(f"{name!r} is a built-in preset; choose another name")
    with kb.begin() as conn:
        store.save(conn, name, learner, {k: str(v) for k, v in settings.items()}, source)


def list_all(kb: KnowledgeBase) -> list[dict]:
    builtin = [
        {
            "name": name,
            "learner": learner,
            "settings": dict(entry.settings),
            "source": "built into capa",
            "created_at": None,
        }
        for name, learners in BUILTIN.items()
        for learner, entry in learners.items()
    ]
    with kb.begin() as conn:
        return builtin + store.list_all(conn)
