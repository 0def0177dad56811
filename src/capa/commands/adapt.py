"""`capa adapt`: deployment over a stream - detect, act / transfer / explore, learn from feedback."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from capa.commands import perception as opts
from capa.commands.common import (
    JsonFlag,
    err,
    finite,
    fmt,
    out,
    print_json,
    progress,
    state,
    table,
    wants_json,
)
from capa.core.errors import InputError
from capa.core.limits import MANY, SEED_MAX

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


SAID = 20


def _show(report: dict, steps: list[dict], plot: str | None) -> None:
    rows: list[list[Any]] = [
        ["observations (labelled)", f"{report['observations']} ({report['labelled']})"],
        ["novelty-detection accuracy (seed 000: 89 %)", _pct(report["novelty_detection_accuracy"])],
        ["  against the AKB as it has grown", _pct(report["novelty_detection_accuracy_growing_akb"])],
        ["adaptation accuracy (seed 000: 80 %)", _pct(report["adaptation_accuracy"])],
        *[[f"  when the truth was {k}", _pct(v)] for k, v in report["adaptation_by_truth"].items()],
        [
            "decisions known / similar / unfamiliar",
            " / ".join(str(report["decisions"].get(k, 0)) for k in ("known", "similar", "unfamiliar")),
        ],
        ["tasks learned (transfer or explore)", len(report["tasks_learned"])],
    ]
    made = report["tasks_made"]
    if made and any(t["purity"] is not None for t in made.values()):
        purity = [t["purity"] for t in made.values() if t["purity"] is not None]
        rows.append(
            [
                "  their purity (share from one true task), mean / lowest",
                f"{100 * sum(purity) / len(purity):.1f} % / {100 * min(purity):.1f} %",
            ]
        )
    out.print(
        table(
            f"adapt run {report['run']} ({report['status']}): {report['source']}",
            ["", "value"],
            rows,
            justify_right={"value"},
        )
    )
    if report["confusion"]:
        worst = sorted(report["confusion"].items(), key=lambda kv: -sum(kv[1].values()))[:15]
        out.print(
            table(
                "per task: the sets chosen (most frequent first)",
                ["truth label", "chosen sets"],
                [[label, ", ".join(f"{k} x{n}" for k, n in list(c.items())[:4])] for label, c in worst],
            )
        )
    else:  # unlabelled: what the robot did and said
        out.print(
            table(
                f"what the robot said (first {min(SAID, len(steps))})",
                ["#", "nearest task", "s", "decision", "set", "response"],
                [
                    [
                        st["seq"],
                        st["nearest_task"] or "-",
                        fmt(st["similarity"], 3),
                        st["decision"],
                        st["chosen_set"],
                        st["response"],
                    ]
                    for st in steps[:SAID]
                ],
            )
        )
    if plot:
        err.print(f"wrote {plot}")


def _report(kb: KnowledgeBase, run_id: int, out_dir: Path | None) -> tuple[dict, list[dict], str | None]:
    from capa.adapt import report as adapt_report
    from capa.kb import adapt_store

    with kb.begin() as conn:
        run = adapt_store.get_run(conn, run_id)
        if run is None:
            raise InputError(f"no adapt run {run_id}; `capa adapt --list` shows them")
        steps = adapt_store.steps(conn, run_id)
        candidates = adapt_store.candidate_tasks(conn, run_id)
    report = adapt_report.evaluate(run, steps, candidates)
    plot = str(adapt_report.plot(run, steps, out_dir / f"adapt{run_id}-curve.png")) if out_dir else None
    return report, steps, plot


def adapt(
    ctx: typer.Context,
    sources: Annotated[
        list[str] | None,
        typer.Argument(
            help='A keyword JSONL stream ("task", "kind", "similar_to" are feedback), videos, images and '
            "folders of them (videos/TASK/CLIP.mp4: the folder is the label), or a live stream OpenCV opens "
            "(rtsp://..., http://..., /dev/video0, a camera index).",
            show_default=False,
        ),
    ] = None,
    watch: Annotated[
        Path | None,
        typer.Option(
            "--watch",
            file_okay=False,
            help="Watch this folder: every video or image that appears is processed once (also across restarts), "
            "until Ctrl-C.",
        ),
    ] = None,
    live: Annotated[
        bool,
        typer.Option(
            "--live",
            help="Play the one SOURCE file as a live stream (as a camera would give it: keyframes cut on the fly).",
        ),
    ] = False,
    poll: Annotated[
        float, typer.Option(parser=finite(0.05, 3600), help="--watch: seconds between looks at the folder.")
    ] = 1.0,
    settle: Annotated[
        float,
        typer.Option(
            parser=finite(0, 3600),
            help="--watch: a file is taken once its size and time stamp have not changed for this many seconds.",
        ),
    ] = 1.0,
    every: Annotated[
        float,
        typer.Option(
            parser=finite(0.1, 3600, above=False), help="Live streams: seconds between keyframes within one long scene."
        ),
    ] = 5.0,
    from_observations: Annotated[
        bool, typer.Option("--from-observations", help="Adapt over the observations `capa ingest` stored.")
    ] = False,
    again: Annotated[
        bool,
        typer.Option(
            "--again",
            "--restart",
            help="Adapt over the whole stream again in a new run, counting again what an earlier run over it counted "
            "(without it a rerun goes on from where the last run over the stream, or over its beginning, stopped).",
        ),
    ] = False,
    group_jaccard: Annotated[
        float,
        typer.Option(
            parser=finite(0, 1),
            help="Novel observations at least this alike (keyword Jaccard), of the same nearest task, belong together.",
        ),
    ] = 0.25,
    group_size: Annotated[
        int,
        typer.Option(
            min=1, max=MANY, help="... and this many of them make a provisional task real (or merge into a known one)."
        ),
    ] = 3,
    no_feedback: Annotated[
        bool,
        typer.Option(
            "--no-feedback",
            help="Unlabelled deployment: labels in the stream are only scored against, never learned from.",
        ),
    ] = False,
    response_seed: Annotated[
        int, typer.Option(min=0, max=SEED_MAX, help="Which sentence of a set the robot says; same seed, same words.")
    ] = 0,
    report_run: Annotated[
        int | None, typer.Option("--report", min=1, max=2**62, help="Show stored run N instead of running.")
    ] = None,
    list_runs: Annotated[bool, typer.Option("--list", help="List the stored runs instead of running.")] = False,
    out_dir: Annotated[
        Path | None, typer.Option("--out", file_okay=False, help="Write the learning curve (PNG) here.")
    ] = None,
    as_json: JsonFlag = False,
    vision_backend: opts.VisionBackend = None,
    vision_url: opts.VisionUrl = None,
    vision_model: opts.VisionModel = None,
    text_backend: opts.TextBackend = None,
    text_url: opts.TextUrl = None,
    text_model: opts.TextModel = None,
    concurrency: opts.Concurrency = None,
    prompt_file: opts.PromptFile = None,
    seed: opts.Seed = 0,
    detector: opts.Detector = "adaptive",
    threshold: opts.Threshold = None,
    min_scene_len: opts.MinScene = 0.5,
    max_frames: opts.MaxFrames = 16,
    frame_skip: opts.FrameSkip = 1,
    connect_timeout: opts.ConnectTimeout = 5.0,
    read_timeout: opts.ReadTimeout = 300.0,
    retries: opts.Retries = 3,
    vision_max_tokens: opts.VisionTokens = opts.DESCRIPTION_TOKENS,
    text_max_tokens: opts.TextTokens = opts.KEYWORD_TOKENS,
) -> None:
    """Deploy the agent over a stream of observations: detect, act / transfer / explore, and
    learn from the labels as feedback (seed 000, Sec. IV-V).

    Each observation is detected against the AKB as it is now; a known one gets the policy's
    response set, a similar one is answered from the most similar task's set and kept as a
    candidate of a task derived from it, an unfamiliar one is answered from the explore set
    and kept too; enough alike candidates become a task (or, judged together, merge into a
    known one), so an unlabelled stream runs as long as it lasts. Labels are the environment's
    feedback: a wrong set costs -1, updates the policy and moves the keywords where they belong.
    Each observation commits on its own; run it again after a kill and it resumes, run it on a
    stream that grew and it goes on with what is new (nothing is counted twice unless --again).
    Prints the seed's two accuracies.

    Example: capa kb synth --split stream --out stream.jsonl && capa adapt stream.jsonl --out plots/

    Example: capa adapt videos/ (or: capa ingest videos/ && capa adapt --from-observations)

    Example: capa adapt --watch incoming/   (or a camera: capa adapt rtsp://robot.local/cam)
    """
    kb = state(ctx).kb()
    perception = opts.settings(ctx)
    if list_runs:
        _list(kb, wants_json(ctx, as_json))
        return
    if report_run is None:
        from capa.adapt import adapter as adapt_service
        from capa.adapt import run as adapt_run

        config = adapt_service.AdaptConfig(
            seed=response_seed, group_jaccard=group_jaccard, group_size=group_size, feedback=not no_feedback
        )
        if watch is not None or live or (len(sources or []) == 1 and _is_stream((sources or [""])[0])):
            from capa.commands.adapt_live import run_live

            report_run = run_live(
                ctx,
                kb,
                config,
                perception,
                sources or [],
                watch,
                live=live,
                poll=poll,
                settle=settle,
                every=every,
                as_json=wants_json(ctx, as_json),
                from_observations=from_observations,
            )
            report, steps, plot = _report(kb, report_run, out_dir)
            if not wants_json(ctx, as_json):
                _show(report, steps, plot)
            return
        from capa.adapt.streams import open_stream

        stream = open_stream(
            kb,
            [Path(s) for s in sources or []],
            from_observations,
            perception,
            announce=opts.announce,
            warn=lambda m: err.print(f"[yellow]warning:[/] {m}", markup=True, highlight=False),
        )
        with progress() as bar:
            job = bar.add_task("adapting", total=None)
            report_run = adapt_run.run(
                kb,
                stream,
                config,
                again=again,
                progress=lambda done, total: bar.update(job, completed=done, total=total),
                said=lambda message: err.print(message, highlight=False),
            )
    report, steps, plot = _report(kb, report_run, out_dir)
    if wants_json(ctx, as_json):
        print_json(
            {
                **report,
                "plot": plot,
                "responses": [
                    {k: st[k] for k in ("seq", "decision", "similarity", "nearest_task", "chosen_set", "response")}
                    for st in steps
                ],
            }
        )
        return
    _show(report, steps, plot)


def _is_stream(source: str) -> bool:
    from capa.perception.live import is_stream

    return is_stream(source)


def _list(kb: KnowledgeBase, as_json: bool) -> None:
    from capa.kb.adapt_store import list_runs

    with kb.begin() as conn:
        runs = list_runs(conn)
    if as_json:
        print_json(runs)
        return
    out.print(
        table(
            f"{len(runs)} adapt runs",
            ["run", "source", "status", "done"],
            [[r["id"], r["source"], r["status"], f"{r['position']}/{r['total']}"] for r in runs],
        )
    )
