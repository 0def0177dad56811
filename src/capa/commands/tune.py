"""`capa tune`: search a learner's settings with Optuna on A1; the best become a preset."""

from __future__ import annotations

from typing import Annotated

import typer

from capa.commands.common import JsonFlag, RayNice, fmt, key_values, out, print_json, progress, state, table, wants_json
from capa.core.limits import SEED_MAX

app = typer.Typer(rich_markup_mode="markdown", invoke_without_command=True)


@app.callback()
def tune(
    ctx: typer.Context,
    learner: Annotated[str, typer.Option(help="The learner to tune: q, pg, ddqn, ac, ppo, ona or capa.")] = "ddqn",
    study: Annotated[
        str | None,
        typer.Option(
            help="The study's name (default LEARNER-a1). Running again adds settings to it; the best so far is "
            "saved as the preset of the same name."
        ),
    ] = None,
    settings: Annotated[int, typer.Option(min=1, max=100_000, help="How many settings to try in this call.")] = 20,
    trials: Annotated[int, typer.Option(min=1, max=10_000, help="ABA trials per setting, all seeded alike.")] = 10,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="The trials' and the sampler's seed.")] = 0,
    max_epochs: Annotated[int, typer.Option(min=1, max=10**7, help="A1's cap per trial.")] = 500,
    success_window: Annotated[
        int, typer.Option(min=1, max=10**6, help="The success rule's window (the seed: 100).")
    ] = 100,
    every: Annotated[int, typer.Option(min=1, max=10**6, help="Epochs between reports to the pruner.")] = 25,
    table1: Annotated[
        bool,
        typer.Option(
            "--table1",
            help="Search Table 1's settings too (the seed gives them; "
            "by default only what it leaves open is searched).",
        ),
    ] = False,
    ranges: Annotated[
        list[str] | None,
        typer.Option(
            "--range", help="Narrow a searched setting: lr=0.0001:0.01, loss=mse (repeatable; never beyond its space)."
        ),
    ] = None,
    fixed: Annotated[
        list[str] | None, typer.Option("--set", help="A setting the same for every try, key=value.")
    ] = None,
    executor: Annotated[
        str, typer.Option(help="local, or ray (settings tried in parallel on a Ray cluster).")
    ] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option(
            "--ray-address", envvar="RAY_ADDRESS", help="The Ray cluster's head, HOST:PORT; none: a local one."
        ),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, max=256, help="A local Ray cluster's size.")] = 2,
    ray_nice: RayNice = 0,
    as_json: JsonFlag = False,
) -> None:
    """Search a learner's settings on A1 with Optuna; the best are saved as a preset.

    The objective is seed 001's "tuned such that the task could be reliably performed": trials
    meeting the success rule in A1 first, fewer epochs to it second. A setting behind the
    median of the others is stopped early (pruned). By default only the settings the seed
    leaves open are searched; `--table1` adds the rates and discounts of its Table 1.
    The study is stored in the same database (`capa tune list`, `capa tune show STUDY`).

    Example: capa tune --learner ddqn --settings 30 && capa abatest --learner ddqn --preset ddqn-a1
    """
    if ctx.invoked_subcommand is not None:
        return
    from capa.commands.common import reporter
    from capa.rl.aba.executors import make_executor
    from capa.rl.aba.tune import TuneSpec
    from capa.rl.aba.tune import tune as run_tune

    name = study or f"{learner.lower()}-a1"
    spec = TuneSpec(
        learner=learner,
        study=name,
        settings=settings,
        trials=trials,
        seed=seed,
        max_epochs=max_epochs,
        success_window=success_window,
        every=every,
        table1=table1,
        ranges=key_values(ranges, "--range"),
        fixed=key_values(fixed, "--set"),
    )
    spec.config()  # a bad epoch count or window fails before the study is made
    kb = state(ctx).kb()
    ex = make_executor(executor, ray_address, workers, ray_nice)
    with progress() as bar:
        job = bar.add_task(f"tuning {learner} ({name})", total=settings)
        summary = run_tune(kb, spec, ex, progress=reporter(bar, job, f"tuning {learner}", unit="settings"))
    _print_study(summary, wants_json(ctx, as_json))


