"""Writing files the user named: whole or not at all, and one clear error when it cannot be.

Every `--out` goes through `replace_atomically`: the content is written to a temporary file
beside the target and renamed over it only once complete, so a typo, a crash or a full disk
never leaves an existing file empty or half-written.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from capa.core.errors import CapaError, InputError, shown


def user_cache_dir() -> Path:
    """Where capa keeps what it can always rebuild: `$CAPA_CACHE_DIR`, else
    `$XDG_CACHE_HOME/capa`, else `~/.cache/capa` (not made here)."""
    base = os.environ.get("CAPA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "capa"
    )
    return Path(base)


def read_small_text(path: Path, what: str, limit: int = 16 * 2**20) -> str:
    """A small text file the user named (a stop-word list, a prompt file, response sets), read
    whole: a regular file of at most `limit` bytes, UTF-8 (a BOM is dropped). A device or FIFO
    (`/dev/zero`, a pipe nobody writes) would be read without end, so it is refused."""
    try:
        if not path.is_file():
            raise InputError(
                f"{what} {shown(path)}: "
                + ("not a regular file (a device, FIFO or folder)" if path.exists() else "no such file")
            )
        size = path.stat().st_size
        if size > limit:
            raise InputError(f"{what} {shown(path)}: {size} bytes; at most {limit} are read")
        return path.read_bytes().decode("utf-8-sig")
    except OSError as err:
        raise InputError(f"{what} {shown(path)}: cannot read it ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} {shown(path)}: not UTF-8 text") from None


def check_target(path: Path) -> Path:
    """`path` as a file to write: a regular file (a link to one is followed) or a new name in a
    folder that exists. A folder, a FIFO or a device is refused: replacing it would destroy
    what is not capa's (as root, `--out /dev/null` would replace /dev/null)."""
    try:
        if path.is_symlink() and path.resolve().is_file():
            path = path.resolve()
        if path.exists() or path.is_symlink():
            if path.is_dir():
                raise InputError(f"{shown(path)} is a folder; give a file name")
            if not path.is_file():
                raise InputError(
                    f"{shown(path)} is not a regular file (a device, FIFO, socket or dangling link); give a file name"
                )
        elif not path.parent.is_dir():
            raise InputError(f"cannot write {shown(path)}: folder {shown(path.parent)} does not exist")
    except OSError as err:
        raise InputError(f"cannot write {shown(path)}: {err.strerror}") from None
    return path


def output_dir(path: Path) -> Path:
    """`path` as a folder to write into, made if missing (with its parents)."""
    if path.exists() and not path.is_dir():
        raise InputError(f"{path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CapaError(f"cannot make folder {path}: {err.strerror}") from None
    return path


@contextmanager
def replace_atomically(path: Path, mode: str = "w") -> Iterator[IO]:
    """A handle on a temporary file that becomes `path` when the block ends without error."""
    path = check_target(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise CapaError(f"cannot write in {shown(path.parent)}: {err.strerror}") from None
    try:
        handle: IO = os.fdopen(fd, mode, encoding="utf-8", newline="") if "b" not in mode else os.fdopen(fd, mode)
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as err:  # a full disk, a quota: the old file stays as it was
        Path(tmp).unlink(missing_ok=True)
        raise CapaError(f"cannot write {shown(path)}: {err.strerror or err}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path for a library that writes by file name (matplotlib, OpenCV); it becomes
    `path` when the block ends without error. Keeps the suffix, which such writers read."""
    check_target(path)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise CapaError(f"cannot write {shown(path)}: {err.strerror or err}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
