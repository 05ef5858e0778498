"""The files a config is made of: the YAML file and its bus definitions (DBC, ARXML, KCD, SYM).

Each is read once, as a regular file of at most ``MAX_FILE_BYTES``: opened without
blocking (a FIFO or a device is refused, not waited on or read forever), checked with
fstat on the open descriptor, and read up to the cap plus one byte. The bus definitions
and example configs shipped with motoekf live inside the package (``motoekf/data/``, in
the repository symlinks to the top-level ``dbc/`` and ``config/``) and are found by name.
"""

from __future__ import annotations

import os
import stat
from importlib import resources
from pathlib import Path

MAX_FILE_BYTES = 16 * 1024 * 1024  # a DBC of a whole vehicle is a few MiB; a config a few KiB

# database format (cantools) and text encoding (cantools' defaults) by file suffix
BUS_DEFINITION_FORMATS = {".dbc": ("dbc", "cp1252"), ".arxml": ("arxml", "utf-8"), ".kcd": ("kcd", "utf-8"),
                          ".sym": ("sym", "cp1252")}


class UnreadableFile(Exception):
    """A file that is not read: the reason, for the caller's ConfigError."""


def _packaged(folder: str) -> Path:
    return Path(os.path.realpath(str(resources.files("motoekf").joinpath("data", folder))))


PACKAGED_DBC_DIR = _packaged("dbc")
PACKAGED_CONFIG_DIR = _packaged("config")


def packaged_names(folder: Path, suffixes: tuple[str, ...]) -> list[str]:
    """File names shipped in a packaged folder, sorted."""
    try:
        return sorted(p.name for p in folder.iterdir() if p.suffix in suffixes)
    except OSError:
        return []


def check_path_text(text: str) -> None:
    """Refuse what the OS cannot take as a path (a NUL byte) before it raises ValueError."""
    if "\0" in text:
        raise UnreadableFile("the path contains a NUL byte")


def read_regular_file(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The whole content of a regular file of at most ``max_bytes``; else UnreadableFile (never blocks)."""
    check_path_text(str(path))
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise UnreadableFile(f"cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UnreadableFile(f"cannot read: not a regular file ({_file_kind(st.st_mode)})")
        if st.st_size > max_bytes:
            raise UnreadableFile(f"cannot read: {st.st_size} bytes, more than the limit of {_mib(max_bytes)}")
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, max_bytes + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > max_bytes:  # grew while being read
            raise UnreadableFile(f"cannot read: more than the limit of {_mib(max_bytes)}")
        return b"".join(chunks)
    except OSError as exc:
        raise UnreadableFile(f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _mib(n: int) -> str:
    return f"{n / (1024 * 1024):g} MiB"


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def resolve_bus_definition(value: str, config_dir: Path) -> Path:
    """A bus definition named in a config: relative to the config's folder first, then a packaged one by name.

    Absolute paths are taken as they are. Raises UnreadableFile when neither exists.
    """
    check_path_text(value)
    given = Path(value)
    candidate = given if given.is_absolute() else config_dir / given
    if os.path.lexists(candidate):
        return Path(os.path.realpath(candidate))
    if not given.is_absolute() and given.name == value:  # a bare name: also the packaged ones
        packaged = PACKAGED_DBC_DIR / value
        if packaged.is_file():
            return packaged
        shipped = ", ".join(packaged_names(PACKAGED_DBC_DIR, tuple(BUS_DEFINITION_FORMATS)))
        raise UnreadableFile(f"file not found: {Path(os.path.abspath(candidate))} (nor a packaged one: {shipped})")
    raise UnreadableFile(f"file not found: {Path(os.path.abspath(candidate))}")
