"""candump ``-L`` logs read in bulk: blocks of frames as numpy arrays, in bounded memory.

The streaming reader (can_log.read_candump) is the reference: this one gives the same frames,
the same ``LogStats``, the same malformed-line reports and the same errors, only faster. A file
is read in chunks of about ``chunk_bytes`` cut at a line end (a line longer than MAX_LINE is
counted by its length, never held); in each chunk the lines of the canonical form
``(DIGITS.DIGITS) IFACE ID#HEX`` on the kept interface (printable ASCII, single spaces, 3- or
8-digit hex ID, up to 8 data bytes, timestamp digits forming an integer below 2^53) are parsed
together with numpy over fixed-width fields (lines grouped by their field widths). Every other
line (remote, error and CAN FD frames, other interfaces, plain candump output, comments, blank
and malformed lines, other spacing) goes, in its place in the order, through the streaming
reader's own line parser (``_parse_fields``) and the same per-line rules as ``read_candump``.

Timestamps: the digits form an integer N < 2^53 (exact in float64) divided by 10^d (exact), one
correctly rounded IEEE division: the same double as ``float(text)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .can_log import (
    CAN_ERR_FLAG,
    MAX_LINE,
    MAX_RUN_WITHOUT_NEWLINE,
    NO_TIMESTAMPS,
    STDIN,
    LogError,
    LogFormatError,
    LogStats,
    _ChannelGate,
    _DeltaClock,
    _LineExtras,
    _open_candump,
    _parse_fields,
    no_newline_error,
)
from .frame_keys import EXTENDED_FLAG

CLASSIC_MAX = 8  # data bytes kept in ``FrameBlock.payload``; longer (CAN FD) payloads go to ``long_data``
_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF", 10):
    _HEX[_c] = _i
_MAX_TS_DIGITS = 18  # int64 holds them; rows with N >= 2^53 (not exact in float64) go to the reference parser
_EXACT = 2**53


@dataclass
class FrameBlock:
    """Frames of consecutive log lines, in file order: n rows.

    ``t`` (n,) s, ``arb`` (n,) arbitration ID (29 bits for extended), ``ext`` (n,) bool, ``dlc`` (n,)
    data length in bytes, ``payload`` (n, 8) uint8 data, zero-padded; rows with more than 8 bytes
    have their data in ``long_data[row]`` instead.
    """

    t: np.ndarray
    arb: np.ndarray
    ext: np.ndarray
    dlc: np.ndarray
    payload: np.ndarray
    long_data: dict[int, bytes] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    def select(self, keep: np.ndarray) -> FrameBlock:
        """The rows where ``keep`` (bool (n,)) is True, in order."""
        rows = np.flatnonzero(keep)
        index = {int(r): k for k, r in enumerate(rows.tolist())}
        long = {index[r]: d for r, d in self.long_data.items() if r in index}
        return FrameBlock(self.t[rows], self.arb[rows], self.ext[rows], self.dlc[rows], self.payload[rows], long)

    def keys(self) -> np.ndarray:
        """(n,) int64 frame keys (bus/frame_keys.py): the ID, | EXTENDED_FLAG where extended."""
        return np.where(self.ext, self.arb | EXTENDED_FLAG, self.arb).astype(np.int64, copy=False)

    def data(self, row: int) -> bytes:
        """The data bytes of one row."""
        long = self.long_data.get(row)
        return long if long is not None else self.payload[row, : self.dlc[row]].tobytes()


def _parse_group(m: np.ndarray, sp1: int, sp2: int, hash_pos: int) -> tuple[np.ndarray, ...] | None:
    """Canonical lines of one width layout (m: (n, L) uint8); None if the layout cannot be canonical.

    Returns (ok (n,) bool, t, arb, ext, dlc, payload) for the rows, valid where ok.
    """
    n, width = m.shape
    ts_w = sp1 - 2  # between '(' and ')'
    id_w = hash_pos - sp2 - 1
    data_w = width - hash_pos - 1
    if ts_w < 1 or id_w not in (3, 8) or data_w % 2 or data_w > 2 * CLASSIC_MAX or sp2 - sp1 < 2:
        return None
    ts = m[:, 1:sp1 - 1]
    dots = np.flatnonzero(ts[0] == ord("."))
    if dots.size != 1:
        return None
    dot = int(dots[0])
    digit_cols = np.r_[0:dot, dot + 1:ts_w]
    if not 1 <= digit_cols.size <= _MAX_TS_DIGITS:
        return None
    printable = (m > 32) & (m < 127)
    printable[:, sp1] = m[:, sp1] == 32
    printable[:, sp2] = m[:, sp2] == 32
    ok = printable.all(axis=1)
    ok &= (m[:, 0] == ord("(")) & (m[:, sp1 - 1] == ord(")")) & (m[:, hash_pos] == ord("#"))
    ok &= ts[:, dot] == ord(".")
    digits = ts[:, digit_cols].astype(np.int64) - ord("0")
    ok &= ((digits >= 0) & (digits <= 9)).all(axis=1)
    ident = _HEX[m[:, sp2 + 1:hash_pos]]
    data = _HEX[m[:, hash_pos + 1:]]
    ok &= (ident != 255).all(axis=1) & (data != 255).all(axis=1)
    # timestamp: N / 10^d, exact N, one rounding (see the module docstring)
    powers = 10 ** np.arange(digit_cols.size - 1, -1, -1, dtype=np.int64)
    whole = np.where(ok[:, None], digits, 0) @ powers
    ok &= whole < _EXACT
    t = whole.astype(np.float64) / 10.0 ** (ts_w - 1 - dot)
    arb = np.zeros(n, dtype=np.int64)
    for k in range(id_w):
        arb = (arb << 4) | ident[:, k]
    ext = np.full(n, id_w == 8)
    if id_w == 8:
        ok &= (arb & CAN_ERR_FLAG) == 0  # error frames: the reference parser decides (skipped, counted)
        arb &= 0x1FFFFFFF
    nbytes = data_w // 2
    payload = np.zeros((n, CLASSIC_MAX), dtype=np.uint8)
    payload[:, :nbytes] = (data[:, 0::2] << 4) | data[:, 1::2]
    return ok, t, arb, ext, np.full(n, nbytes, dtype=np.int64), payload


_STOP = object()


class _ChunkParser:
    """Parses chunks of whole lines in order; keeps read_candump's running state and counters."""

    def __init__(self, name: str, stats: LogStats, ids: frozenset[int] | None, strict: bool,
                 channel: str | None, clock: _DeltaClock | None = None) -> None:
        self.name, self.stats, self.strict = name, stats, strict
        self.clock, self.extras = clock, _LineExtras(stats)
        self.ids = ids
        self.id_array = None if ids is None else np.array(sorted(ids), dtype=np.int64)
        self.gate = _ChannelGate(name, channel, stats)
        stats.channel = channel
        self.current = channel
        self.current_bytes = None if channel is None else channel.encode("ascii", errors="replace")
        self.number = self.frames = self.filtered = self.kept = 0
        self.error: Exception | None = None  # a stop (strict, no timestamps): raised after the block is used

    # --- one line, exactly as read_candump's loop body ---------------------------------------------

    def _line(self, line: str | int, number: int) -> Any:
        """read_candump's handling of one line: the frame to yield, None, or _STOP (self.error set)."""
        stats = self.stats
        if line.__class__ is int:
            stats.note(f"{self.name}:{number}", f"line of {line} characters: not a CAN frame")
            if self.strict:
                self.error = LogFormatError(stats.first_errors[-1])
                return _STOP
            return None
        parts = line.split()  # type: ignore[union-attr]
        if not parts or parts[0][:1] == "#":
            return None
        try:
            ch, frame = _parse_fields(parts, self.ids, self.clock)
        except LogFormatError as exc:
            if self.extras.absorb(line, parts, number):  # type: ignore[arg-type]
                return None
            if self.frames == 0 and str(exc) == NO_TIMESTAMPS:
                self.error = LogError(f"{self.name}:{number}: {NO_TIMESTAMPS}")
                return _STOP
            stats.note(f"{self.name}:{number}", f"{exc}: {line.strip()[:80]!r}")  # type: ignore[union-attr]
            if self.strict:
                self.error = LogFormatError(stats.first_errors[-1])
                return _STOP
            return None
        if ch != self.current:
            if self.current is None:
                self.current = self.gate.current = stats.channel = ch
                self.current_bytes = ch.encode("ascii", errors="replace")
            else:
                if frame is None:
                    self.extras.special_at = number
                self.gate.admit(ch)
                return None
        self.kept += 1
        if frame is None:
            stats.skipped_special += 1
            self.extras.special_at = number
            return None
        self.frames += 1
        arb = frame[1]
        stats.ids[arb] = stats.ids.get(arb, 0) + 1
        if self.ids is not None and arb not in self.ids:
            self.filtered += 1
            return None
        return None if self.gate.conflict else frame

    def overlong(self, length: int) -> FrameBlock:
        """A line longer than MAX_LINE that spanned chunks: counted by its length."""
        self.number += 1
        self._line(length, self.number)
        return _empty_block()

    # --- a chunk ---------------------------------------------------------------------------------

    def parse(self, chunk: bytes) -> FrameBlock:
        a = np.frombuffer(chunk, dtype=np.uint8)
        ends = np.flatnonzero(a == 10)
        if a.size and a[-1] != 10:
            ends = np.append(ends, a.size)  # the last line of a file without a final newline
        starts = np.empty_like(ends)
        starts[:1] = 0
        starts[1:] = ends[:-1] + 1
        n_lines = ends.size
        lengths = ends - starts
        first = self.number  # line number before this chunk
        # lines before the kept interface is known go one by one (usually just the file's first)
        r0 = 0
        slow_frames: list[tuple[int, tuple[float, int, bytes, bool]]] = []
        while self.current is None and r0 < n_lines:
            if self._slow_row(chunk, starts, ends, lengths, r0, first, slow_frames):
                return self._finish(chunk, [], slow_frames, r0, first)
            r0 += 1
        fast_cols = self._canonical(a, starts, lengths, r0)
        fast_rows = fast_cols[0] if fast_cols else np.empty(0, np.int64)
        is_fast = np.zeros(n_lines, dtype=bool)
        is_fast[fast_rows] = True
        is_fast[:r0] = True  # done already
        slow_rows = np.flatnonzero(~is_fast).tolist()
        # fast rows are counted in runs between the slow rows, in order (the gate can change at a slow row)
        runs = []
        pos = 0
        stop = n_lines
        for i in slow_rows:
            k = int(np.searchsorted(fast_rows, i))
            runs.append((pos, k, self.gate.conflict))
            self._count_fast(fast_cols, pos, k)
            pos = k
            if self._slow_row(chunk, starts, ends, lengths, i, first, slow_frames):
                stop = i
                break
        else:
            k = fast_rows.size
            runs.append((pos, k, self.gate.conflict))
            self._count_fast(fast_cols, pos, k)
        keep = np.zeros(fast_rows.size, dtype=bool)
        for lo, hi, conflict in runs:
            if not conflict:
                keep[lo:hi] = True
        if self.id_array is not None and fast_rows.size:
            keep &= np.isin(fast_cols[2], self.id_array)
        if self.error is not None:
            keep &= fast_rows < stop
            self.number = first + stop + 1
        else:
            self.number = first + n_lines
        cols = [c[keep] for c in fast_cols] if fast_cols else []
        return _merge(cols, slow_frames)

    def _finish(self, chunk: bytes, cols: list, slow_frames: list, stop: int, first: int) -> FrameBlock:
        self.number = first + stop + 1
        return _merge(cols, slow_frames)

    def _slow_row(self, chunk: bytes, starts: np.ndarray, ends: np.ndarray, lengths: np.ndarray, i: int,
                  first: int, slow_frames: list) -> bool:
        """One line through _line; True when it stopped the reading."""
        length = int(lengths[i])
        line: str | int = length if length > MAX_LINE else \
            chunk[int(starts[i]):int(ends[i])].decode("ascii", errors="replace")
        got = self._line(line, first + i + 1)
        if got is _STOP:
            return True
        if got is not None:
            slow_frames.append((i, got))
        return False

    def _count_fast(self, cols: tuple[np.ndarray, ...] | None, lo: int, hi: int) -> None:
        """read_candump's counting for the canonical rows lo..hi-1 (data frames on the kept interface)."""
        n = hi - lo
        if not n or cols is None:
            return
        self.kept += n
        self.frames += n
        arb = cols[2][lo:hi]
        values, counts = np.unique(arb, return_counts=True)
        seen = self.stats.ids
        for v, c in zip(values.tolist(), counts.tolist(), strict=True):
            seen[v] = seen.get(v, 0) + c
        if self.id_array is not None:
            self.filtered += int(n - np.isin(arb, self.id_array).sum())

    def _canonical(self, a: np.ndarray, starts: np.ndarray, lengths: np.ndarray, r0: int
                   ) -> tuple[np.ndarray, ...] | None:
        """(row, t, arb, ext, dlc, payload) of the canonical lines from row r0 on, on the kept interface."""
        n_lines = starts.size
        if r0 >= n_lines or self.current_bytes is None:
            return None
        line_of = np.repeat(np.arange(n_lines), lengths + 1)[: a.size]  # line index of every byte
        spaces = np.flatnonzero(a == 32)
        hashes = np.flatnonzero(a == ord("#"))
        sp_lines = line_of[spaces]
        n_sp = np.bincount(sp_lines, minlength=n_lines)
        n_hash = np.bincount(line_of[hashes], minlength=n_lines)
        cand = (n_sp == 2) & (n_hash == 1) & (lengths > 0) & (lengths <= MAX_LINE)
        cand[:r0] = False
        if not cand.any():
            return None
        order_in_line = np.arange(spaces.size) - np.searchsorted(sp_lines, sp_lines)
        first_sp = np.full(n_lines, -1)
        first_sp[sp_lines[order_in_line == 0]] = spaces[order_in_line == 0]
        second_sp = np.full(n_lines, -1)
        second_sp[sp_lines[order_in_line == 1]] = spaces[order_in_line == 1]
        hash_at = np.full(n_lines, -1)
        hash_at[line_of[hashes]] = hashes
        rows = np.flatnonzero(cand)
        key = np.stack([lengths[rows], first_sp[rows] - starts[rows], second_sp[rows] - starts[rows],
                        hash_at[rows] - starts[rows]], axis=1)
        if (key == key[0]).all():  # the usual case: one layout for the whole chunk
            layouts, inverse = key[:1], None
        else:
            layouts, inverse = np.unique(key, axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
        iface = np.frombuffer(self.current_bytes, dtype=np.uint8)
        parts = []
        for g, (width, sp1, sp2, hpos) in enumerate(layouts.tolist()):
            if sp2 - sp1 - 1 != iface.size:
                continue  # another interface (or garbage): line by line
            grows = rows if inverse is None else rows[inverse == g]
            m = a[starts[grows, None] + np.arange(width)]
            parsed = _parse_group(m, sp1, sp2, hpos)
            if parsed is None:
                continue
            ok = parsed[0] & (m[:, sp1 + 1:sp2] == iface).all(axis=1)
            parts.append((grows[ok], *(c[ok] for c in parsed[1:])))
        if not parts:
            return None
        cols = tuple(np.concatenate(c) for c in zip(*parts, strict=True))
        if len(parts) > 1:
            order = np.argsort(cols[0], kind="stable")
            cols = tuple(c[order] for c in cols)
        return cols


def _empty_block() -> FrameBlock:
    return FrameBlock(np.empty(0), np.empty(0, np.int64), np.empty(0, bool), np.empty(0, np.int64),
                      np.empty((0, CLASSIC_MAX), np.uint8))


def _merge(cols: list[np.ndarray], slow: list[tuple[int, tuple[float, int, bytes, bool]]]) -> FrameBlock:
    """One FrameBlock in line order from the canonical rows' columns and the frames of the other lines."""
    if cols:
        row, t, arb, ext, dlc, payload = cols
    else:
        block = _empty_block()
        row, t, arb, ext, dlc, payload = np.empty(0, np.int64), block.t, block.arb, block.ext, block.dlc, block.payload
    if not slow:
        return FrameBlock(t, arb, ext, dlc, payload)
    e_row = np.array([r for r, _ in slow], dtype=np.int64)
    frames = [f for _, f in slow]
    e_payload = np.zeros((len(frames), CLASSIC_MAX), dtype=np.uint8)
    for k, f in enumerate(frames):
        if len(f[2]) <= CLASSIC_MAX:
            e_payload[k, : len(f[2])] = np.frombuffer(f[2], dtype=np.uint8)
    order = np.argsort(np.concatenate([row, e_row]), kind="stable")
    block = FrameBlock(
        np.concatenate([t, np.array([f[0] for f in frames], dtype=np.float64)])[order],
        np.concatenate([arb, np.array([f[1] for f in frames], dtype=np.int64)])[order],
        np.concatenate([ext, np.array([f[3] for f in frames], dtype=bool)])[order],
        np.concatenate([dlc, np.array([len(f[2]) for f in frames], dtype=np.int64)])[order],
        np.concatenate([payload, e_payload])[order],
    )
    position = np.empty_like(order)
    position[order] = np.arange(order.size)
    for k, f in enumerate(frames):
        if len(f[2]) > CLASSIC_MAX:
            block.long_data[int(position[row.size + k])] = f[2]
    return block


FRAMES_PER_BLOCK = 65536  # frames_to_blocks: about a MiB of candump text


def frames_to_blocks(frames: Iterable[tuple[float, int, bytes, bool]], size: int = FRAMES_PER_BLOCK
                     ) -> Iterator[FrameBlock]:
    """Blocks of ``size`` frames (t, ID, data, extended) from any reader, in order (``read_log`` for the logs
    python-can reads); where the reader raises, the block up to that frame is yielded first."""
    t: list[float] = []
    arb: list[int] = []
    ext: list[bool] = []
    dlc: list[int] = []
    payload = bytearray()
    long_data: dict[int, bytes] = {}

    def block() -> FrameBlock:
        return FrameBlock(np.array(t, dtype=np.float64), np.array(arb, dtype=np.int64), np.array(ext, dtype=bool),
                          np.array(dlc, dtype=np.int64),
                          np.frombuffer(bytes(payload), dtype=np.uint8).reshape(-1, CLASSIC_MAX), dict(long_data))

    pad = bytes(CLASSIC_MAX)
    it = iter(frames)
    while True:
        try:
            ft, fa, fd, fe = next(it)
        except StopIteration:
            break
        except Exception:  # the reader's error (LogError, ...) comes after the frames before it
            if t:
                yield block()
            raise
        n = len(fd)
        if n > CLASSIC_MAX:
            long_data[len(t)] = fd
            payload += pad
        else:
            payload += fd
            payload += pad[n:]
        t.append(ft)
        arb.append(fa)
        ext.append(fe)
        dlc.append(n)
        if len(t) >= size:
            yield block()
            t, arb, ext, dlc, payload, long_data = [], [], [], [], bytearray(), {}
    if t:
        yield block()


def read_candump_blocks(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
                        strict: bool = False, channel: str | None = None, chunk_bytes: int = 1 << 20
                        ) -> Iterator[FrameBlock]:
    """Blocks of the frames of a candump log (``-`` for standard input), as ``read_candump`` yields them.

    Same filter (``ids``), interface (``channel``), ``stats`` and errors; where read_candump raises
    mid-way (``strict``, a log without timestamps), the block up to that line is yielded first.
    """
    stats = stats if stats is not None else LogStats()
    name = "<stdin>" if str(path) == STDIN else str(path)
    f, clock = _open_candump(path, name, stats)
    parser = _ChunkParser(name, stats, ids, strict, channel, clock)
    try:
        rest = b""
        skipping = 0  # length so far of an overlong line being skipped
        while True:
            try:
                data = f.read(chunk_bytes)
            except OSError as exc:
                raise LogError(f"{name}:{parser.number + 1}: read error: {exc.strerror or exc}", 74) from None
            stats.bytes_read += len(data)
            if not data:
                if skipping:
                    yield parser.overlong(skipping)
                elif rest:
                    yield parser.parse(rest)
                break
            if skipping:
                nl = data.find(b"\n")
                if nl < 0:
                    skipping += len(data)
                    if skipping > MAX_RUN_WITHOUT_NEWLINE:
                        raise no_newline_error(name, parser.number + 1)
                    continue
                yield parser.overlong(skipping + nl)
                skipping = 0
                data = data[nl + 1:]
            else:
                data = rest + data
            cut = data.rfind(b"\n") + 1
            rest = data[cut:]
            if len(rest) > MAX_LINE:
                skipping, rest = len(rest), b""
            if cut:
                yield parser.parse(data[:cut])
            if parser.error is not None:
                raise parser.error
        if parser.error is not None:
            raise parser.error
        if parser.current is not None and parser.kept:
            stats.channels[parser.current] = stats.channels.get(parser.current, 0) + parser.kept
        parser.gate.check_end()
    finally:  # as read_candump: published even if the consumer stops early
        stats.lines += parser.number
        stats.frames += parser.frames
        stats.filtered += parser.filtered
        f.close()
