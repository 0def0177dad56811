"""The one exception type the library raises for problems a user can fix.

The CLI turns a `CapaError` into a single `error: ...` line and its exit code; anything
else is a bug and keeps its traceback.
"""


class CapaError(Exception):
    """A problem with the user's input, files or database, worded for the user."""

    exit_code = 1

    def __init__(self, message: str, *, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class InputError(CapaError):
    """Bad input (a malformed line, an empty keyword list, an unknown task): exit 2."""

    exit_code = 2


def shown(text: object, limit: int = 120) -> str:
    """Text from outside (a name, a path) as an error line shows it: cut when long, and escaped
    when it holds what a terminal would act on instead of showing (controls, bidi overrides)."""
    value = str(text)
    cut = value if len(value) <= limit else f"{value[:limit]}..."
    return cut if cut.isprintable() else repr(cut)


class Interruption:
    """Why the main thread was interrupted when it was not Ctrl-C: a watchdog thread found the
    work cannot go on (a Ray head that stopped answering) and interrupted it, since the main
    thread may be waiting inside a library that only a signal reaches. The CLI prints the
    reason as the error line, instead of "interrupted"."""

    reason: str | None = None
