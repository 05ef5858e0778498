"""Reading recorded CAN logs: candump text here, fast; the other formats through python-can.

Yields plain ``(timestamp_s, arbitration_id, data, is_extended)`` tuples, the form the
pipeline takes, in constant memory whatever the log's length.

- candump ``-L`` (``(1700000000.000100) can0 100#11223344``, with or without python-can's
  trailing ``R``/``T`` direction field) and plain candump output with timestamps
  (``candump -ta``/``-tz``/``-tA``: `` (1700000000.000100)  can0  100   [4]  11 22 33 44``),
  from a file or from standard input (``-``); read in bounded chunks, so an overlong line
  (garbage, a file with no newline) is counted and skipped without being held.
- ``.asc`` (absolute times from the header's date), ``.blf``, ``.trc``, ``.csv``, ``.db`` and
  ``.mf4`` (the optional extra ``motoekf[mf4]``: asammdf) through python-can's readers.
- Multi-interface logs: ``channel`` selects one interface; without it a log with several is
  refused (``LogError``, exit 64) naming them.

A malformed line is counted and skipped (``LogStats``) with its file:line, never silently;
with ``strict`` it raises ``LogFormatError``. A log that cannot be read at all raises
``LogError`` naming the file, the position where the reader knows it, and a sysexits code.
"""

from __future__ import annotations

import contextlib
import copy
import gc
import gzip
import importlib.util
import logging
import math
import sys
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import IO, Any

import can

from ..exit_codes import EX_DATAERR, EX_NOINPUT, EX_UNAVAILABLE, EX_USAGE

Frame = tuple[float, int, bytes, bool]
CAN_ERR_FLAG = 0x20000000
STDIN = "-"


# Longest line a CAN frame can take in candump text: plain output of a 64-byte CAN FD frame with
# -x, -a and a -tA date is about 330 characters; anything longer is not a frame.
MAX_LINE = 512
CHUNK_BYTES = 1 << 18  # read size (256 KiB): bounds the memory for any line length
# A run this long without a line break is no text log (/dev/zero, a binary file read as text): the
# reader stops there (LogError) instead of skipping it for ever. A candump line is < MAX_LINE; random
# bytes break a line every 256 bytes on average.
MAX_RUN_WITHOUT_NEWLINE = 1 << 20


def no_newline_error(name: str, line: int) -> LogError:
    """The LogError of a text log with MAX_RUN_WITHOUT_NEWLINE bytes and no line break from ``line`` on."""
    return LogError(f"{name}:{line}: over {MAX_RUN_WITHOUT_NEWLINE >> 20} MiB without a line break: "
                    "not a candump text log (a binary file, or a device such as /dev/zero)")

CANDUMP_SUFFIXES = {".log", ".txt", ".candump", ""}
PYTHON_CAN_SUFFIXES = {".asc", ".blf", ".trc", ".csv", ".db", ".mf4"}
_TEXT_SUFFIXES = {".asc", ".trc"}  # python-can text readers that can resume after a bad line
NO_TIMESTAMPS = "candump output without timestamps: record with candump -L (or candump -ta)"
# The first bytes of a candump text log are read ahead to tell candump -td (delta times) from -tz/-ta.
SNIFF_BYTES = 1 << 16
DELTA_NOTE = "candump -td delta times: integrated from 0 s at the log's first line"
GVRET_HEADER = "Time Stamp,ID,Extended,"  # SavvyCAN's native (GVRET) CSV


class LogFormatError(ValueError):
    """A log line that is not a CAN frame in the file's format."""


class LogError(Exception):
    """A log that cannot be read (missing, unsupported, corrupt, ambiguous): one line, a sysexits code."""

    def __init__(self, message: str, exit_code: int = EX_DATAERR) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class LogStats:
    lines: int = 0
    frames: int = 0  # data frames on the selected channel (before the ID filter)
    skipped_special: int = 0  # remote and error frames: valid, but carry no signal data
    filtered: int = 0  # frames on IDs outside the reader's filter (what kernel filters drop live)
    malformed: int = 0
    first_errors: list[str] = field(default_factory=list)
    ids: dict[int, int] = field(default_factory=dict)  # data frames per arbitration ID, filtered ones too
    channels: dict[str, int] = field(default_factory=dict)  # data frames per interface, all interfaces
    other_channel: int = 0  # frames on interfaces other than the selected one
    channel: str | None = None  # the interface kept (selected, or the only one), once known
    dropped: dict[str, int] = field(default_factory=dict)  # frames lost per interface (candump DROPCOUNT lines)
    notes: list[str] = field(default_factory=list)  # how the log was read, where it matters (DELTA_NOTE)
    bytes_read: int = field(default=0, compare=False)  # how far a candump text log (decompressed) is read: progress

    @property
    def dropped_frames(self) -> int:
        """Frames the recorder reported lost (candump's DROPCOUNT lines) on the kept interface."""
        return sum(n for ch, n in self.dropped.items() if self.channel in (None, ch))

    def note(self, where: str, reason: str) -> None:
        self.malformed += 1
        if len(self.first_errors) < 5:
            self.first_errors.append(f"{where}: {reason}")

    def top_ids(self, n: int = 8) -> list[tuple[int, int]]:
        """The n most frequent arbitration IDs seen, (id, frames), most frequent first."""
        return sorted(self.ids.items(), key=lambda kv: (-kv[1], kv[0]))[:n]


