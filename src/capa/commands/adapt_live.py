"""`capa adapt --watch DIR` and `capa adapt URL_OR_DEVICE`: live input until Ctrl-C, which
ends the run after the observation in hand has committed."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from capa.commands import perception as opts
from capa.commands.common import err, fmt, print_json
from capa.core.errors import InputError
from capa.core.signals import handled

if TYPE_CHECKING:
    from types import FrameType

    from capa.adapt.adapter import AdaptConfig
    from capa.kb.base import KnowledgeBase
    from capa.perception.pipeline import PerceptionConfig


@contextmanager
def stop_on_interrupt() -> Iterator[Callable[[], bool]]:
    """`stop()` turns true at the first Ctrl-C (or SIGTERM); a second Ctrl-C aborts at once."""
    asked = {"stop": False}

    def handler(signum: int, frame: FrameType | None) -> None:
        if asked["stop"]:
            raise KeyboardInterrupt
        asked["stop"] = True
        err.print("stopping after the current observation (Ctrl-C again to abort)", highlight=False)

    with handled((signal.SIGINT, signal.SIGTERM), handler):
        yield lambda: asked["stop"]


def _printer(as_json: bool) -> Callable[[dict], None]:
    def show(row: dict) -> None:
        if as_json:
            print_json(
                {
                    k: row[k]
                    for k in (
                        "seq",
                        "source",
                        "frame",
                        "decision",
                        "similarity",
                        "nearest_task",
                        "chosen_set",
                        "response",
                        "new_task",
                    )
                }
            )
        else:
            err.print(
                f"{row['seq']:>6}  {Path(row['source']).name}:{row['frame']}  {row['decision']:<10} "
                f"s {fmt(row['similarity'], 3)}  {row['nearest_task'] or '-'} -> {row['chosen_set']}: "
                f"{row['response']}",
                highlight=False,
                markup=False,
            )

    return show


def run_live(
    ctx: typer.Context,
    kb: KnowledgeBase,
    config: AdaptConfig,
    perception: Callable[[], PerceptionConfig],
    sources: list[str],
    watch: Path | None,
    *,
    live: bool,
    poll: float,
    settle: float,
    every: float,
    as_json: bool,
    from_observations: bool,
) -> int:
    from capa.adapt import live as adapt_live

    if from_observations:
        raise InputError("--from-observations replays stored observations; it does not go with live input")
    if watch is not None and sources:
        raise InputError("give --watch DIR or a SOURCE, not both")
    if watch is None and len(sources) != 1:
        raise InputError("a live stream is one SOURCE (a URL, a device, or with --live one file)")
    if watch is not None and not watch.is_dir():
        raise InputError(f"--watch {watch}: no such folder")
    if live and not Path(sources[0]).is_file():
        raise InputError(f"--live {sources[0]}: no such file")
    pconfig = perception()
    opts.announce(pconfig)
    show = _printer(as_json)
    with stop_on_interrupt() as stop:
        if watch is not None:
            err.print(f"watching {watch} (Ctrl-C to stop)", highlight=False)
            return adapt_live.watch(
                kb,
                watch,
                config,
                pconfig,
                stop=stop,
                poll=poll,
                settle=settle,
                report=show,
                warn=lambda m: err.print(f"warning: {m}", highlight=False, markup=False),
            )
        from capa.perception.live import DEFAULT_THRESHOLD, LiveOptions

        options = LiveOptions(
            min_scene_len=pconfig.keyframes.min_scene_len,
            every=every,
            threshold=pconfig.keyframes.threshold or DEFAULT_THRESHOLD,
        )
        return adapt_live.stream(kb, sources[0], config, pconfig, stop=stop, options=options, report=show)
