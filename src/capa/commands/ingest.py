"""`capa ingest PATH...`: videos and images -> keyframes -> keywords -> stored observations."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capa.commands import perception as opts
from capa.commands.common import JsonFlag, fmt, out, print_json, progress, state, table, wants_json
from capa.core.errors import CapaError, InputError


def ingest(
    ctx: typer.Context,
    paths: Annotated[list[Path], typer.Argument(help="Video or image files, or folders of them.")],
    label: Annotated[str | None, typer.Option(help="Label every clip with this task.")] = None,
    unlabelled: Annotated[bool, typer.Option("--unlabelled", help="Store clips without a task label.")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="Stop at the first file that fails.")] = False,
    keep_going: Annotated[
        bool,
        typer.Option(
            "--keep-going",
            help="Exit 0 even when some files failed (each is warned about and recorded as failed); "
            "without it a run with failures exits 1, so a script notices.",
        ),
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
    """Describe every keyframe of videos and images and store the keywords as observations.

    One keyframe per scene (the middle frame; PySceneDetect finds the cuts), one per image. A
    vision-language model describes it, a text model distils keywords, and each clip is
    committed whole. The layout `videos/<task>/<clip>` labels clips by folder. A re-run
    skips what is stored for the same content and models; a corrupt file gets a warning and
    a `failed` record. Then `capa kb build --from-observations` learns from the labelled ones.

    Example: capa kb synth-videos videos && capa ingest videos/ && capa kb build --from-observations
    """
    if label and unlabelled:
        raise InputError("--label and --unlabelled exclude each other")
    config = opts.settings(ctx)()
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise InputError(f"no such file or folder: {', '.join(missing)}")
    opts.announce(config)
    from capa.services.ingest import Hooks, Labelling  # OpenCV and PySceneDetect load here, not at start-up
    from capa.services.ingest import ingest as run_ingest

    kb = state(ctx).kb()
    with progress() as bar:
        clips = bar.add_task("clips", total=None)
        frames = bar.add_task("frames", total=0)
        hooks = Hooks(
            clips_found=lambda n: bar.update(clips, total=n),
            clip_done=lambda c: bar.advance(clips),
            frames_found=lambda n: bar.update(frames, total=(bar.tasks[frames].total or 0) + n),
            frame_done=lambda: bar.advance(frames),
            warn=lambda m: bar.console.print(f"[yellow]warning:[/] {m}", markup=True, highlight=False),
        )
        report = run_ingest(kb, paths, config, Labelling(label, unlabelled), strict=strict, hooks=hooks)
    data = report.as_dict()
    if wants_json(ctx, as_json):
        print_json({**data, "vision": config.vision.label, "text": config.text.label})
        _failures(data, keep_going)
        return
    rows = [
        ["files", data["clips"]],
        ["done", data["done"]],
        ["skipped (already stored)", data["skipped"]],
        ["failed", data["failed"]],
        ["keyframes stored", data["frames"]],
        ["seconds", fmt(data["seconds"], 2)],
        ["keyframes / s", fmt(data["frames_per_second"], 2)],
    ]
    out.print(
        table(
            f"ingest with {config.vision.label} and {config.text.label}", ["", "value"], rows, justify_right={"value"}
        )
    )
    _failures(data, keep_going)


def _failures(data: dict, keep_going: bool) -> None:
    """Some files failed: the run is not a success unless --keep-going says it may be."""
    if data["failed"] and not keep_going:
        raise CapaError(
            f"{data['failed']} of {data['clips']} files failed (warned about above, recorded as failed; "
            "a re-run tries them again, --keep-going exits 0)"
        )