_FILTERED = (0.0, -1, b"", False)


def _dump_length(length: str) -> int:
    """Data bytes of a plain candump length field: ``[8]`` (``[12]`` CAN FD), or with -8 the raw DLC
    in hex, ``{8}`` or ``{F}`` (a DLC of 9..15 carries 8 bytes); -1 if it is none."""
    if length[:1] == "[" and length[-1:] == "]":
        return int(length[1:-1])
    if length[:1] == "{" and length[-1:] == "}" and len(length) == 3:
        return min(int(length[1], 16), 8)
    return -1


def _parse_dump_fields(parts: list[str], ids: frozenset[int] | None, clock: _DeltaClock | None = None
                       ) -> tuple[str, Frame | None]:
    """(channel, frame) of one plain candump line, split: ``[(TS)] IF [RX - -] ID [LEN] XX XX ...``;
    ``clock`` integrates candump -td delta times."""
    if parts[0][:1] != "(":
        raise LogFormatError(NO_TIMESTAMPS)
    try:
        if parts[0][-1:] == ")":  # -ta, -tz: seconds (-td: since the line before)
            t = float(parts[0][1:-1]) if clock is None else clock.advance(parts[0][1:-1])
            i = 1
        else:  # -tA: (2024-01-31 12:00:00.000100)
            t = datetime.strptime(f"{parts[0][1:]} {parts[1][:-1]}", "%Y-%m-%d %H:%M:%S.%f").timestamp()
            i = 2
    except (ValueError, IndexError):
        raise LogFormatError(f"bad timestamp {' '.join(parts[:2])!r}") from None
    if len(parts) < i + 3:
        raise LogFormatError("expected '(TIMESTAMP) INTERFACE ID [LEN] DATA' or '(TIMESTAMP) INTERFACE ID#DATA'")
    channel = parts[i]
    i += 4 if parts[i + 1] in ("RX", "TX") else 1  # -x adds direction and two flag columns
    if len(parts) < i + 2:
        raise LogFormatError("expected '(TIMESTAMP) INTERFACE ID [LEN] DATA'")
    ident, length = parts[i], parts[i + 1]
    if len(ident) not in (3, 8):
        raise LogFormatError(f"bad CAN ID {ident!r}: expected 3 or 8 hex digits")
    try:
        arb = int(ident, 16)
        n = _dump_length(length)
    except ValueError:
        raise LogFormatError(f"bad CAN ID or length {ident!r} {length!r}") from None
    if n < 0 or n > 64:
        raise LogFormatError(f"bad length {length!r}")
    extended = len(ident) == 8
    rest = parts[i + 2:]
    if rest[:2] == ["remote", "request"] or (extended and arb & CAN_ERR_FLAG):
        return channel, None
    if ids is not None and (arb & 0x1FFFFFFF if extended else arb) not in ids:
        return channel, (0.0, arb & 0x1FFFFFFF if extended else arb, b"", False)  # filtered marker, id kept
    fields = rest[:n]
    if len(fields) != n or any(len(b) != 2 for b in fields):
        raise LogFormatError(f"expected {n} data bytes")
    try:
        data = bytes.fromhex("".join(fields))
    except ValueError:
        raise LogFormatError(f"bad data {' '.join(fields)!r}") from None
    return channel, (t, arb & 0x1FFFFFFF if extended else arb, data, extended)