def _print_study(summary: dict, as_json: bool) -> None:
    if as_json:
        print_json(summary)
        return
    attrs = summary["attrs"]
    cap = attrs.get("max_epochs") or 0
    rows = [
        [
            t["number"],
            _state(t),
            fmt(t["value"] if t["state"] == "complete" else None, 3),
            "" if t["reached"] is None else f"{t['reached']}/{attrs.get('trials')}",
            "" if t["median_epochs"] is None else _epochs(t["median_epochs"], cap),
            fmt(t["seconds"], 1),
            ", ".join(f"{k}={_short(v)}" for k, v in t["params"].items()),
        ]
        for t in summary["settings_tried"]
    ]
    out.print(
        table(
            f"study {summary['study']}: {attrs.get('learner')} on A1, {attrs.get('trials')} trials a setting, "
            f"cap {attrs.get('max_epochs')} epochs",
            ["#", "state", "value", "met rule", "median epochs", "s", "settings"],
            rows,
            justify_right={"#", "value", "median epochs", "s"},
        )
    )
    best = summary["best"]
    if best is None:
        out.print("no setting finished yet")
        return
    preset = summary.get("preset", summary["study"])
    out.print(
        f"best: #{best['number']}, {best['reached']}/{attrs.get('trials')} met the rule, median "
        f"{_epochs(best['median_epochs'], cap)} epochs; preset {preset}: capa abatest --learner {attrs.get('learner')} "
        f"--preset {preset}",
        highlight=False,
    )


def _state(t: dict) -> str:
    if t["state"] == "pruned" and t["last_report"]:
        epochs, rolling = t["last_report"]
        return f"pruned at {epochs} ({rolling:.0f} steps)"
    return t["state"]


def _epochs(median: float, cap: int) -> str:
    from capa.rl.aba.tune import median_text

    return median_text(median, cap)


def _short(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


@app.command("list")
def list_(ctx: typer.Context, as_json: JsonFlag = False) -> None:
    """The studies stored in this database.

    Example: capa tune list
    """
    from capa.rl.aba.tune import list_studies

    rows = list_studies(state(ctx).kb())
    if wants_json(ctx, as_json):
        print_json(rows)
        return
    out.print(
        table(
            f"{len(rows)} studies",
            ["study", "learner", "settings tried", "best value", "best met rule"],
            [
                [
                    r["study"],
                    r["learner"],
                    r["settings_tried"],
                    fmt(r["best_value"], 3),
                    "" if r["best_reached"] is None else f"{r['best_reached']}/{r['trials']}",
                ]
                for r in rows
            ],
            justify_right={"settings tried", "best value"},
        )
    )


@app.command("show")
def show(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="The study, as `capa tune list` shows it.")],
    as_json: JsonFlag = False,
) -> None:
    """Every setting a study tried, its outcome, and the best.

    Example: capa tune show ddqn-a1
    """
    from capa.rl.aba.tune import show as show_study

    _print_study(show_study(state(ctx).kb(), name), wants_json(ctx, as_json))


@app.command("presets")
def presets_(ctx: typer.Context, as_json: JsonFlag = False) -> None:
    """The presets `abatest --preset NAME` takes: built in, and the best of each study.

    Example: capa tune presets
    """
    from capa.rl.named_presets import list_all

    rows = list_all(state(ctx).kb())
    if wants_json(ctx, as_json):
        print_json(rows)
        return
    out.print(
        table(
            f"{len(rows)} presets",
            ["preset", "learner", "settings", "from"],
            [
                [
                    r["name"],
                    r["learner"],
                    " ".join(f"{k}={v}" for k, v in r["settings"].items()) or "(defaults)",
                    r["source"],
                ]
                for r in rows
            ],
        )
    )
