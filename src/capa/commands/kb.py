"""`capa kb ...`: build, inspect, export, generate and calibrate the knowledge base."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from capa.commands import calibrate as calibrate_cmd
from capa.commands import kb_build
from capa.commands import policy as policy_cmd
from capa.commands import responses as responses_cmd
from capa.commands.common import (
    JsonFlag,
    err,
    finite,
    fmt,
    out,
    print_json,
    state,
    table,
    wants_json,
)
from capa.core.errors import InputError
from capa.core.files import output_dir, replace_atomically
from capa.core.limits import MANY, SEED_MAX

if TYPE_CHECKING:
    pass

app = typer.Typer(
    help="The knowledge base (the seed's AKB): tasks and how often each keyword was seen in them.",
    epilog="Example: capa kb synth --out train.jsonl && capa kb build train.jsonl && capa kb tasks",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)
app.add_typer(responses_cmd.app, name="responses")
app.add_typer(policy_cmd.app, name="policy")
app.command("calibrate")(calibrate_cmd.calibrate)


@app.command()
def info(ctx: typer.Context, as_json: JsonFlag = False) -> None:
    """Schema version, counts revision and row counts of the knowledge base.

    Example: capa kb info
    """
    from capa.kb.queries import table_counts
    from capa.kb.store import get_revision

    kb = state(ctx).kb()
    with kb.begin() as conn:
        data = {
            "database": kb.engine.url.render_as_string(hide_password=True),
            "schema": _head_revision(),
            "revision": get_revision(conn),
            **table_counts(conn),
        }
    if wants_json(ctx, as_json):
        print_json(data)
        return
    out.print(table("knowledge base", ["what", "value"], [[k, v] for k, v in data.items()]))


app.command("build")(kb_build.build)


@app.command()
def tasks(ctx: typer.Context, as_json: JsonFlag = False) -> None:
    """List the tasks: origin, parent (for transfers), keywords |V_i|, total count N_i, and the
    observations counted into each: built (labelled training data) and assigned by `capa adapt`,
    labelled and unlabelled.

    Example: capa kb tasks --json
    """
    from capa.kb.queries import task_summaries

    with state(ctx).kb().begin() as conn:
        rows = task_summaries(conn)
    if wants_json(ctx, as_json):
        print_json(rows)
        return
    cols = ["task", "origin", "parent", "keywords", "total", "observations", "adapt_labelled", "adapt_unlabelled"]
    heads = ["task", "origin", "parent", "keywords", "total", "built", "labelled", "unlabelled"]
    title = f"{len(rows)} tasks; observations built in, and counted in by `capa adapt`: labelled, unlabelled"
    out.print(
        table(
            title,
            heads,
            [[r[c] for c in cols] for r in rows],
            justify_right={"keywords", "total", "built", "labelled", "unlabelled"},
        )
    )


@app.command()
def show(
    ctx: typer.Context,
    task: Annotated[str, typer.Argument(help="Task name, as `capa kb tasks` lists it.")],
    top: Annotated[int, typer.Option(help="How many keywords; 0 for all.", min=0, max=MANY)] = 20,
    as_json: JsonFlag = False,
) -> None:
    """A task's most frequent keywords with c(w,T) and P(w|T) = c(w,T) / N_T (seed Eq. 4).

    Example: capa kb show drinking --top 10
    """
    from capa.kb.queries import task_id, top_keywords

    with state(ctx).kb().begin() as conn:
        tid = task_id(conn, task)
        if tid is None:
            raise InputError(f"no task named {task!r}; `capa kb tasks` lists them")
        total, words = top_keywords(conn, tid, top or None)
    rows = [{"keyword": w, "count": c, "p": c / total if total else 0.0} for w, c in words]
    if wants_json(ctx, as_json):
        print_json({"task": task, "total": total, "keywords": rows})
        return
    out.print(
        table(
            f"{task}: N = {total}",
            ["keyword", "count", "P(w|T)"],
            [[r["keyword"], r["count"], fmt(r["p"])] for r in rows],
            justify_right={"count", "P(w|T)"},
        )
    )


def _head_revision() -> str:
    from capa.kb.migrate import head_revision  # alembic: only for the commands that show the schema

    return head_revision()


@app.command()
def export(
    ctx: typer.Context,
    out_file: Annotated[
        Path | None, typer.Option("--out", dir_okay=False, help="Write here instead of standard output.")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Export every task with its keyword counts as JSON: {"tasks": {task: {word: count}}}.

    The output builds an equal knowledge base elsewhere once turned into lines, and is
    what to archive with a paper's results.

    Example: capa kb export --out akb.json
    """
    from capa.kb.queries import all_counts, task_summaries
    from capa.kb.store import get_revision

    with state(ctx).kb().begin() as conn:
        summaries = task_summaries(conn)
        counts = all_counts(conn)
        tasks_out = {
            s["task"]: {"origin": s["origin"], "parent": s["parent"], "counts": counts.get(s["task"], {})}
            for s in summaries
        }
        data = {"schema": _head_revision(), "revision": get_revision(conn), "tasks": tasks_out}
    text = json.dumps(data, indent=2, ensure_ascii=False)
    if out_file is None:
        sys.stdout.write(text + "\n")
    else:
        with replace_atomically(out_file) as handle:
            handle.write(text + "\n")
        if wants_json(ctx, as_json):  # the export is JSON already; with --out, say what was written
            print_json({"out": str(out_file), "tasks": len(tasks_out)})
        else:
            err.print(f"wrote {len(tasks_out)} tasks to {out_file}")