def _parse_fields(parts: list[str], ids: frozenset[int] | None, clock: _DeltaClock | None = None
                  ) -> tuple[str, Frame | None]:
    """(channel, frame) of one candump line, split; frame None for remote/error frames.

    With ``ids``, a frame on another ID comes back as ``(0.0, id, b"", False)`` with its payload
    not parsed (marked by ``data`` being empty and ``t`` 0.0: see read_candump).
    """
    n = len(parts)
    if not (n == 3 or (n == 4 and parts[3] in ("R", "T"))) or "#" not in parts[2]:
        if any(p[:1] in ("[", "{") and p[-1:] in ("]", "}") for p in parts[1:7]):  # plain candump output
            if parts[0][:1] == "(":
                return _parse_dump_fields(parts, ids, clock)
            raise LogFormatError(NO_TIMESTAMPS)
        if n == 3 and parts[0][:1] == "(":
            raise LogFormatError(f"bad frame {parts[2]!r}: expected ID#DATA with a 3- or 8-digit hex ID")
        raise LogFormatError("expected '(TIMESTAMP) INTERFACE ID#DATA'")
    if parts[0][:1] != "(" or parts[0][-1:] != ")":
        raise LogFormatError("expected '(TIMESTAMP) INTERFACE ID#DATA'")
    ident, _, payload = parts[2].partition("#")
    if len(ident) not in (3, 8):
        raise LogFormatError(f"bad frame {parts[2]!r}: expected ID#DATA with a 3- or 8-digit hex ID")
    try:
        arb = int(ident, 16)
    except ValueError:
        raise LogFormatError(f"bad CAN ID {ident!r}") from None
    extended = len(ident) == 8
    if payload[:1] in ("R", "r") or (extended and arb & CAN_ERR_FLAG):
        return parts[1], None
    if extended:
        arb &= 0x1FFFFFFF
    if ids is not None and arb not in ids:
        return parts[1], (0.0, arb, b"", False)  # well-formed up to here; timestamp and payload not needed
    try:
        t = float(parts[0][1:-1])
    except ValueError:
        raise LogFormatError(f"bad timestamp {parts[0]!r}") from None
    if payload[:1] == "#":  # CAN FD: ID##<flags><data>
        payload = payload[2:]
    try:
        data = bytes.fromhex(payload)
    except ValueError:
        data = _raw_dlc_payload(payload)
    if len(data) > 64:
        raise LogFormatError(f"{len(data)} data bytes")
    return parts[1], (t, arb, data, extended)


def _raw_dlc_payload(payload: str) -> bytes:
    """The data of ``1122334455667788_F``: 8 bytes with a raw DLC of 9..15 (candump -L of a len8_dlc frame)."""
    data, sep, dlc = payload.partition("_")
    try:
        if sep and len(data) == 16 and len(dlc) == 1 and int(dlc, 16) > 8:
            return bytes.fromhex(data)
    except ValueError:
        pass
    raise LogFormatError(f"bad data {payload!r}")


class _DeltaClock:
    """candump -td times (each the time since the line before) integrated exactly, in ns, from 0 s."""

    def __init__(self) -> None:
        self.ns = 0

    def advance(self, text: str) -> float:
        """The time of a line whose -td timestamp (without its parentheses) is ``text``."""
        whole, _, frac = text.partition(".")
        if not whole.isdigit() or not frac.isdigit() or len(frac) > 9:
            raise ValueError(text)
        self.ns += int(whole) * 1_000_000_000 + int(frac) * 10 ** (9 - len(frac))
        return self.ns / 1e9


def _is_delta_log(head: bytes) -> bool:
    """True if the plain candump lines in ``head`` carry candump -td times: on an interface they go
    back at least twice (-ta/-tz times of one socket only go forward; -td deltas go up and down)."""
    if b"]" not in head and b"}" not in head:
        return False  # no length field: no plain candump line (candump -L logs)
    last: dict[bytes, float] = {}
    back = 0
    for line in head.splitlines():
        parts = line.split()
        if len(parts) < 4 or parts[0][:1] != b"(" or parts[0][-1:] != b")" or b"#" in parts[2]:
            continue  # not a plain candump line with -ta/-tz/-td seconds
        try:
            t = float(parts[0][1:-1])
        except ValueError:
            continue
        if t >= 1e6:
            continue  # epoch times (-ta): no -td delta is 11 days
        if t < last.get(parts[1], t):
            back += 1
            if back >= 2:
                return True
        last[parts[1]] = t
    return False


def _dropcount(parts: list[str]) -> tuple[str, int] | None:
    """(interface, frames) of candump's ``DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 3)``."""
    if len(parts) != 11 or parts[1] != "dropped" or parts[4] not in ("frame", "frames") or \
            not parts[2].isdigit() or parts[6][:1] != "'" or parts[6][-1:] != "'":
        return None
    return parts[6][1:-1], int(parts[2])


class _LineExtras:
    """The lines candump writes besides frames: DROPCOUNT (counted as lost frames) and, with -e, an
    error frame's tab-indented description lines."""

    def __init__(self, stats: LogStats) -> None:
        self.stats = stats
        self.special_at = -1  # line number of the last error/remote frame or description line

    def absorb(self, line: str, parts: list[str], number: int) -> bool:
        """True if the (unparsable) line ``number`` is one of these, counted."""
        if parts[0] == "DROPCOUNT:":
            dropped = _dropcount(parts)
            if dropped is not None:
                dropped_on = self.stats.dropped
                dropped_on[dropped[0]] = dropped_on.get(dropped[0], 0) + dropped[1]
                return True
        elif line[:1] == "\t" and self.special_at == number - 1:
            self.special_at = number
            return True
        return False


