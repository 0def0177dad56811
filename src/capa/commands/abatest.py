"""`capa abatest`: the ABA cart-pole transfer test (seed 001), stored and reported."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from capa.commands import aba_tables as tables
from capa.commands import abatest_runs as runs_commands
from capa.commands.common import (
    JsonFlag,
    RayNice,
    err,
    finite,
    key_values,
    progress,
    reporter,
    state,
    wants_json,
)
from capa.core.limits import MAX_NOISE, SEED_MAX

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase
    from capa.rl.aba.plan import Plan

app = typer.Typer(  # its help is the callback's docstring: conditions, storage, the example
    rich_markup_mode="markdown",
    invoke_without_command=True,
)


def _builtin_presets() -> str:
    """What each built-in preset sets, for --help (capa.rl.presets imports nothing heavy)."""
    from capa.rl.presets import BUILTIN

    return "; ".join(
        f"{name}: "
        + ", ".join(
            f"{learner} " + " ".join(f"{k}={v}" for k, v in entry.settings.items())
            for learner, entry in learners.items()
        )
        for name, learners in BUILTIN.items()
    )


@app.callback()
def abatest(
    ctx: typer.Context,
    learner: Annotated[
        str,
        typer.Option(
            help="Learners, comma-separated: q, pg, ddqn (alias dqn), ac, ppo, ona, and capa "
            "(novelty-aware, experimental)."
        ),
    ] = "ddqn",
    condition: Annotated[
        str, typer.Option(help="simple, invsig or fixedepoch (comma-separated: a run each).")
    ] = "simple",
    trials: Annotated[int, typer.Option(min=1, max=10_000, help="Independent trials (the seed uses 30).")] = 30,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Same seed, same results.")] = 0,
    max_epochs: Annotated[
        int, typer.Option(min=1, max=10**7, help="Cap per phase; then it counts as not reached.")
    ] = 1000,
    a_epochs: Annotated[int, typer.Option(min=1, max=10**7, help="fixedepoch: epochs of A1 and A2.")] = 250,
    b_epochs: Annotated[
        int, typer.Option(min=1, max=10**7, help="fixedepoch: epochs of B (the seed: 250, 500, 750, 1000).")
    ] = 250,
    success_window: Annotated[
        int,
        typer.Option(
            min=1,
            max=10**6,
            help="The success rule's window: a trial meets it "
            "when its last this-many epochs average >= 195 steps (the seed: 100).",
        ),
    ] = 100,
    change: Annotated[
        list[str] | None,
        typer.Option(
            help="What B changes: invert (the seed); force_left=K, force_right=K, push=K (both), delay=N (steps); "
            "sensors swap=I,J, flip=I, scale=I:K, offset=RAD (angle), bias=I:B; gravity=K, length=K, masspole=K, "
            "friction=MU; ramps drift=K (gravity to xK), drift_masspole=K, drift_length=K, drift_push=K. "
            "Readings I: 0 x, 1 v, 2 angle, 3 angular velocity. Repeat it for several changes at once "
            "(--change invert --change swap=0,2); each kind once, a sensor kind once per reading "
            "(--change scale=1:0.5 --change scale=3:2). Default: invert (capa.rl.envs.changes)."
        ),
    ] = None,
    change_steps: Annotated[
        int, typer.Option(min=1, max=1_000_000, help="Steps of B over which a ramp (drift=K ...) goes from x1 to xK.")
    ] = 20_000,
    noise: Annotated[
        float,
        typer.Option(
            parser=finite(0, MAX_NOISE),
            help="Sensor noise: std added to every observed value (the seed gives no size).",
        ),
    ] = 0.0,
    noise_phases: Annotated[
        str,
        typer.Option(
            "--noise-phases",
            help="The phases read with that noise, comma-separated: the seed's abstract puts it "
            "in B only (--noise-phases B).",
        ),
    ] = "A1,B,A2",
    overrides: Annotated[
        list[str] | None, typer.Option("--set", help="Learner setting, key=value (repeatable).")
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            help="Named settings: built in (seed001, the readings of the seed's text its findings support best: "
            f"{_builtin_presets()}) or stored by `capa tune`; --set goes on top; a learner the preset lacks "
            "runs with its defaults. `capa tune presets` lists them all."
        ),
    ] = None,
    out_dir: Annotated[
        Path | None, typer.Option("--out", file_okay=False, help="Write the PNG plot and CSV here.")
    ] = None,
    ona_bin: Annotated[str | None, typer.Option("--ona-bin", help="ONA's NAR binary [env CAPA_ONA_BIN].")] = None,
    workers: Annotated[
        int,
        typer.Option(
            min=1,
            max=256,
            help="Runs in this many processes at once (local); a local Ray cluster's size (ray; 1: every core).",
        ),
    ] = 1,
    executor: Annotated[
        str,
        typer.Option(
            help="Where the work is computed: local (this machine), or ray - a Ray cluster at --ray-address, a local "
            "one when none is given. This process stores what comes back (workers never open the database)."
        ),
    ] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option(
            "--ray-address",
            envvar="RAY_ADDRESS",
            help="The Ray cluster's head, HOST:PORT (`ray start --head` prints it).",
        ),
    ] = None,
    ray_nice: RayNice = 0,
    part_trials: Annotated[
        int,
        typer.Option(
            "--part-trials",
            min=0,
            max=10_000,
            help="Split each run into parts of this many trials, computed apart (in parallel on Ray) and stored as "
            "each ends; 0: one part. The same split gives the same results on either executor.",
        ),
    ] = 0,
    checkpoint_seconds: Annotated[
        float,
        typer.Option(
            "--checkpoint-seconds",
            parser=finite(0, 86_400),
            help="Store the epochs done and a checkpoint this often: a kill loses at most this much work, "
            "and `capa abatest resume RUN` continues from the checkpoint.",
        ),
    ] = 60.0,
    as_json: JsonFlag = False,
) -> None:
    """The ABA cart-pole test (seed 001): each trial learns A1, the forces invert (B), then A2.

    `simple` and `invsig` switch phase when a trial averages >= 195 steps over its last 100
    epochs (`invsig` also shows the phase as a fifth observation); `fixedepoch` after fixed
    epoch counts. Every epoch of every trial is stored; `capa abatest list` and
    `capa abatest report RUN` read them back.

    `--change` tries another change in B than the inversion; `--noise` adds sensor noise. For
    learners that report novelty (capa) a second table gives detection delays and false alarms.

    Each run is stored as it goes; Ctrl-C stops it at the next step and keeps it, and
    `capa abatest resume RUN` continues an interrupted or killed run to the same result.

    `--condition` and `--learner` take comma-separated lists: one run each. With
    `--executor ray` they are computed on a Ray cluster, in parts of `--part-trials` trials.

    Example: capa abatest --learner dqn --condition invsig --trials 30
    """
    if ctx.invoked_subcommand is not None:
        return
    from capa.rl.aba.plan import plan

    kb = state(ctx).kb()
    config = dict(
        trials=trials,
        seed=seed,
        max_epochs=max_epochs,
        a_epochs=a_epochs,
        b_epochs=b_epochs,
        change="+".join(change or ["invert"]),
        change_steps=change_steps,
        noise=noise,
        noise_phases=noise_phases,
        success_window=success_window,
    )
    chosen = plan(
        kb,
        learners=learner,
        conditions=condition,
        config=config,
        overrides=key_values(overrides, "--set"),
        preset=preset,
        ona_bin=ona_bin,
        part_trials=part_trials,
    )
    for note in chosen.notes:
        err.print(f"warning: {note}", highlight=False, markup=False)
    as_json = wants_json(ctx, as_json)
    if executor != "local" or part_trials:
        _run_sweeps(kb, chosen, part_trials, executor, ray_address, workers, as_json, out_dir, ray_nice)
    elif workers > 1 and len(chosen.jobs) > 1:
        _run_parallel(kb, chosen, workers, as_json, out_dir)
    else:
        _run_each(kb, chosen, checkpoint_seconds, as_json, out_dir)


def _run_parallel(kb: KnowledgeBase, chosen: Plan, workers: int, as_json: bool, out_dir: Path | None) -> None:
    from capa.rl.aba.runs import run_parallel

    with progress() as bar:
        job = bar.add_task(f"{len(chosen.jobs)} runs", total=len(chosen.jobs))
        runs = run_parallel(kb, chosen.with_settings(), workers, finished=lambda run: bar.advance(job))
    tables.print_runs(runs, as_json, out_dir)


def _run_each(kb: KnowledgeBase, chosen: Plan, every_seconds: float, as_json: bool, out_dir: Path | None) -> None:
    """One run after the other, each with its own progress bar and its table as it ends."""
    from capa.rl.aba.runs import run_and_store

    runs = []
    for name, settings, config in chosen.with_settings():
        with progress() as bar:
            label = f"{name} {config.condition}"
            job = bar.add_task(label, total=None)
            run = run_and_store(
                kb, name, config, settings, progress=reporter(bar, job, label), every_seconds=every_seconds
            )
        runs.append(run)
        if not as_json:
            tables.print_run(run, out_dir)
    if as_json:
        tables.print_runs(runs, True, out_dir)


def _run_sweeps(
    kb: KnowledgeBase,
    chosen: Plan,
    part_trials: int,
    executor: str,
    ray_address: str | None,
    workers: int,
    as_json: bool,
    out_dir: Path | None,
    ray_nice: int = 0,
) -> None:
    from capa.rl.aba import sweeps
    from capa.rl.aba.executors import make_executor

    ex = make_executor(executor, ray_address, workers if workers > 1 else os.cpu_count() or 1, ray_nice)
    plan = [sweeps.Sweep(name, settings, config, part_trials) for name, settings, config in chosen.with_settings()]
    with progress() as bar:
        label = f"{len(plan)} run{'s' if len(plan) > 1 else ''} on {ex.name} ({ex.workers} workers)"
        job = bar.add_task(label, total=None)
        runs = sweeps.run_all(kb, plan, ex, progress=reporter(bar, job, label))
    tables.print_runs(runs, as_json, out_dir)


# The commands over stored runs (resume, list, report) live beside this one; registered here
# so that `capa abatest --help` lists them under the test they belong to.
app.command("resume")(runs_commands.resume_)
app.command("list")(runs_commands.list_)
app.command("report")(runs_commands.report_)