@app.command()
def synth(
    ctx: typer.Context,
    out_file: Annotated[
        Path, typer.Option("--out", dir_okay=False, help="JSONL file to write; - for standard output.")
    ],
    split: Annotated[str, typer.Option(help="train: labelled known tasks; stream: a deployment mix.")] = "train",
    world: Annotated[
        str,
        typer.Option(
            help="pseudo: made-up words, tasks apart by construction; activity: the RHM "
            "activities in English, with shared scene words, near-duplicate pairs "
            "(stairs up / down), vision-model noise, and clips; family: a member of a "
            "randomized family whose statistics the seed draws from wide ranges "
            "(docs/novelty.md), for judging a detector on worlds it was not fitted to."
        ),
    ] = "pseudo",
    seed: Annotated[
        int,
        typer.Option(
            "--seed", "--world-seed", help="The world: same seed, same tasks in both splits.", min=0, max=SEED_MAX
        ),
    ] = 0,
    family_set: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="NAME=VALUE",
            help="family: fix one of its parameters inside its range (repeatable), e.g. "
            "--set tasks=20 --set scene_share=0.3; the others are drawn. Tasks, similar, unfamiliar, per-task and "
            "noise are the family's own: the flags below apply to the other worlds.",
        ),
    ] = None,
    sample_seed: Annotated[
        int, typer.Option(help="Another draw from the same world (held-out streams).", min=0, max=SEED_MAX)
    ] = 0,
    n_tasks: Annotated[int, typer.Option("--tasks", help="Known tasks.", min=1, max=10_000)] = 14,
    similar: Annotated[int, typer.Option(help="Novel tasks similar to a known one.", min=0, max=10_000)] = 6,
    unfamiliar: Annotated[int, typer.Option(help="Novel tasks unlike any known one.", min=0, max=10_000)] = 4,
    per_task: Annotated[int, typer.Option(help="Train observations per known task.", min=1, max=10**7)] = 150,
    size: Annotated[int, typer.Option(help="Stream observations.", min=1, max=10**9)] = 600,
    noise: Annotated[float, typer.Option(help="Chance a keyword is a hallucination.", parser=finite(0, 1))] = 0.08,
    as_json: JsonFlag = False,
) -> None:
    """Generate a seeded labelled keyword stream, for tests, benchmarks and a first run.

    Every line says its kind (known / similar / unfamiliar), its task, and for a similar
    task the known task it resembles (similar_to).

    Example: capa kb synth --split stream --seed 0 --sample-seed 1 --out stream.jsonl

    Example: capa kb synth --world activity --split stream --similar 6 --out activity.jsonl

    Example: capa kb synth --world family --world-seed 7 --set tasks=20 --out train.jsonl
    """
    from capa.commands.common import key_values
    from capa.synth.world import SynthConfig
    from capa.synth.worlds import make_world

    fixed: tuple[tuple[str, float], ...] = ()
    if family_set:
        if world != "family":
            raise InputError("--set fixes a parameter of --world family only")
        from capa.synth.family import parse_family

        fixed = parse_family(key_values(family_set, "--set"))
    cfg = SynthConfig(
        world=world,
        seed=seed,
        tasks=n_tasks,
        similar=similar,
        unfamiliar=unfamiliar,
        train_per_task=per_task,
        stream_size=size,
        noise=noise,
        family=fixed,
    )
    lines = make_world(cfg).lines(split, sample_seed)
    if str(out_file) == "-":
        for line in lines:
            sys.stdout.write(json.dumps(line, ensure_ascii=False) + "\n")
        return
    n = 0
    with replace_atomically(out_file) as handle:
        for line in lines:
            handle.write(json.dumps(line, ensure_ascii=False) + "\n")
            n += 1
    if wants_json(ctx, as_json):
        print_json({"out": str(out_file), "split": split, "observations": n})
    else:
        err.print(f"wrote {n} {split} observations to {out_file}")


@app.command("synth-videos")
def synth_videos(
    ctx: typer.Context,
    out_dir: Annotated[Path, typer.Argument(help="Folder to write TASK/CLIP.mp4 into.", file_okay=False)],
    n_tasks: Annotated[int, typer.Option("--tasks", help="Tasks (at most 6).", min=1, max=6)] = 4,
    clips: Annotated[int, typer.Option(help="Clips per task.", min=1, max=10_000)] = 3,
    seed: Annotated[int, typer.Option(help="Same seed, same videos.", min=0, max=SEED_MAX)] = 0,
    stills: Annotated[
        Path | None, typer.Option(help="Also write one held-out still per task here.", file_okay=False)
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Write seeded synthetic labelled videos (mp4v) with known scene cuts, RHM-style.

    Each task has its own colours and motion, which the offline stub backend names: a
    runnable stand-in for a labelled video dataset, for a first `capa ingest`.

    Example: capa kb synth-videos videos --stills stills && capa ingest videos/
    """
    import numpy as np

    from capa.synth.video import PALETTES, write_dataset, write_still

    output_dir(out_dir)
    if stills is not None:
        output_dir(stills)
    written = write_dataset(out_dir, tasks=n_tasks, clips=clips, seed=seed)
    still_paths = []
    if stills is not None:
        rng = np.random.default_rng([seed, 1])
        for task in list(PALETTES)[:n_tasks]:
            still_paths.append(str(write_still(stills / f"{task.replace(' ', '-')}.jpg", task, rng)))
    if wants_json(ctx, as_json):
        print_json(
            {"clips": [{"path": str(c.path), "task": c.task, "cuts": c.cuts} for c in written], "stills": still_paths}
        )
        return
    err.print(f"wrote {len(written)} clips of {n_tasks} tasks under {out_dir}")
    if stills is not None:
        err.print(f"wrote {n_tasks} stills to {stills}")