def parse_candump_line(line: str, ids: frozenset[int] | None = None) -> Frame | None:
    """One candump line (``-L``, with or without ``R``/``T``, or plain with a timestamp) -> frame.

    None for remote/error frames; LogFormatError if malformed. With ``ids``, a well-formed frame
    on another ID comes back as the marker ``_FILTERED`` without its payload being parsed.
    """
    _, frame = _parse_fields(line.split(), ids)
    if frame is not None and ids is not None and frame[1] not in ids:
        return _FILTERED
    return frame


def _open_binary(path: str | Path) -> IO[bytes]:
    if str(path) == STDIN:
        return sys.stdin.buffer
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise LogError(f"{path}: no such log file", EX_NOINPUT) from None
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror or exc}", EX_NOINPUT) from None


class _Source:
    """A binary stream with the bytes read ahead served first; gzip's errors as one-line LogErrors."""

    def __init__(self, stream: Any, ahead: bytes, name: str, closers: list[Any]) -> None:
        self.stream, self.ahead, self.pos, self.name, self.closers = stream, ahead, 0, name, closers

    def read(self, n: int = -1) -> bytes:
        if self.pos < len(self.ahead):
            out = self.ahead[self.pos:] if n < 0 else self.ahead[self.pos:self.pos + n]
            self.pos += len(out)
            return out + self._read(-1 if n < 0 else n - len(out)) if n < 0 or n > len(out) else out
        return self._read(n)

    def _read(self, n: int) -> bytes:
        try:
            return self.stream.read(n)
        except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
            raise LogError(f"{self.name}: corrupt gzip file: {_reason(exc)}") from None

    def close(self) -> None:
        for f in self.closers:
            if f is not sys.stdin.buffer:
                f.close()


def _open_source(path: str | Path, name: str, ahead: int = 0) -> _Source:
    """The log's bytes, gunzipped if they start with gzip's magic (any name, standard input too);
    the first ``ahead`` bytes read already (``.ahead``). A read error is a LogError at line 1."""
    raw = _open_binary(path)
    try:
        magic = raw.read(2)
        source = _Source(raw, magic, name, [raw])
        if magic == b"\x1f\x8b":
            unzipped = gzip.GzipFile(fileobj=source, mode="rb")  # type: ignore[arg-type]
            source = _Source(unzipped, b"", name, [unzipped, raw])
        if ahead:
            source.ahead, source.pos = source.read(ahead), 0
        return source
    except OSError as exc:
        if raw is not sys.stdin.buffer:
            raw.close()
        raise LogError(f"{name}:1: read error: {exc.strerror or exc}", 74) from None


def _open_candump(path: str | Path, name: str, stats: LogStats) -> tuple[_Source, _DeltaClock | None]:
    """A candump text log's bytes, and a _DeltaClock if it holds candump -td times (noted in ``stats``)."""
    source = _open_source(path, name, SNIFF_BYTES)
    head = source.ahead if len(source.ahead) < SNIFF_BYTES else source.ahead[:source.ahead.rfind(b"\n") + 1]
    if not _is_delta_log(head):
        return source, None
    stats.notes.append(DELTA_NOTE)
    return source, _DeltaClock()


class _ChannelGate:
    """Keeps one interface of a log: the selected one, or the only one; several without a choice is an error.

    After a second interface shows up with none selected, the reader reads on without yielding,
    only to name every interface in the error.
    """

    def __init__(self, name: str, channel: str | None, stats: LogStats) -> None:
        self.name, self.selected, self.stats = name, channel, stats
        self.current: str | None = channel
        self.conflict = False

    def admit(self, ch: str) -> bool:
        """Count a line on interface ``ch``; True if it is on the kept interface."""
        channels = self.stats.channels
        channels[ch] = channels.get(ch, 0) + 1
        if self.current is None:
            self.current = self.stats.channel = ch
        if ch == self.current:
            return True
        self.stats.other_channel += 1
        if self.selected is None:
            self.conflict = True
        return False

    def check_end(self) -> None:
        names = ", ".join(sorted(self.stats.channels))
        if self.conflict:
            raise LogError(f"{self.name}: frames from several interfaces ({names}): choose one with --channel",
                           EX_USAGE)
        if self.selected is not None and self.selected not in self.stats.channels and self.stats.channels:
            raise LogError(f"{self.name}: no frame on interface {self.selected!r}; the log has {names}", EX_USAGE)


