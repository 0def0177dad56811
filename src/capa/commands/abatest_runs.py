"""`capa abatest resume | list | report`: the commands over ABA runs already stored."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capa.commands import aba_tables as tables
from capa.commands.common import (
    JsonFlag,
    RayNice,
    err,
    finite,
    fmt,
    out,
    print_json,
    progress,
    reporter,
    state,
    table,
    wants_json,
)
from capa.core.errors import InputError


def resume_(
    ctx: typer.Context,
    run_id: Annotated[int, typer.Argument(help="The run, as `capa abatest list` shows it.", min=1, max=2**62)],
    checkpoint_seconds: Annotated[
        float, typer.Option("--checkpoint-seconds", parser=finite(0, 86_400), help="Store a block this often.")
    ] = 60.0,
    out_dir: Annotated[
        Path | None, typer.Option("--out", file_okay=False, help="Write the PNG plot and CSV here.")
    ] = None,
    executor: Annotated[
        str, typer.Option(help="A run computed in parts: where its missing parts are computed (local or ray).")
    ] = "local",
    ray_address: Annotated[
        str | None, typer.Option("--ray-address", envvar="RAY_ADDRESS", help="The Ray cluster's head, HOST:PORT.")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, max=256, help="A local Ray cluster's size.")] = 2,
    ray_nice: RayNice = 0,
    as_json: JsonFlag = False,
) -> None:
    """Continue a run that was interrupted (Ctrl-C, SIGTERM) or killed, from its last checkpoint.

    The resumed run ends exactly as it would have without the interruption: the checkpoint
    holds the learner, the environment and their random generators. A run still `running` is
    taken over only once its heartbeat is stale (its process is gone). A run computed in parts
    (`--executor ray`, `--part-trials`) has its missing parts computed; a part already stored is
    never stored again.

    Example: capa abatest resume 7
    """
    from capa.kb.aba_store import load_run
    from capa.rl.aba.runs import resume

    kb = state(ctx).kb()
    with kb.begin() as conn:
        stored = load_run(conn, run_id)
    if stored is None:
        raise InputError(f"no ABA run {run_id}; `capa abatest list` shows them")
    if "part_trials" in stored["config"]:
        if stored["status"] == "done":
            raise InputError(f"run {run_id} is complete; nothing to resume")
        from capa.rl.aba import sweeps
        from capa.rl.aba.executors import make_executor

        ex = make_executor(executor, ray_address, workers, ray_nice)
        with progress() as bar:
            job = bar.add_task(f"run {run_id}", total=None)
            run = sweeps.resume(kb, run_id, ex, progress=reporter(bar, job, f"run {run_id}"))
        tables.print_runs([run], wants_json(ctx, as_json), out_dir)
        return
    with progress() as bar:
        job = bar.add_task(f"run {run_id}", total=None)
        run = resume(kb, run_id, progress=reporter(bar, job, f"run {run_id}"), every_seconds=checkpoint_seconds)
    tables.print_runs([run], wants_json(ctx, as_json), out_dir)


def list_(ctx: typer.Context, as_json: JsonFlag = False) -> None:
    """The stored ABA runs. A run left `running` by a process that is gone (its heartbeat stale
    by 3 of its own intervals) is marked `interrupted` here, so `resume` or a new run takes it.

    Example: capa abatest list
    """
    from capa.kb.aba_store import list_runs, mark_abandoned
    from capa.rl.aba.runs import STALE_AFTER

    with state(ctx).kb().begin() as conn:
        mark_abandoned(conn, STALE_AFTER)
        runs = list_runs(conn)
    if wants_json(ctx, as_json):
        print_json(runs)
        return
    out.print(
        table(
            f"{len(runs)} runs",
            ["run", "learner", "condition", "trials", "seed", "seconds", "steps", "status"],
            [
                [
                    r["id"],
                    r["learner"],
                    r["condition"],
                    r["trials"],
                    r["seed"],
                    fmt(r["seconds"], 1),
                    f"{r['steps']:,}",
                    tables.status(r),
                ]
                for r in runs
            ],
            justify_right={"run", "trials", "seconds", "steps"},
        )
    )


def report_(
    ctx: typer.Context,
    run_ids: Annotated[
        list[int], typer.Argument(help="Run numbers, as `capa abatest list` shows them.", min=1, max=2**62)
    ],
    out_dir: Annotated[
        Path | None, typer.Option("--out", file_okay=False, help="Write the PNG plots and CSVs here.")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Median and IQR of epochs to success per phase, B/A1 and A2/A1, and the plots.

    With several runs `--out` also writes them one above the other on one x scale
    (compare-IDS.png): the seed's Fig. 6 for FixedEPOCH runs with different B lengths.

    Example: capa abatest report 3 4 5 6 --out plots/
    """
    from capa.kb.aba_store import load_run

    runs = []
    with state(ctx).kb().begin() as conn:
        for run_id in run_ids:
            run = load_run(conn, run_id)
            if run is None:
                raise InputError(f"no ABA run {run_id}; `capa abatest list` shows them")
            runs.append(run)
    tables.print_runs(runs, wants_json(ctx, as_json), out_dir)
    if out_dir is not None and len(runs) > 1:
        from capa.rl.aba import report

        path = report.plot_many(runs, out_dir / f"compare-{'-'.join(map(str, run_ids))}.png")
        err.print(f"wrote {path}")
