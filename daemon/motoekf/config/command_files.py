"""The files a command names: inputs said plainly when they cannot be read; outputs that never land on
an input or another output, and are written whole or not at all.

``input_problem`` says why a named input file cannot be opened (missing, a directory, a symlink
loop, no permission) in the words of the OS.

``check_outputs`` compares every output path with every input and every other output: by
file identity (device and inode, so hard links and symlinks count) where the file exists,
and by resolved path where it does not yet. ``OutputFile`` writes to a hidden temporary file
in the destination's folder and renames it over the destination only when the run
succeeded, so a failed run leaves the previous file as it was and a partial result is never
taken for a whole one; where the rows so far matter (a replay that stopped at a fault) it
keeps them under ``NAME.partial.SUFFIX``. A destination that is not a regular file (a
terminal, ``/dev/null``, a FIFO) is written in place.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from ..exit_codes import EX_CANTCREAT

STDIO = "-"  # standard input or output, never a clash


class OutputError(Exception):
    """An output that cannot be written where asked: one line, exit EX_CANTCREAT."""

    exit_code = EX_CANTCREAT


class OutputClash(OutputError):
    """An output that would overwrite an input or another output."""


def input_problem(path: str | Path, what: str = "log file") -> str | None:
    """Why the input ``path`` cannot be read as a file ("no such log file", "is a directory", the OS's
    reason for a symlink loop or no permission), or None; standard input ("-") is never a problem."""
    if str(path) == STDIO:
        return None
    if not str(path):
        return f"an empty {what} name"
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return f"{path}: no such {what}" + (" (a dangling symlink)" if os.path.islink(path) else "")
    except (OSError, ValueError) as exc:
        return f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}"
    if stat.S_ISDIR(mode):
        return f"{path}: is a directory, not a {what}"
    return None


def _identity(path: str) -> tuple[str, object] | None:
    """("file", (dev, ino)) of an existing file, ("path", resolved path) of one that does not exist
    yet, or None for standard input/output and devices other than regular files."""
    if path == STDIO:
        return None
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "path", os.path.realpath(path)
    except (OSError, ValueError):  # a loop, a NUL byte, no permission: the open itself will say
        return "path", os.path.abspath(path)
    if not stat.S_ISREG(st.st_mode):
        return None  # /dev/null, a terminal, a FIFO: writing to it destroys nothing
    return "file", (st.st_dev, st.st_ino)


def check_outputs(inputs: Iterable[tuple[str, str]], outputs: Iterable[tuple[str, str]]) -> None:
    """Raise OutputClash if an output is an input or another output.

    ``inputs`` and ``outputs`` are (what, path) pairs, e.g. ("LOG", "ride.log"), ("--out", "est.csv");
    ``what`` names them in the message.
    """
    seen: dict[tuple[str, object], tuple[str, str, bool]] = {}
    for what, path in inputs:
        key = _identity(str(path))
        if key is not None:
            seen.setdefault(key, (what, str(path), True))
    for what, path in outputs:
        key = _identity(str(path))
        if key is None:
            continue
        if key in seen:
            other, other_path, is_input = seen[key]
            role = "the input" if is_input else "also the output"
            same = "" if other_path == str(path) else f" ({other_path})"
            raise OutputClash(f"{what} {path} is {role} {other}{same}: it would be overwritten; "
                              "choose another output file")
        seen[key] = (what, str(path), False)


def _temp_name(path: Path, tag: str) -> Path:
    """A sibling of ``path`` with the same suffix (python-can's writers choose their format by it)."""
    suffixes = path.suffixes[-2:] if path.suffix.lower() == ".gz" else path.suffixes[-1:]
    suffix = "".join(suffixes)
    stem = path.name[: len(path.name) - len(suffix)] if suffix else path.name
    return path.with_name(f"{stem}{tag}{suffix}")


def partial_name(path: str | Path) -> Path:
    """Where the rows of a run that stopped at a fault are kept: NAME.partial.SUFFIX."""
    return _temp_name(Path(path), ".partial")


class OutputFile:
    """One output written whole or not at all (see the module docstring).

    ``path`` is where the caller's writer writes; ``commit()`` puts it in place, ``abandon(keep)``
    removes it, or keeps it as ``partial_name(destination)`` and returns that path.
    """

    def __init__(self, destination: str | Path) -> None:
        if not str(destination):
            raise OutputError("an empty output file name")
        self.destination = Path(destination)
        try:
            mode = os.stat(self.destination).st_mode
        except (OSError, ValueError):
            mode = 0  # does not exist yet (or cannot be looked at): the open of the temp file says why
        if stat.S_ISDIR(mode):
            raise OutputError(f"{destination}: is a directory; give a file name")
        in_place = mode != 0 and not stat.S_ISREG(mode)
        self.in_place = in_place
        hidden = self.destination.with_name("." + self.destination.name)
        self.path = self.destination if in_place else _temp_name(hidden, f".{os.getpid()}.tmp")
        self.done = False

    def commit(self) -> None:
        """The run succeeded: the written file replaces the destination."""
        if not self.done and not self.in_place:
            try:
                os.replace(self.path, self.destination)
            except OSError as exc:
                self.abandon(keep=True)
                raise OutputError(f"{self.destination}: cannot write: {exc.strerror or exc}") from None
        self.done = True

    def abandon(self, keep: bool = False) -> Path | None:
        """The run failed: remove what was written, or keep it as the partial file (returned)."""
        if self.done or self.in_place:
            self.done = True
            return None
        self.done = True
        if keep and self.path.exists():
            kept = partial_name(self.destination)
            os.replace(self.path, kept)
            return kept
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        return None