def _bounded_lines(raw: IO[bytes], encoding: str = "ascii", stats: LogStats | None = None) -> Iterator[str | int]:
    """Lines of a binary stream (without their newline), read CHUNK_BYTES at a time; a line longer
    than MAX_LINE comes as its length (an int) instead, never held whole in memory; -1 (and the end)
    after MAX_RUN_WITHOUT_NEWLINE bytes without a line break. ``stats.bytes_read`` counts the bytes read."""
    pending, skipping = "", 0  # the unfinished last line of the previous chunk; or the length of an overlong one
    while True:
        chunk = raw.read(CHUNK_BYTES)
        if stats is not None:
            stats.bytes_read += len(chunk)
        if not chunk:
            break
        lines = chunk.decode(encoding, errors="replace").split("\n")
        if skipping:
            if len(lines) == 1:
                skipping += len(lines[0])
                if skipping > MAX_RUN_WITHOUT_NEWLINE:
                    yield -1  # read_candump raises no_newline_error
                    return
                continue
            yield skipping + len(lines[0])
            skipping = 0
            del lines[0]
        else:
            lines[0] = pending + lines[0]
        pending = lines.pop()
        if len(pending) > MAX_LINE:
            skipping, pending = len(pending), ""
        for line in lines:
            yield line if len(line) <= MAX_LINE else len(line)
    if skipping:
        yield skipping
    elif pending:
        yield pending


def _overlong_line(stats: LogStats, name: str, number: int, length: int, strict: bool) -> None:
    """A line of ``length`` characters, too long for a frame, counted (with ``strict``: LogFormatError); a
    negative length: the file has no newline at all (LogError)."""
    if length < 0:
        raise no_newline_error(name, number)
    stats.note(f"{name}:{number}", f"line of {length} characters: not a CAN frame")
    if strict:
        raise LogFormatError(stats.first_errors[-1])


def _unparsed_line(stats: LogStats, extras: _LineExtras, exc: LogFormatError, line: str, parts: list[str],
                   name: str, number: int, first: bool, strict: bool) -> None:
    """A line that is no frame: another tool's extra line (taken by ``extras``), or counted as malformed (with
    ``strict``: LogFormatError); LogError for a log without timestamps (``first``: no frame before it)."""
    if extras.absorb(line, parts, number):
        return
    if first and str(exc) == NO_TIMESTAMPS:
        raise LogError(f"{name}:{number}: {NO_TIMESTAMPS}") from None
    stats.note(f"{name}:{number}", f"{exc}: {line.strip()[:80]!r}")
    if strict:
        raise LogFormatError(stats.first_errors[-1]) from None


def read_candump(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
                 strict: bool = False, channel: str | None = None) -> Iterator[Frame]:
    """Frames of a candump text log (``-`` for standard input); only those on ``ids`` if given.

    Read in chunks of CHUNK_BYTES: memory stays bounded whatever the line lengths. A malformed
    or overlong line is counted and skipped, or with ``strict`` raises LogFormatError naming
    file:line. ``channel``: the interface to keep (default: the only one in the log).
    """
    stats = stats if stats is not None else LogStats()
    name = "<stdin>" if str(path) == STDIN else str(path)
    gate = _ChannelGate(name, channel, stats)
    stats.channel = channel
    seen = stats.ids
    number = frames = filtered = kept = 0
    current = channel  # the kept interface; lines on it bypass the gate (counted in ``kept``)
    f, clock = _open_candump(path, name, stats)
    parse = _parse_fields if clock is None else partial(_parse_fields, clock=clock)
    extras = _LineExtras(stats)
    try:
        for line in _bounded_lines(f, stats=stats):
            number += 1
            if line.__class__ is int:
                _overlong_line(stats, name, number, line, strict)
                continue
            parts = line.split()
            if not parts or parts[0][:1] == "#":
                continue  # blank or comment
            try:
                ch, frame = parse(parts, ids)
            except LogFormatError as exc:
                _unparsed_line(stats, extras, exc, line, parts, name, number, frames == 0, strict)
                continue
            if ch != current:
                if current is None:
                    current = gate.current = stats.channel = ch
                else:
                    if frame is None:
                        extras.special_at = number
                    gate.admit(ch)
                    continue
            kept += 1
            if frame is None:
                stats.skipped_special += 1
                extras.special_at = number
                continue
            frames += 1
            arb = frame[1]
            seen[arb] = seen.get(arb, 0) + 1
            if ids is not None and arb not in ids:
                filtered += 1
                continue
            if not gate.conflict:
                yield frame
        if current is not None and kept:
            stats.channels[current] = stats.channels.get(current, 0) + kept
        gate.check_end()
    except OSError as exc:
        raise LogError(f"{name}:{number + 1}: read error: {exc.strerror or exc}", 74) from None
    finally:  # counted locally on the hot path, published even if the consumer stops early
        stats.lines += number
        stats.frames += frames
        stats.filtered += filtered
        f.close()


