"""Every command, every option, hostile values: one `error:` line, a non-zero exit, no traceback.

The commands and their options are read from the Typer app itself, so a new option is walked
without this file knowing it: ints get -1, a float's exponent and a number past int64; floats
-1, NaN, inf and 1e300; paths a folder that does not exist, a folder where a file belongs, or a
file where a folder belongs, a FIFO where a file belongs, a name longer than the system allows.
A value the command took would run it, and fail the test.
"""

from __future__ import annotations

import inspect
import os
import typing
from pathlib import Path

import pytest
import typer
from typer.models import ArgumentInfo, OptionInfo
from typer.testing import CliRunner

from capa.cli import app
from tests.conftest import write_jsonl

INT_VALUES = ["-1", "1e30", str(10**30), "-" + str(10**30)]
FLOAT_VALUES = ["-1", "nan", "inf", "-inf", "1e300"]


def _commands(group: typer.Typer, path: tuple[str, ...] = ()):
    """(command path, function) for every command of `group`, groups with their own callback included."""
    for info in group.registered_commands:
        yield (*path, info.name or info.callback.__name__.replace("_", "-")), info.callback
    for sub in group.registered_groups:
        instance = sub.typer_instance
        name = sub.name or instance.info.name
        if instance.registered_callback is not None and instance.info.invoke_without_command:
            yield (*path, name), instance.registered_callback.callback
        yield from _commands(instance, (*path, name))


def _base(t) -> type:
    """int, float, Path, str or bool behind Optional[...] and list[...]."""
    args = [a for a in typing.get_args(t) if a is not type(None)]
    if typing.get_origin(t) in (list, typing.Union) or (args and type(t).__name__ == "UnionType"):
        return _base(args[0]) if args else t
    return t


def _params(fn):
    """(kind, flag or None for an argument, info) for each parameter the CLI parses."""
    hints = typing.get_type_hints(fn, include_extras=True)
    for name in inspect.signature(fn).parameters:
        hint = hints.get(name)
        if typing.get_origin(hint) is not typing.Annotated:
            continue
        base, *meta = typing.get_args(hint)
        info = next((m for m in meta if isinstance(m, (OptionInfo, ArgumentInfo))), None)
        if info is None:
            continue
        flag = None
        if isinstance(info, OptionInfo):
            decls = [d for d in info.param_decls or () if d.startswith("--")]
            flag = decls[0] if decls else "--" + name.replace("_", "-")
        yield _base(base), flag, info


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    train = write_jsonl(
        root / "train.jsonl",
        [{"task": "drinking", "keywords": ["cup", "coffee"]}, {"task": "walking", "keywords": ["street", "shoes"]}],
    )
    write_jsonl(root / "responses.jsonl", [{"task": "drinking", "response": "Enjoy."}])
    (root / "empty").mkdir()
    (root / "a-file.txt").write_text("not a folder\n")
    os.mkfifo(root / "fifo.jsonl")
    db = f"sqlite:///{root / 'capa.db'}"
    built = CliRunner().invoke(app, ["--db", db, "kb", "build", str(train), "--no-policy"])
    assert built.exit_code == 0, built.output
    return root, db


def _base_args(command: tuple[str, ...], root: Path) -> list[str]:
    """Valid, cheap arguments for each command: a hostile value is then the only thing wrong."""
    return {
        ("ingest",): [str(root / "empty"), "--label", "drinking"],
        ("adapt",): [str(root / "train.jsonl")],
        ("detect",): ["--keywords", "cup"],
        ("kb", "build"): [str(root / "train.jsonl"), "--no-policy"],
        ("kb", "show"): ["drinking"],
        ("kb", "synth"): ["--out", str(root / "synth.jsonl"), "--per-task", "1", "--tasks", "2"],
        ("kb", "calibrate"): [str(root / "train.jsonl")],
        ("kb", "synth-videos"): [str(root / "videos"), "--tasks", "1", "--clips", "1"],
        ("kb", "responses", "import"): [str(root / "responses.jsonl")],
        ("abatest",): ["--learner", "q", "--trials", "1", "--max-epochs", "2", "--success-window", "1"],
        ("abatest", "resume"): ["1"],
        ("abatest", "report"): ["1"],
    }.get(command, [])


def _cases(root: Path):
    for command, fn in _commands(app):
        for kind, flag, info in _params(fn):
            if kind is bool or kind is str:
                continue
            if kind is int:
                values = INT_VALUES
            elif kind is float:
                values = FLOAT_VALUES
            elif kind is Path:
                if info.file_okay is False:  # a folder to write into: a file there is the mistake
                    values = [str(root / "a-file.txt")]
                elif (
                    info.dir_okay is False
                ):  # a file: also a FIFO (read: would hang; written: replaced) and a name too long
                    values = [
                        str(root / "no-such-folder" / "x.jsonl"),
                        str(root / "empty"),
                        str(root / "fifo.jsonl"),
                        str(root / ("n" * 300 + ".jsonl")),
                    ]
                else:
                    values = [str(root / "no-such-folder" / "x"), str(root / ("n" * 300))]
            else:
                continue
            for value in values:
                yield command, flag, value


def test_every_option_of_every_command_refuses_hostile_values(world):
    root, db = world
    runner = CliRunner()
    tried, failures = 0, []
    for command, flag, value in _cases(root):
        args = _base_args(command, root)
        if flag is None:  # an argument: the hostile value takes the first argument's place
            args = [value, *[a for a in args[1:]]] if args and not args[0].startswith("-") else [value, *args]
        else:
            args = [*args, flag, value]
        result = runner.invoke(app, ["--db", db, *command, *args], prog_name="capa")
        tried += 1
        lines = result.stderr.strip().splitlines()
        errors = [line for line in lines if line.startswith("error:")]
        if (
            result.exit_code == 0
            or len(errors) != 1
            or (result.exception is not None and not isinstance(result.exception, SystemExit))
        ):
            failures.append(
                f"capa {' '.join(command)} {flag or '<arg>'} {value}: exit {result.exit_code}, "
                f"{result.exception!r}, stderr {lines[-3:]}"
            )
    print(f"{tried} hostile invocations")
    assert tried > 150
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize(
    "url, fragment",
    [
        ("foo://bar", "not a database capa knows"),
        ("sqlite:////no/such/folder/capa.db", "folder /no/such/folder does not exist"),
        ("garbage", "not a capa database (not a SQLite file)"),
    ],
)
def test_a_hostile_database_url_is_one_line(url, fragment, tmp_path):
    if url == "garbage":
        (tmp_path / "garbage.db").write_bytes(b"\x00not sqlite at all" * 100)
        url = f"sqlite:///{tmp_path / 'garbage.db'}"
    result = CliRunner().invoke(app, ["--db", url, "kb", "info"], prog_name="capa")
    assert result.exit_code != 0
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error:") and fragment in line


def test_a_folder_as_the_database_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["--db", f"sqlite:///{tmp_path}", "kb", "info"], prog_name="capa")
    assert result.exit_code != 0
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error:") and "is a directory" in line
