"""Reading recorded CAN logs: candump ``-L`` files fast, anything else through python-can.

Yields plain ``(timestamp_s, arbitration_id, data, is_extended)`` tuples, the form
the pipeline takes. Malformed candump lines are counted and skipped (``LogStats``)
with the first few reasons kept, never silently.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can

Frame = tuple[float, int, bytes, bool]
CAN_ERR_FLAG = 0x20000000


class LogFormatError(ValueError):
    """A log line that is not a CAN frame in the file's format."""


@dataclass
class LogStats:
    lines: int = 0
    frames: int = 0
    skipped_special: int = 0  # remote and error frames: valid, but carry no signal data
    filtered: int = 0  # frames on IDs outside the reader's filter (what kernel filters drop live)
    malformed: int = 0
    first_errors: list[str] = field(default_factory=list)

    def note(self, where: str, reason: str) -> None:
        self.malformed += 1
        if len(self.first_errors) < 5:
            self.first_errors.append(f"{where}: {reason}")


_FILTERED = (0.0, -1, b"", False)


def parse_candump_line(line: str, ids: frozenset[int] | None = None) -> Frame | None:
    """One candump -L line -> frame; None for remote/error frames; LogFormatError if malformed.

    With ``ids``, a well-formed frame on another ID comes back as the marker ``_FILTERED``
    without its payload being parsed (the replay's stand-in for kernel receive filters).
    """
    parts = line.split()
    if len(parts) != 3 or parts[0][:1] != "(" or parts[0][-1:] != ")":
        raise LogFormatError("expected '(TIMESTAMP) INTERFACE ID#DATA'")
    ident, sep, payload = parts[2].partition("#")
    if not sep or len(ident) not in (3, 8):
        raise LogFormatError(f"bad frame {parts[2]!r}: expected ID#DATA with a 3- or 8-digit hex ID")
    try:
        arb = int(ident, 16)
    except ValueError:
        raise LogFormatError(f"bad CAN ID {ident!r}") from None
    extended = len(ident) == 8
    if payload[:1] in ("R", "r") or (extended and arb & CAN_ERR_FLAG):
        return None
    if ids is not None and (arb & 0x1FFFFFFF if extended else arb) not in ids:
        return _FILTERED  # well-formed up to here; its timestamp and payload are not needed
    try:
        t = float(parts[0][1:-1])
    except ValueError:
        raise LogFormatError(f"bad timestamp {parts[0]!r}") from None
    if payload[:1] == "#":  # CAN FD: ID##<flags><data>
        payload = payload[2:]
    try:
        data = bytes.fromhex(payload)
    except ValueError:
        raise LogFormatError(f"bad data {payload!r}") from None
    if len(data) > 64:
        raise LogFormatError(f"{len(data)} data bytes")
    if extended:
        arb &= 0x1FFFFFFF
    return t, arb, data, extended


def read_candump(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
                 strict: bool = False) -> Iterator[Frame]:
    """Frames of a candump -L log (``(ts) can0 123#DEADBEEF``); only those on ``ids`` if given.

    A malformed line is counted and skipped, or with ``strict`` raises LogFormatError naming file:line.
    """
    stats = stats if stats is not None else LogStats()
    name = str(path)
    number = frames = filtered = 0
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            for number, line in enumerate(f, 1):  # noqa: B007 (number is read after the loop)
                if line[:1] != "(":  # blank, comment, or malformed: the slow path decides
                    if not line.strip() or line.lstrip().startswith("#"):
                        continue
                try:
                    frame = parse_candump_line(line, ids)
                except LogFormatError as exc:
                    stats.note(f"{name}:{number}", f"{exc}: {line.strip()[:80]!r}")
                    if strict:
                        raise LogFormatError(stats.first_errors[-1]) from None
                    continue
                if frame is None:
                    stats.skipped_special += 1
                    continue
                frames += 1
                if frame is _FILTERED:
                    filtered += 1
                    continue
                yield frame
    finally:  # counted locally on the hot path, published even if the consumer stops early
        stats.lines += number
        stats.frames += frames
        stats.filtered += filtered


def read_log(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
             strict: bool = False) -> Iterator[Frame]:
    """Frames of any log: candump ``.log`` here, others (``.asc``, ``.blf``, ...) via can.LogReader.

    ``ids``: keep only frames on these IDs, as the live service's kernel filters do.
    """
    stats = stats if stats is not None else LogStats()
    if Path(path).suffix.lower() == ".log":
        yield from read_candump(path, stats, ids, strict)
        return
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            stats.lines += 1
            if msg.is_remote_frame or msg.is_error_frame:
                stats.skipped_special += 1
                continue
            stats.frames += 1
            if ids is not None and msg.arbitration_id not in ids:
                stats.filtered += 1
                continue
            yield msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id