class _BoundedLines:
    """A text file for python-can's text readers: lines read in bounded chunks and numbered; an
    overlong line is handed over as a blank one and counted as malformed."""

    def __init__(self, raw: IO[bytes], name: str, stats: LogStats, strict: bool) -> None:
        self.raw, self.name, self.stats, self.strict = raw, name, stats, strict
        self.number = 0  # line number of the line last handed out
        self.closed = False
        self._lines = self._iter()

    def _iter(self) -> Iterator[str]:
        for line in _bounded_lines(self.raw, "utf-8"):
            self.number += 1
            if line.__class__ is int:
                self.stats.note(f"{self.name}:{self.number}", f"line of {line} characters: not a CAN frame")
                if self.strict:
                    raise LogFormatError(self.stats.first_errors[-1])
                yield "\n"
            else:
                yield f"{line}\n"

    def __iter__(self) -> Iterator[str]:
        return self._lines

    def __next__(self) -> str:
        return next(self._lines)

    def readline(self) -> str:
        return next(self._lines, "")

    def __bool__(self) -> bool:
        return True

    def close(self) -> None:
        self.closed = True
        self.raw.close()


def _asc_reader_class() -> type:
    class AbsoluteASCReader(can.ASCReader):
        """python-can's ASC reader, absolute times; a 1- or 2-digit fraction in the header's date is
        milliseconds (python-can's ASCWriter writes 5 ms as '.5'; CANoe always writes 3 digits)."""

        @staticmethod
        def _datetime_to_timestamp(datetime_string: str) -> float:
            head, dot, tail = datetime_string.partition(".")
            frac, space, rest = tail.partition(" ")
            if dot and frac.isdigit() and len(frac) < 3:
                datetime_string = f"{head}.{frac.zfill(3)}{space}{rest}"
            return can.ASCReader._datetime_to_timestamp(datetime_string)

    return AbsoluteASCReader


class _ReaderWarnings(logging.Handler):
    """python-can's readers log some bad lines (TRC: 'Failed to parse message') instead of raising:
    count them as malformed lines with their position instead of printing them."""

    def __init__(self, where: Any, stats: LogStats) -> None:
        super().__init__(logging.WARNING)
        self.where, self.stats = where, stats

    def emit(self, record: logging.LogRecord) -> None:
        self.stats.note(self.where(), record.getMessage()[:120])


def _reader_of(path: Path, suffix: str, stats: LogStats, strict: bool, gzipped: bool
               ) -> tuple[Any, dict[str, Any], Any, _BoundedLines | None]:
    """(python-can reader class, its keyword arguments, its source, the bounded lines of a text format or None)."""
    name = str(path)
    if suffix in _TEXT_SUFFIXES:
        lines = _BoundedLines(_open_source(path, name), name, stats, strict)
        reader_class = _asc_reader_class() if suffix == ".asc" else can.TRCReader
        return reader_class, ({"relative_timestamp": False} if suffix == ".asc" else {}), lines, lines
    reader_class = {".blf": can.BLFReader, ".csv": can.CSVReader, ".db": can.SqliteReader,
                    ".mf4": can.MF4Reader}[suffix]
    source: Any = name
    if gzipped:  # python-can's own way for .blf.gz / .csv.gz
        source = gzip.open(name, "rb" if suffix == ".blf" else "rt")  # noqa: SIM115 - the reader owns it
    return reader_class, {}, source, None


