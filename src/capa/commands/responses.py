"""`capa kb responses`: the robot's response sets, one per task."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capa.commands.common import JsonFlag, out, print_json, state, table, wants_json
from capa.core.errors import InputError
from capa.kb.names import task_name

app = typer.Typer(
    help="What the robot says: one response set per task, and 'explore' for the unknown.",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)


def read_pairs(path: Path) -> list[tuple[str, str]]:
    """JSON lines {"task": "drinking", "response": "..."} or {"task": ..., "responses": [...]}."""
    from capa.services.jsonl import loads

    pairs: list[tuple[str, str]] = []
    from capa.core.files import read_small_text

    lines = read_small_text(path, "response sets", limit=64 * 2**20).splitlines()
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        where = f"{path}:{number}"
        raw = loads(text, where)
        task = raw.get("task") if isinstance(raw, dict) else None
        if not isinstance(task, str) or not task.strip():
            raise InputError(f'{where}: needs a "task" name')
        texts = raw.get("responses", [raw.get("response")])
        if not isinstance(texts, list) or not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise InputError(f'{where}: needs "response": "..." or "responses": ["...", ...]')
        name = task_name(task.strip(), where)
        pairs.extend((name, t.strip()) for t in texts)
    if not pairs:
        raise InputError(f"{path}: no responses in it")
    return pairs


@app.command("import")
def import_(
    ctx: typer.Context,
    path: Annotated[Path, typer.Argument(help='JSON lines: {"task": ..., "response": ...} or "responses": [...].')],
    as_json: JsonFlag = False,
) -> None:
    """Add your own responses; a set is made for a task the KB does not know yet (it is linked
    when the task arrives). The whole file is checked before anything is stored; sentences
    already there are skipped, so importing twice adds nothing.

    Example: capa kb responses import my-responses.jsonl
    """
    from capa.kb.responses import import_responses
    from capa.services.jsonl import check_paths

    check_paths([path])
    pairs = read_pairs(path)
    with state(ctx).kb().begin() as conn:
        report = import_responses(conn, pairs)
    if wants_json(ctx, as_json):
        print_json(report)
        return
    out.print(
        table(
            "responses imported",
            ["", "value"],
            [[k.replace("_", " "), v] for k, v in report.items()],
            justify_right={"value"},
        )
    )


@app.command("list")
def list_(
    ctx: typer.Context,
    task: Annotated[str | None, typer.Argument(help="One set's sentences (a task's name, or explore).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """The response sets (a count each), or one set's sentences.

    Example: capa kb responses list drinking
    """
    from capa.kb.responses import list_sets

    with state(ctx).kb().begin() as conn:
        sets = list_sets(conn)
    if task is not None:
        sets = [s for s in sets if s["name"] == task]
        if not sets:
            raise InputError(f"no response set {task!r}; `capa kb responses list` shows them")
    if wants_json(ctx, as_json):
        print_json(sets[0] if task else sets)
        return
    if task:
        out.print(
            table(
                f"{task} ({sets[0]['origin']})",
                ["#", "response"],
                [[i + 1, t] for i, t in enumerate(sets[0]["responses"])],
            )
        )
        return
    out.print(
        table(
            f"{len(sets)} response sets",
            ["set", "origin", "responses"],
            [[s["name"], s["origin"], len(s["responses"])] for s in sets],
            justify_right={"responses"},
        )
    )
