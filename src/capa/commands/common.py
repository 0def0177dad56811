"""What every command shares: global state, output as tables or JSON, one-line errors."""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from typer.core import TyperGroup

from capa.core.errors import CapaError, InputError, Interruption, shown

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase

try:  # typer from 0.2x carries its own click; its errors derive from this
    from typer import TyperException as ClickError
except ImportError:  # pragma: no cover - older typer on the real click
    from click import ClickException as ClickError  # type: ignore[assignment]

out = Console(highlight=False, soft_wrap=True)
err = Console(stderr=True, highlight=False, soft_wrap=True)


ERROR_CHARS = 600  # an error is one line a person reads: a 100 KB name in it is cut


def print_error(message: str) -> None:
    # Anything a terminal would act on (controls, bidi overrides) is shown escaped; the line is one line.
    line = "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in message)
    if len(line) > ERROR_CHARS:
        line = f"{line[: ERROR_CHARS - 200]} [...] {line[-190:]}"
    err.print(f"[bold red]error:[/] {escape(line)}", markup=True, highlight=False)


class CapaGroup(TyperGroup):
    """The root group: library errors become one clean line and their exit code, no traceback."""

    def invoke(self, ctx: Any) -> Any:  # a click Context (typer's own click, or the real one)
        try:
            return super().invoke(ctx)
        except CapaError as error:
            _failed(ctx)
            print_error(str(error))
            raise typer.Exit(error.exit_code) from None
        except ClickError as error:  # a bad option of a subcommand: one line, and where help is
            _failed(ctx)
            sub = getattr(error, "ctx", None)
            where = f" (see: {sub.command_path} --help)" if sub is not None else ""
            print_error(error.format_message().replace(": Value error, ", ": ") + where)
            raise typer.Exit(getattr(error, "exit_code", 2)) from None
        except KeyboardInterrupt:
            _failed(ctx)
            print_error(Interruption.reason or "interrupted; what was already committed is kept")
            raise typer.Exit(1 if Interruption.reason else 130) from None
        except BrokenPipeError:  # `capa kb tasks | head -1`: the reader has all it wanted
            _failed(ctx)
            quiet_stdout()
            raise typer.Exit(1) from None
        except OSError as error:  # the machine's, not capa's: a full disk, a device, a permission
            _failed(ctx)
            where = f"{shown(error.filename)}: " if error.filename else ""
            print_error(f"{where}{error.strerror or error}")
            raise typer.Exit(1) from None
        except MemoryError:
            _failed(ctx)
            print_error("out of memory (lower the sizes or counts given)")
            raise typer.Exit(1) from None


def quiet_stdout() -> None:
    """Point standard output at /dev/null: what is still buffered for a reader that has gone
    (or a full disk) then leaves without a second error at exit."""
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # no real file behind it (a test's capture)
        pass


def _failed(ctx: Any) -> None:
    root = ctx.find_root().obj
    if isinstance(root, State):
        root.failed = True


@dataclass
class State:
    db: str
    json: bool = False
    verbose: int = 0
    stopwords: Path | None = None
    failed: bool = False  # the command ended in an error
    _kb: KnowledgeBase | None = None
    _made: Path | None = None  # the SQLite file this command created

    def kb(self) -> KnowledgeBase:
        if self._kb is None:
            from capa.kb.base import KnowledgeBase  # SQLAlchemy loads when a command opens the KB
            from capa.kb.db import sqlite_file

            path = sqlite_file(self.db)
            new = path is not None and not path.exists()
            self._kb = KnowledgeBase(self.db, self.stopwords)
            self._made = path if new else None
        return self._kb

    def close(self) -> None:
        if self._kb is None:
            return
        # A command that failed leaves no new, empty database behind (a typo in a path should
        # not litter the folder); anything it stored is kept.
        empty = self.failed and self._made is not None and self._kb.is_empty()
        self._kb.close()
        if empty and self._made is not None:
            for suffix in ("", "-wal", "-shm"):
                Path(f"{self._made}{suffix}").unlink(missing_ok=True)


def state(ctx: typer.Context) -> State:
    return ctx.find_root().obj


JsonFlag = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of tables.")]
RayNice = Annotated[
    int,
    typer.Option(
        "--ray-nice",
        min=0,
        max=19,
        help="The priority Ray workers compute at (nice 0-19; Ray's own default is 15-19, which starves them on a "
        "node shared with other work). Below the worker's own it needs the privilege to raise priority.",
    ),
]


def wants_json(ctx: typer.Context, flag: bool) -> bool:
    return flag or state(ctx).json


def print_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2, ensure_ascii=False, default=str) + "\n")


def table(
    title: str | None,
    columns: list[str],
    rows: Sequence[Sequence[Any]],
    *,
    justify_right: Collection[str] = frozenset(),
) -> Table:
    t = Table(title=title, title_justify="left", header_style="bold")
    for c in columns:  # a number's header stays whole: the text columns wrap instead
        number = c in justify_right
        t.add_column(c, justify="right" if number else "left", min_width=len(c) if number else None)
    for r in rows:
        t.add_row(*("" if v is None else str(v) for v in r))
    return t


def progress(enabled: bool = True) -> Progress:
    """A progress bar on stderr that vanishes when done; silent when stderr is not a terminal."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=not enabled or not err.is_terminal,
    )


def finite(lo: float | None = None, hi: float | None = None, *, above: bool = False) -> Callable[[str], float]:
    """A parser for a float option: a finite number in [lo, hi] (or (lo, hi] with `above`).

    Click's float ranges let NaN through (every comparison with NaN is false) and take inf."""

    def parse(text: str | float) -> float:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{text} is not a finite number")
        if lo is not None and (value <= lo if above else value < lo):
            raise ValueError(f"{text} must be {'above' if above else 'at least'} {lo:g}")
        if hi is not None and value > hi:
            raise ValueError(f"{text} must be at most {hi:g}")
        return value

    parse.__name__ = "number"
    return parse


def reporter(
    bar: Progress, job: Any, label: str, every: float = 60.0, unit: str = "epochs"
) -> Callable[[int, int], None]:
    """`progress(done, total)` for long work: the bar on a terminal; elsewhere (a log, CI, a pipe)
    a line on stderr at each tenth of the work and at least every `every` seconds."""
    last = {"time": time.monotonic(), "tenth": 0}

    def report(done: int, total: int) -> None:
        bar.update(job, completed=done, total=total)
        if not bar.disable:
            return
        tenth = 10 * done // total if total else 0
        now = time.monotonic()
        if tenth > last["tenth"] or now - last["time"] >= every:
            last.update(time=now, tenth=tenth)
            err.print(f"{label}: {done:,} of at most {total:,} {unit}", highlight=False)

    return report


def fmt(x: Any, digits: int = 4) -> str:
    """A number with `digits` decimals; `-` for none."""
    if x is None:
        return "-"
    return f"{x:.{digits}f}"


def key_values(values: list[str] | None, option: str) -> dict[str, str]:
    """`--set lr=0.01 --set hidden=128` (or `--range ...`) as {key: value}; one error for a bad pair."""
    found: dict[str, str] = {}
    for pair in values or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{option} {pair!r}: expected key=value, e.g. {option} lr=0.01")
        found[key.strip()] = value.strip()
    return found
