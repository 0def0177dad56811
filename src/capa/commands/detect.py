"""`capa detect`: is this observation a known task, a novel but similar one, or unfamiliar?"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape

from capa.commands import perception as opts
from capa.commands.common import JsonFlag, err, finite, fmt, out, print_json, state, table, wants_json
from capa.commands.methods import (
    DEFAULT,
    AlphaOpt,
    BetaOpt,
    JaccardOpt,
    MethodOpt,
    MuShareOpt,
    ParamOpt,
    method_from_options,
)
from capa.novelty import HYPOTHESES_THRESHOLDS

if TYPE_CHECKING:
    from capa.services import detect_run
    from capa.services.detection import Detections

SHOWN_ROWS = 20
_KNOWN, _SIMILAR = HYPOTHESES_THRESHOLDS


def detect(
    ctx: typer.Context,
    media: Annotated[
        list[Path] | None, typer.Argument(help="Images or videos to look at (through the vision and text models).")
    ] = None,
    keywords: Annotated[
        str | None, typer.Option("--keywords", "-k", help='Comma-separated keywords: "cup, coffee, chair".')
    ] = None,
    observations: Annotated[
        Path | None, typer.Option("--observations", "-o", dir_okay=False, help="JSONL of observations, one a line.")
    ] = None,
    method_name: MethodOpt = DEFAULT,
    alpha: AlphaOpt = None,
    jaccard: JaccardOpt = None,
    beta: BetaOpt = None,
    mu_share: MuShareOpt = None,
    params: ParamOpt = None,
    known_threshold: Annotated[
        float | None,
        typer.Option(
            parser=finite(0, 1),
            help="s from which a task is known (default: calibrated, "
            f"else the method's: {_KNOWN} hypotheses, 0.9 paper/evidence).",
        ),
    ] = None,
    similar_threshold: Annotated[
        float | None,
        typer.Option(
            parser=finite(0, 1),
            help=f"s from which a novel task is similar (default: calibrated, else {_SIMILAR} hypotheses, "
            "0.6 paper/evidence).",
        ),
    ] = None,
    clip_field: Annotated[
        str,
        typer.Option(
            "--clips",
            metavar="FIELD",
            help="JSONL field that groups lines into clips (a video's frames come as one clip "
            "by themselves); each clip is also decided as a whole, its frames' evidence combined. "
            "none: per observation only.",
        ),
    ] = "clip",
    alone: Annotated[
        bool,
        typer.Option(
            "--alone",
            help="Judge each observation by itself. By default (with the KB's own fit) frames of a batch "
            "that share two or more words the KB has never seen (rare in the batch, or much of what the "
            "two frames hold: frames of one new task) are judged on their evidence together.",
        ),
    ] = False,
    explain: Annotated[
        bool,
        typer.Option(
            "--explain",
            help="Show the per-task J and posterior (hypotheses: P(known), P(derived) per task and P(unrelated)).",
        ),
    ] = False,
    no_record: Annotated[bool, typer.Option("--no-record", help="Do not log the detections in the KB.")] = False,
    strict: Annotated[
        bool, typer.Option("--strict", help="Stop at the first bad JSONL line or unreadable file.")
    ] = False,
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
    """Score observations against the knowledge base: best task, similarity s, decision.

    s >= known threshold: known (act with the policy); s >= similar threshold: novel but
    similar (transfer from the best task); below: unfamiliar (explore). The seed's thresholds
    are 0.9 / 0.6; the default method, hypotheses, has its own (fitted once on held-out
    worlds, shown with the results), and `capa kb calibrate` fits others. Lines sharing a `clip` are also
    decided per clip, their evidence combined. Labelled JSONL (task, or synth's kind and
    similar_to) also prints the decision and best-task accuracy. Each detection is logged
    in the KB unless --no-record.

    Images and videos go through the same perception as `capa ingest` (one keyframe per scene),
    then the detector; one row per keyframe.

    Example: capa detect --keywords "cup, coffee, chair" --explain

    Example: capa detect frame.jpg clip.mp4 --json
    """
    from capa.services import detect_run

    inputs = detect_run.Inputs(media or None, keywords, observations).check()
    method = method_from_options(method_name, params, alpha=alpha, jaccard=jaccard, beta=beta, mu_share=mu_share)
    perception = opts.settings(ctx)
    config = perception() if inputs.media else None
    if config is not None:
        opts.announce(config)
    outcome = detect_run.run(
        state(ctx).kb(),
        inputs,
        method,
        known=known_threshold,
        similar=similar_threshold,
        record=not no_record,
        strict=strict,
        perception=config,
        clip_field=None if clip_field == "none" else clip_field,
        alone=alone,
        warn=lambda m: err.print(f"[yellow]warning:[/] {escape(m)}", markup=True, highlight=False),
    )
    _print(ctx, as_json, outcome, explain)


def _clip_rows(outcome: detect_run.Outcome) -> list[dict]:
    raws = outcome.raws
    return [
        {
            "clip": seg.clip,
            "first_frame": (raws[seg.frames[0]] or {}).get("frame"),
            "last_frame": (raws[seg.frames[-1]] or {}).get("frame"),
            "frames": len(seg.frames),
            "task": seg.result.task,
            "similarity": round(seg.result.similarity, 6),
            "decision": seg.result.decision,
        }
        for seg in outcome.segments
    ]


def _explain(found: Detections, i: int) -> None:
    """One observation's pieces: per task J and the posterior; the observation's one s."""
    parts, r = found.explain(i), found.results[i]
    title = f"observation {i + 1}: W = {' '.join(r.words)}; s = {fmt(r.similarity)}, {r.decision}"
    if r.outcomes is not None:
        title += (
            f" (P(known) {fmt(r.outcomes['p_known'])}, P(derived) {fmt(r.outcomes['p_derived'])}, "
            f"P(unrelated) {fmt(r.outcomes['p_unrelated'])})"
        )
        if r.pooled_with:
            title += f"; with the evidence of {r.pooled_with} other frame(s) sharing its new words"
        out.print(
            table(
                title,
                ["task", "J", "P(known)", "P(derived)"],
                [[p["task"], fmt(p["jaccard"]), fmt(p["p_known"]), fmt(p["p_derived"])] for p in parts],
                justify_right={"J", "P(known)", "P(derived)"},
            )
        )
        return
    out.print(
        table(
            title,
            ["task", "J", "log-likelihood", "posterior", "s_i"],
            [
                [p["task"], fmt(p["jaccard"]), fmt(p["loglik"], 3), fmt(p["posterior"]), fmt(p["similarity"])]
                for p in parts
            ],
            justify_right={"J", "log-likelihood", "posterior", "s_i"},
        )
    )


def _print(ctx: typer.Context, as_json: bool, outcome: detect_run.Outcome, explain: bool) -> None:
    found, raws, summary = outcome.found, outcome.raws, outcome.summary
    th = found.thresholds
    header = {
        **found.method.describe(),
        "known_threshold": th.thresholds.known,
        "similar_threshold": th.thresholds.similar,
        "thresholds_from": th.source,
        "kb_revision": found.matrix.revision,
    }
    if wants_json(ctx, as_json):
        detections = []
        for i, r in enumerate(found.results):
            row = r.as_dict()
            raw = raws[i]
            if raw is not None:
                row["source"], row["frame"] = raw.get("source"), raw.get("frame")
            if explain:
                row["tasks"] = found.explain(i, top=None)
            detections.append(row)
        print_json(
            {
                "detector": header,
                "detections": detections,
                "accuracy": summary or None,
                "clips": _clip_rows(outcome) or None,
                "clip_accuracy": outcome.clip_summary or None,
            }
        )
        return
    shown = found.results if explain or len(found.results) <= SHOWN_ROWS else found.results[:SHOWN_ROWS]

    def where(i: int) -> str:
        raw = raws[i]
        if not raw or raw.get("source") in (None, "--keywords"):
            return str(i + 1)
        return (
            f"{Path(raw['source']).name}:{raw.get('frame')}"
            if raw.get("frame") is not None
            else Path(raw["source"]).name
        )

    rows = [
        [where(i), r.task or "-", fmt(r.similarity), r.decision, " ".join(r.new_words[:6]) or "-"]
        for i, r in enumerate(shown)
    ]
    title = (
        f"method {found.method.name}, known >= {th.thresholds.known}, similar >= {th.thresholds.similar} ({th.source})"
    )
    out.print(table(title, ["#", "best task", "s", "decision", "new keywords"], rows, justify_right={"#", "s"}))
    if len(shown) < len(found.results):
        out.print(f"... {len(found.results) - len(shown)} more (use --json for all)")
    if explain:
        for i in range(len(shown)):
            _explain(found, i)
    if len(found.results) == 1 and found.results[0].new_words == found.results[0].words:
        out.print("none of these keywords is in the knowledge base: nothing known resembles it")
    counts = Counter(r.decision for r in found.results)
    if len(found.results) > 1:
        out.print("decisions: " + ", ".join(f"{d} {counts[d]}" for d in ("known", "similar", "unfamiliar")))
        pooled = sum(1 for r in found.results if r.pooled_with)
        if pooled:
            shared = int(getattr(found.method.params, "pool", 0))
            out.print(
                f"{pooled} of {len(found.results)} judged with the frames that share {shared} or more of their new "
                "words, rare in the batch or much of what the two hold (frames of one new task; --alone: each by "
                "itself)"
            )
    clips = _clip_rows(outcome)
    if clips:
        out.print(
            table(
                f"per clip ({len(clips)} segments in {len({c['clip'] for c in clips})} clips)",
                ["clip", "frames", "best task", "s", "decision"],
                [
                    [
                        c["clip"],
                        f"{c['first_frame']}-{c['last_frame']}" if c["first_frame"] is not None else c["frames"],
                        c["task"] or "-",
                        fmt(c["similarity"]),
                        c["decision"],
                    ]
                    for c in clips[:SHOWN_ROWS]
                ],
                justify_right={"s"},
            )
        )
        if len(clips) > SHOWN_ROWS:
            out.print(f"... {len(clips) - SHOWN_ROWS} more segments (use --json for all)")
    for label, acc in (("", summary), ("per clip, ", outcome.clip_summary)):
        if acc:
            task_acc = acc["task_accuracy"]
            out.print(
                f"{label}accuracy on {acc['labelled']} labelled: decision {acc['decision_accuracy']:.3f}"
                + (f", best task {task_acc:.3f}" if task_acc is not None else "")
            )