def _python_can_messages(path: Path, suffix: str, stats: LogStats, strict: bool, gzipped: bool = False
                         ) -> Iterator[can.Message]:
    """Messages of a python-can format; bad lines counted (text formats resume after them), a corrupt
    file a LogError naming it and the position the reader knows."""
    name = str(path)
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise LogError(f"{name}: reading MF4 needs asammdf: install motoekf[mf4]", EX_UNAVAILABLE)
    if not path.is_file():
        raise LogError(f"{name}: no such log file", EX_NOINPUT)
    reader_class, kwargs, source, lines = _reader_of(path, suffix, stats, strict, gzipped)
    count = [0]
    last_t: list[float | None] = [None]
    reader: Any = None

    def position() -> str:
        if lines is not None:
            return f"{name}:{lines.number}"
        where = f"{name}: after frame {count[0]}" + (f" (t={last_t[0]:.6f})" if last_t[0] is not None else "")
        try:  # the binary readers read whole blocks: where the block ended
            return f"{where}, before byte {reader.file.tell()}"
        except Exception:  # noqa: BLE001 - no file position (sqlite, closed file)
            return where

    kind = suffix[1:].upper()
    watcher = _ReaderWarnings(position, stats)
    can_log = logging.getLogger("can.io")
    can_log.addHandler(watcher)
    propagate, can_log.propagate = can_log.propagate, False
    try:
        failure = None
        try:
            reader = reader_class(source, **kwargs)
        except Exception as exc:  # noqa: BLE001 - python-can raises anything on a corrupt header
            failure = f"{name}: not a readable {kind} file: {_reason(exc)}"
        if failure is not None:
            _collect_quietly()  # asammdf's half-built MDF4 complains from __del__: not the user's business
            raise LogError(failure)
        try:
            iterator = iter(reader)
            while True:
                try:
                    msg = next(iterator)
                except StopIteration:
                    break
                except LogFormatError:
                    raise
                except Exception as exc:  # noqa: BLE001 - any reader failure: say where, keep what is valid
                    if lines is None:
                        raise LogError(f"{position()}: corrupt {kind} file: {_reason(exc)}") from None
                    stats.note(position(), _reason(exc))
                    if strict:
                        raise LogFormatError(stats.first_errors[-1]) from None
                    resumed = copy.copy(reader)  # the header's state (base, start time, columns) carries on
                    resumed._extract_header = lambda: None  # type: ignore[method-assign]
                    iterator = iter(resumed)
                    continue
                count[0] += 1
                last_t[0] = msg.timestamp
                if strict and stats.malformed:
                    raise LogFormatError(stats.first_errors[-1])
                yield msg
        finally:
            with contextlib.suppress(Exception):  # closing a corrupt file must not hide the real error
                reader.stop()
    finally:
        can_log.removeHandler(watcher)
        can_log.propagate = propagate


def _collect_quietly() -> None:
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def read_log(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
             strict: bool = False, channel: str | None = None) -> Iterator[Frame]:
    """Frames of any log: candump text (``.log``, ``.txt``, ``-`` = standard input) here, the
    others (``.asc``, ``.blf``, ``.trc``, ``.csv``, ``.db``, ``.mf4``) through python-can.

    ``ids``: keep only frames on these IDs, as the live service's kernel filters do.
    ``channel``: the interface to keep (python-can formats: the channel python-can reports).
    Raises LogError (with ``exit_code``) for a log that cannot be read, LogFormatError with ``strict``.
    """
    stats = stats if stats is not None else LogStats()
    suffix, gzipped = log_suffix(path)
    if suffix in CANDUMP_SUFFIXES:
        yield from read_candump(path, stats, ids, strict, channel)
        return
    if suffix not in PYTHON_CAN_SUFFIXES:
        raise LogError(f"{path}: unknown log format {suffix!r} (candump .log/.txt, .asc, .blf, .trc, .csv, .db, "
                       ".mf4, each also .gz)", EX_DATAERR)
    if gzipped and suffix in (".db", ".mf4"):
        raise LogError(f"{path}: a compressed {suffix[1:].upper()} file cannot be read as it is: gunzip it first")
    if suffix == ".csv" and _csv_kind(Path(path)) == "gvret":
        yield from read_gvret(path, stats, ids, strict, channel)
        return
    gate = _ChannelGate(str(path), channel, stats)
    stats.channel = channel
    seen = stats.ids
    for msg in _python_can_messages(Path(path), suffix, stats, strict, gzipped):
        stats.lines += 1
        ch = msg.channel
        if ch is not None and not gate.admit(str(ch)):
            continue
        if msg.is_remote_frame or msg.is_error_frame:
            stats.skipped_special += 1
            continue
        stats.frames += 1
        arb = msg.arbitration_id
        seen[arb] = seen.get(arb, 0) + 1
        if ids is not None and arb not in ids:
            stats.filtered += 1
            continue
        if not gate.conflict:
            yield msg.timestamp, arb, bytes(msg.data), msg.is_extended_id
    gate.check_end()


def log_suffix(path: str | Path) -> tuple[str, bool]:
    """(format suffix, compressed): ``ride.asc.gz`` -> ('.asc', True); standard input ('', False)."""
    if str(path) == STDIN:
        return "", False
    p = Path(path)
    if p.suffix.lower() == ".gz":
        return Path(p.stem).suffix.lower(), True
    return p.suffix.lower(), False


PYTHON_CAN_CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"


