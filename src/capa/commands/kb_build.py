"""`capa kb build`: count labelled observations into the AKB, let it calibrate the detector on
itself, and train the task-set policy - each a service; this parses, shows progress and prints."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape

from capa.commands import calibrate as calibrate_cmd
from capa.commands.common import JsonFlag, err, fmt, out, print_json, progress, state, table, wants_json
from capa.core.errors import InputError

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase


def _line_count(path: Path) -> int:
    with path.open("rb") as handle:
        return sum(block.count(b"\n") for block in iter(lambda: handle.read(1 << 20), b""))


def build(
    ctx: typer.Context,
    sources: Annotated[
        list[Path] | None,
        typer.Argument(help="JSONL files, one labelled observation a line.", show_default=False),
    ] = None,
    from_observations: Annotated[
        bool, typer.Option("--from-observations", help="Count the labelled observations `capa ingest` stored.")
    ] = False,
    strict: Annotated[
        bool, typer.Option("--strict", help="Stop at the first bad line, before anything is written.")
    ] = False,
    no_policy: Annotated[
        bool,
        typer.Option(
            "--no-policy",
            help="Only count: do not train the task-set policy (detection needs none; `capa adapt` does).",
        ),
    ] = False,
    retrain_policy: Annotated[
        bool, typer.Option("--retrain-policy", help="Train the task-set policy again even if it is up to date.")
    ] = False,
    policy_episodes: Annotated[
        int,
        typer.Option(min=1, max=10**7, help="PPO episodes of the task-set policy's isolated learning (seed 000: 500)."),
    ] = 500,
    continue_policy: Annotated[
        bool,
        typer.Option(
            "--continue-policy",
            help="Train the stored policy further instead of from scratch, keeping "
            "what `capa adapt` taught it online; new tasks get actions (a transfer's from its parent).",
        ),
    ] = False,
    policy_preset: Annotated[
        str | None,
        typer.Option(
            "--policy-preset",
            help="Train the task-set policy with a preset's settings "
            "(`capa kb policy tune` stores them); the seed's otherwise.",
        ),
    ] = None,
    no_self_calibration: Annotated[
        bool,
        typer.Option(
            "--no-self-calibration",
            help="Keep the packaged detector settings: do not let the KB fit "
            "its own thresholds and novelty model from its observations (`capa kb calibrate --self`).",
        ),
    ] = False,
    as_json: JsonFlag = False,
) -> None:
    """Build or extend the knowledge base from labelled observations (isolated learning).

    Then, unless `--no-policy`, the PPO task-set policy (which response set to answer with)
    is trained on the same observations with seed 000's settings and stored; it is trained
    again when the KB has changed since (`capa kb policy` shows it). Every task gets a
    response set (`capa kb responses list`).

    Each line: {"task": "drinking", "keywords": ["cup", "coffee"], "source": "clip12.mp4",
    "frame": 40}. "keywords" may also be counts: {"cup": 600, "coffee": 1400}. Keywords are
    normalised (lower case, lemmatised, stop words dropped). Observations already stored are
    skipped, so building the same input twice counts nothing twice, and an interrupted build
    is completed by running it again. Bad lines are named and skipped (--strict stops).

    Then the KB calibrates the detector on itself (no novelty labels needed): it holds tasks
    out in turn and mixes tasks into made-up derived ones, and fits the thresholds and the
    novelty model to its own vocabulary (docs/novelty.md); `capa detect` uses the result.

    Example: capa kb synth --split train --out train.jsonl && capa kb build train.jsonl
    """
    from capa.services import build as build_service
    from capa.services.jsonl import check_paths

    if not sources and not from_observations and not retrain_policy and not continue_policy:
        raise InputError("give JSONL files to build from, --from-observations, --retrain-policy or --continue-policy")
    if retrain_policy and continue_policy:
        raise InputError("--retrain-policy starts from scratch, --continue-policy from the stored policy: give one")
    kb = state(ctx).kb()
    reports = []
    if sources:
        check_paths(sources)
        total = sum(_line_count(p) for p in sources)
        with progress(total > 5_000) as bar:
            job = bar.add_task("building", total=total)
            reports.append(
                build_service.build_from_jsonl(
                    kb,
                    sources,
                    strict=strict,
                    on_bad=lambda m: err.print(f"[yellow]warning:[/] skipped {escape(m)}", markup=True),
                    on_warn=lambda m: err.print(f"[yellow]warning:[/] {escape(m)}", markup=True),
                    progress=lambda n: bar.advance(job, n),
                )
            )
    if from_observations:
        pending = build_service.pending_count(kb)
        with progress(pending > 5_000) as bar:
            job = bar.add_task("counting observations", total=pending)
            reports.append(build_service.build_from_observations(kb, progress=lambda n: bar.advance(job, n)))
    data = [r.as_dict() for r in reports]
    if reports and not no_self_calibration:
        fitted = calibrate_cmd.self_calibration(kb)
        data = [{**d, "self_calibration": fitted} for d in data]
    trained = None if no_policy else _train_policy(kb, retrain_policy, policy_episodes, continue_policy, policy_preset)
    if wants_json(ctx, as_json):
        if trained is not None:
            data = [{**d, "policy": trained} for d in data] if data else [{"policy": trained}]
        print_json(data[0] if len(data) == 1 else data)
        return
    for d in data:
        rows = [
            ["observations read", d["lines"]],
            ["added", d["added"]],
            ["already stored (skipped)", d["skipped"]],
            ["bad lines (skipped)", d["bad_lines"]],
            ["keyword counts added", d["increments"]],
            ["new tasks", d["new_tasks"]],
            ["new keywords", d["new_keywords"]],
            ["tasks in the KB", d["tasks"]],
            ["seconds", fmt(d["seconds"], 2)],
        ]
        out.print(table("build", ["", "value"], rows, justify_right={"value"}))
    if trained and trained["status"] in ("trained", "continued"):
        title = (
            "task-set policy (PPO, isolated learning)"
            if trained["status"] == "trained"
            else f"task-set policy (PPO, continued from policy {trained['continued_from']})"
        )
        out.print(
            table(
                title,
                ["", "value"],
                [
                    ["policy", trained["policy"]],
                    ["episodes", trained["episodes"]],
                    ["training observations", trained["observations"]],
                    ["right sets, last 50 episodes (sampled)", fmt(trained["final_accuracy"], 3)],
                    ["right sets, greedy, training observations", fmt(trained["greedy_accuracy"], 3)],
                    ["seconds", fmt(trained["seconds"], 1)],
                ],
                justify_right={"value"},
            )
        )
    elif trained:
        err.print("task-set policy: up to date with the KB (--retrain-policy trains it again)")


def _train_policy(
    kb: KnowledgeBase, retrain: bool, episodes: int, continue_: bool = False, preset: str | None = None
) -> dict:
    from capa.rl.taskset import training as taskset_service
    from capa.rl.taskset.policy import TaskSetConfig

    config = TaskSetConfig(episodes=episodes)
    if preset is not None:
        from capa.rl.learners.base import apply_overrides
        from capa.rl.named_presets import settings_for

        config = apply_overrides(config, settings_for(kb, preset, "taskset"))

    def announce(n: int, observations: int) -> None:
        bar.update(job, total=n)
        err.print(
            f"training the task-set policy (what `capa adapt` acts with): {n} PPO episodes over "
            f"{observations} labelled observations; --no-policy skips it (detection needs none)",
            highlight=False,
        )

    with progress() as bar:
        job = bar.add_task("training the task-set policy", total=config.episodes)
        if continue_ and taskset_service.load(kb) is not None:
            return taskset_service.continue_training(
                kb, episodes, progress=lambda n: bar.update(job, completed=n), announce=announce
            )
        return taskset_service.ensure(
            kb, config, retrain, progress=lambda n: bar.update(job, completed=n), announce=announce
        )
