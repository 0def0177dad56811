"""Options shared by the commands that look at frames (`ingest`, `detect IMAGE_OR_VIDEO`, `adapt`, `serve`).

Typer has no option groups, so each such command lists these aliases in its own signature, in
the order of PARAMS and with the same defaults (`tests/test_cli_perception.py` checks that
they agree), and calls `settings(ctx)`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from capa.commands.common import finite
from capa.core.errors import InputError
from capa.core.limits import MANY, SEED_MAX
from capa.perception.budget import DESCRIPTION_TOKENS as DESCRIPTION_TOKENS
from capa.perception.budget import KEYWORD_TOKENS as KEYWORD_TOKENS
from capa.perception.budget import TokenBudget

if TYPE_CHECKING:
    from capa.perception.pipeline import PerceptionConfig

_MODELS = "Models"
_FRAMES = "Keyframes"

VisionBackend = Annotated[
    str | None,
    typer.Option(
        "--vision-backend",
        help="ollama, openai or stub [env CAPA_VISION_BACKEND; default: ollama if a URL is set, else stub]",
        rich_help_panel=_MODELS,
    ),
]
VisionUrl = Annotated[
    str | None,
    typer.Option(
        "--vision-url", help="Server for frame -> description [env CAPA_VISION_URL].", rich_help_panel=_MODELS
    ),
]
VisionModel = Annotated[
    str | None,
    typer.Option(
        "--vision-model",
        help="Vision-language model [env CAPA_VISION_MODEL; ollama: llava:7b].",
        rich_help_panel=_MODELS,
    ),
]
TextBackend = Annotated[
    str | None,
    typer.Option("--text-backend", help="ollama, openai or stub [env CAPA_TEXT_BACKEND].", rich_help_panel=_MODELS),
]
TextUrl = Annotated[
    str | None,
    typer.Option("--text-url", help="Server for description -> keywords [env CAPA_TEXT_URL].", rich_help_panel=_MODELS),
]
TextModel = Annotated[
    str | None,
    typer.Option(
        "--text-model", help="Keyword model [env CAPA_TEXT_MODEL; ollama: deepseek-r1:7b].", rich_help_panel=_MODELS
    ),
]
Concurrency = Annotated[
    int | None,
    typer.Option(
        "--concurrency",
        min=1,
        max=256,
        help="Requests in flight per model (default: the slots a llama.cpp server reports, else 1 for ollama, 4 "
        "otherwise; one server for both stages shares them).",
        rich_help_panel=_MODELS,
    ),
]
PromptFile = Annotated[
    Path | None,
    typer.Option(
        "--prompt-file",
        help='TOML with `vision = "..."` and/or `text = "... {description} ..."`.',
        rich_help_panel=_MODELS,
    ),
]
ConnectTimeout = Annotated[
    float,
    typer.Option(
        "--connect-timeout",
        envvar="CAPA_CONNECT_TIMEOUT",
        parser=finite(0, 3600, above=True),
        help="Seconds to reach a model server [env CAPA_CONNECT_TIMEOUT].",
        rich_help_panel=_MODELS,
    ),
]
ReadTimeout = Annotated[
    float,
    typer.Option(
        "--read-timeout",
        envvar="CAPA_READ_TIMEOUT",
        parser=finite(0, 86_400, above=True),
        help="Seconds to wait for an answer, time in the server's queue included [env CAPA_READ_TIMEOUT].",
        rich_help_panel=_MODELS,
    ),
]
Retries = Annotated[
    int,
    typer.Option(
        "--retries",
        envvar="CAPA_RETRIES",
        min=0,
        max=100,
        help="Retries of a request that failed in transit or with 408, 429, 5xx [env CAPA_RETRIES].",
        rich_help_panel=_MODELS,
    ),
]
VisionTokens = Annotated[
    int,
    typer.Option(
        "--vision-max-tokens",
        envvar="CAPA_VISION_MAX_TOKENS",
        min=16,
        max=1_000_000,
        help="Token budget of a description; one cut off is marked [env CAPA_VISION_MAX_TOKENS].",
        rich_help_panel=_MODELS,
    ),
]
TextTokens = Annotated[
    int,
    typer.Option(
        "--text-max-tokens",
        envvar="CAPA_TEXT_MAX_TOKENS",
        min=16,
        max=1_000_000,
        help="Token budget of a keyword answer (default: what 15 keywords take); a cut-off one is retried "
        "once with twice it [env CAPA_TEXT_MAX_TOKENS].",
        rich_help_panel=_MODELS,
    ),
]
Seed = Annotated[
    int, typer.Option("--seed", min=0, max=SEED_MAX, help="Sampling seed sent to the models.", rich_help_panel=_MODELS)
]
Detector = Annotated[
    str,
    typer.Option(
        "--detector",
        help="Scene detector: adaptive (PySceneDetect AdaptiveDetector) or content.",
        rich_help_panel=_FRAMES,
    ),
]
Threshold = Annotated[
    float | None,
    typer.Option(
        "--threshold",
        parser=finite(0, 255, above=True),
        help="The detector's threshold (default: PySceneDetect's).",
        rich_help_panel=_FRAMES,
    ),
]
MinScene = Annotated[
    float,
    typer.Option(
        "--min-scene-len",
        parser=finite(0, 86_400),
        help="Seconds: shorter scenes merge into a neighbour.",
        rich_help_panel=_FRAMES,
    ),
]
MaxFrames = Annotated[
    int,
    typer.Option(
        "--max-frames",
        min=1,
        max=MANY,
        help="Keyframes per clip at most (the longest scenes).",
        rich_help_panel=_FRAMES,
    ),
]
FrameSkip = Annotated[
    int,
    typer.Option(
        "--frame-skip",
        min=0,
        max=10_000,
        help="Frames skipped between scored ones: 1 is twice as fast, cuts within a frame; 0 exact.",
        rich_help_panel=_FRAMES,
    ),
]


def announce(config: PerceptionConfig) -> None:
    """Say once, on stderr, when a stage falls back to the offline stub or takes the one model
    its server serves."""
    from rich.markup import escape

    from capa.commands.common import err

    for note in [config.stub_note(), *config.notes]:
        if note:
            err.print(f"[dim]note:[/] {escape(note)}", markup=True)


PARAMS = (
    "vision_backend",
    "vision_url",
    "vision_model",
    "text_backend",
    "text_url",
    "text_model",
    "concurrency",
    "prompt_file",
    "seed",
    "detector",
    "threshold",
    "min_scene_len",
    "max_frames",
    "frame_skip",
    "connect_timeout",
    "read_timeout",
    "retries",
    "vision_max_tokens",
    "text_max_tokens",
)


def settings(ctx: typer.Context) -> Callable[[], PerceptionConfig]:
    """The command's perception options (its parameters named in PARAMS), as a PerceptionConfig
    made when the command asks for it: a bad value fails there, and a command that looks at no
    frame never loads OpenCV or the HTTP clients."""
    values = {name: ctx.params[name] for name in PARAMS}
    prompt_file = values["prompt_file"]
    if prompt_file is not None and not prompt_file.is_file():  # said even when no frame needs it
        raise InputError(f"--prompt-file {prompt_file}: no such file")
    return lambda: config(**values)


def config(
    *,
    vision_backend: str | None,
    vision_url: str | None,
    vision_model: str | None,
    text_backend: str | None,
    text_url: str | None,
    text_model: str | None,
    concurrency: int | None,
    prompt_file: Path | None,
    seed: int,
    detector: str,
    threshold: float | None,
    min_scene_len: float,
    max_frames: int,
    frame_skip: int,
    connect_timeout: float,
    read_timeout: float,
    retries: int,
    vision_max_tokens: int,
    text_max_tokens: int,
) -> PerceptionConfig:
    from capa.perception import backends
    from capa.perception.backends.base import Prompts
    from capa.perception.backends.http import HttpOptions
    from capa.perception.frames import KeyframeOptions
    from capa.perception.pipeline import PerceptionConfig

    http = HttpOptions(connect_timeout=connect_timeout, read_timeout=read_timeout, attempts=retries + 1)
    asked: dict = {}  # one server for both stages is asked once
    vision, vision_note = backends.settle_model(
        backends.resolve("vision", vision_backend, vision_url, vision_model), http, asked
    )
    text, text_note = backends.settle_model(backends.resolve("text", text_backend, text_url, text_model), http, asked)
    return PerceptionConfig(
        vision=vision,
        text=text,
        notes=tuple(n for n in (vision_note, text_note) if n),
        prompts=Prompts.load(prompt_file),
        keyframes=KeyframeOptions(
            detector=detector,
            threshold=threshold,
            min_scene_len=min_scene_len,
            max_frames=max_frames,
            frame_skip=frame_skip,
        ),
        concurrency=concurrency,
        seed=seed,
        http=http,
        tokens=TokenBudget(description=vision_max_tokens, keywords=text_max_tokens),
    )