def _csv_kind(path: Path) -> str:
    """'gvret' for SavvyCAN's native CSV, 'python-can' for python-can's; LogError for any other CSV."""
    if not path.is_file():
        raise LogError(f"{path}: no such log file", EX_NOINPUT)
    source = _open_source(path, str(path), MAX_LINE)
    source.close()
    header = source.ahead.split(b"\n", 1)[0].decode("utf-8", errors="replace").strip()
    if header.startswith(GVRET_HEADER):
        return "gvret"
    if header.replace(" ", "") == PYTHON_CAN_CSV_HEADER or not header:
        return "python-can"
    raise LogError(f"{path}: not python-can's CSV format (its header: {PYTHON_CAN_CSV_HEADER}); "
                   f"this one starts {header[:60]!r}")


def _gvret_row(tokens: list[str], bus: int) -> tuple[str, Frame]:
    """(bus, frame) of one GVRET CSV row, ``166064000,0000021A,false,[Rx,]0,8,FE,36,...``: time in us,
    hex ID (extended if 'true' or above 0x7FF, as SavvyCAN reads it), bus, length, hex bytes."""
    try:
        us, arb, n = int(tokens[0]), int(tokens[1], 16), int(tokens[bus + 1])
        fields = tokens[bus + 2:bus + 2 + n]
        if us < 0 or arb > 0x1FFFFFFF or not 0 <= n <= 8 or len(fields) != n or \
                any(not 1 <= len(b.strip()) <= 2 for b in fields):
            raise ValueError
        data = bytes(int(b, 16) for b in fields)
    except (ValueError, IndexError):
        raise LogFormatError("expected 'MICROSECONDS,ID,EXTENDED,[DIR,]BUS,LEN,D1,...'") from None
    return tokens[bus].strip(), (us / 1e6, arb, data, tokens[2].strip().lower() == "true" or arb > 0x7FF)


def read_gvret(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
               strict: bool = False, channel: str | None = None) -> Iterator[Frame]:
    """Frames of a SavvyCAN GVRET CSV (``Time Stamp,ID,Extended,[Dir,]Bus,LEN,D1..D8``, .gz too);
    ``channel`` is the Bus column ('0', '1', ...). Bad rows counted (LogStats) as in read_candump."""
    stats = stats if stats is not None else LogStats()
    name = str(path)
    gate = _ChannelGate(name, channel, stats)
    stats.channel = channel
    source = _open_source(path, name)
    bus = 3
    try:
        for number, line in enumerate(_bounded_lines(source, "utf-8"), 1):
            stats.lines += 1
            if number == 1 and line.__class__ is str:
                bus = 4 if "Dir" in line.split(",") else 3  # SavvyCAN's V2 header has a Dir column
                continue
            got = _gvret_line(line, bus, f"{name}:{number}", stats, strict)
            if got is None or not gate.admit(got[0]):
                continue
            frame = got[1]
            stats.frames += 1
            stats.ids[frame[1]] = stats.ids.get(frame[1], 0) + 1
            if ids is not None and frame[1] not in ids:
                stats.filtered += 1
            elif not gate.conflict:
                yield frame
        gate.check_end()
    finally:
        source.close()


def _gvret_line(line: str | int, bus: int, where: str, stats: LogStats, strict: bool) -> tuple[str, Frame] | None:
    """(bus, frame) of one GVRET line; None for a blank line or a bad one (counted; strict: raised)."""
    if line.__class__ is int:
        if line == -1:  # type: ignore[comparison-overlap]
            raise no_newline_error(*where.rsplit(":", 1))  # type: ignore[arg-type]
        reason = f"line of {line} characters: not a CAN frame"
    elif not line.strip():  # type: ignore[union-attr]
        return None
    else:
        try:
            return _gvret_row(line.strip().split(","), bus)  # type: ignore[union-attr]
        except LogFormatError as exc:
            reason = f"{exc}: {line.strip()[:80]!r}"  # type: ignore[union-attr]
    stats.note(where, reason)
    if strict:
        raise LogFormatError(stats.first_errors[-1])
    return None


class ExactASCWriter(can.ASCWriter):
    """python-can's ASC writer, with the times kept to the microsecond: python-can's own writes the
    first frame's time to the millisecond in ``Begin Triggerblock`` (truncated) but every frame as
    an offset from the untruncated time, so a reader is off by that frame's sub-millisecond part;
    this one writes the offsets from the truncated date, and the date's milliseconds with 3 digits
    (python-can writes 5 ms as '.5', which its own reader reads as 500 ms)."""

    def _format_header_datetime(self, dt: datetime) -> str:
        return dt.strftime(f"%a %b %d %H:%M:%S.{dt.microsecond // 1000:03d} %Y")

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if not self.header_written and message and timestamp is not None:
            self.started = self.last_timestamp = math.floor(timestamp * 1000) / 1000
            start = datetime.fromtimestamp(self.started)
            self.file.write(f"Begin Triggerblock {self._format_header_datetime(start)}\n")
            self.header_written = True
            super().log_event("Start of measurement", self.started)
        super().log_event(message, timestamp)
