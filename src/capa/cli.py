"""The `capa` command: global options, the command groups, and clean errors.

Every command is a thin layer over one service function (capa.services.*); a CapaError
from anywhere below becomes one `error: ...` line and a non-zero exit.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from capa import __version__
from capa.commands.common import CapaGroup, State, err
from capa.core.config import db_url

if TYPE_CHECKING:
    from typing import Any

# The commands, in the order `capa --help` lists them: name -> (module, attribute, a group?).
# A command's module is imported only when the app is built with it: `capa detect ...` builds
# the app with `detect` alone (`main`), so neither the other commands' imports nor Typer's
# reading of their dozens of annotated options are paid for on every start.
COMMANDS = {
    "kb": ("capa.commands.kb", "app", True),
    "ingest": ("capa.commands.ingest", "ingest", False),
    "abatest": ("capa.commands.abatest", "app", True),
    "tune": ("capa.commands.tune", "app", True),
    "adapt": ("capa.commands.adapt", "adapt", False),
    "detect": ("capa.commands.detect", "detect", False),
    "serve": ("capa.commands.serve", "serve", False),
    "dashboard": ("capa.commands.serve", "dashboard", False),
}


def build(only: str | None = None) -> typer.Typer:
    """The `capa` app with every command, or with the one named `only`."""
    import importlib

    built = typer.Typer(
        cls=CapaGroup,
        help="capa: notice when the world has changed, and adapt. Build a knowledge base of known "
        "tasks from labelled keyword observations, then detect whether new observations are known, "
        "novel but similar, or unfamiliar.",
        epilog="Start here: capa kb synth --split train --out train.jsonl && capa kb build train.jsonl",
        no_args_is_help=True,
        rich_markup_mode="markdown",
        pretty_exceptions_enable=False,
        add_completion=False,
        context_settings={"help_option_names": ["-h", "--help"]},
    )
    built.callback()(main_options)
    for name, (module, attribute, group) in COMMANDS.items():
        if only is not None and name != only:
            continue
        target = getattr(importlib.import_module(module), attribute)
        if group:
            built.add_typer(target, name=name)
        else:
            built.command(name)(target)
    return built


def _version(value: bool) -> None:
    if value:
        print(f"capa {__version__}")
        raise typer.Exit()


def main_options(
    ctx: typer.Context,
    db: Annotated[
        str | None,
        typer.Option(
            "--db",
            envvar="CAPA_DB",
            help="Database URL or SQLite path. Default: sqlite:///capa.db here.",
            show_envvar=True,
        ),
    ] = None,
    stopwords: Annotated[
        Path | None,
        typer.Option(
            "--stopwords",
            envvar="CAPA_STOPWORDS",
            show_envvar=True,
            dir_okay=False,
            help="Stop-word list for a new KB (words a line, # comments). A KB keeps the list it "
            "was built with, so build and detect always agree. Default: capa's list for scene "
            "and activity descriptions, which keeps up, down, on, off, open, can.",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="JSON output for every command.")] = False,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="Log more (-vv: debug).")] = 0,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    if verbose:
        from rich.logging import RichHandler

        logging.basicConfig(
            level=logging.DEBUG if verbose > 1 else logging.INFO,
            format="%(message)s",
            handlers=[RichHandler(console=err, show_path=False)],
        )
        if verbose < 2:
            logging.getLogger("alembic").setLevel(logging.WARNING)  # its INFO is per-DDL chatter
    ctx.obj = State(db=db_url(db), json=as_json, verbose=verbose, stopwords=stopwords)
    ctx.call_on_close(ctx.obj.close)


def main() -> None:
    # A terminal or pipe that cannot show a character (PYTHONIOENCODING=ascii, a C locale)
    # gets it escaped, not a UnicodeEncodeError halfway through a table.
    for stream in (sys.stdout, sys.stderr):
        reconfigure = getattr(stream, "reconfigure", None)
        if reconfigure is not None:
            reconfigure(errors="backslashreplace")
    try:
        build(_invoked(sys.argv[1:]))()
    finally:
        try:
            sys.stdout.flush()
        except OSError:  # a full disk or a closed pipe behind stdout: said already, or nobody listens
            from capa.commands.common import quiet_stdout

            quiet_stdout()


# Global options that take a value: what follows them is not the command's name.
_VALUED = {"--db", "--stopwords"}


def _invoked(args: list[str]) -> str | None:
    """The command the arguments name, when they name one (then only it is built); None for
    `capa`, `capa --help`, a typo (the whole app then says what exists)."""
    skip = False
    for arg in args:
        if skip:
            skip = False
        elif arg in _VALUED:
            skip = True
        elif arg.startswith("-"):
            continue
        else:
            return arg if arg in COMMANDS else None
    return None


def __getattr__(name: str) -> Any:
    """`capa.cli.app`: the whole app, built on first use (tests, documentation tools)."""
    if name == "app":
        globals()["app"] = built = build()
        return built
    raise AttributeError(name)
