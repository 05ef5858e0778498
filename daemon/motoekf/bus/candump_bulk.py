"""candump ``-L`` logs read in bulk: blocks of frames as numpy arrays, in bounded memory.

The streaming reader (can_log.read_candump) is the reference: this one gives the same frames,
the same ``LogStats`` and the same malformed-line reports, only faster. A file is read in chunks
of about ``chunk_bytes`` (cut at a line end); in each chunk the lines of the canonical form
``(DIGITS.DIGITS) IFACE ID#HEX`` (printable ASCII, single spaces, 3- or 8-digit hex ID, up to 8
data bytes, timestamp digits forming an integer below 2^53) are parsed together with numpy over fixed-width fields
(lines grouped by their field widths). Every other line (remote, error and CAN FD frames,
comments, blank and malformed lines, other spacing) goes through ``parse_candump_line``, the
streaming reader's own parser, so its result and its counting cannot differ.

Timestamps: the digits form an integer N < 2^53 (exact in float64) divided by 10^d (exact), one
correctly rounded IEEE division: the same double as ``float(text)``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .can_log import _FILTERED, CAN_ERR_FLAG, LogFormatError, LogStats, parse_candump_line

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


class _ChunkParser:
    """Parses chunks of whole lines; keeps the running line number and the counters."""

    def __init__(self, name: str, stats: LogStats, ids: frozenset[int] | None, strict: bool) -> None:
        self.name, self.stats, self.strict = name, stats, strict
        self.ids = ids
        self.id_array = None if ids is None else np.array(sorted(ids), dtype=np.int64)
        self.lines_before = 0
        self.error: LogFormatError | None = None  # set by a strict stop; raised after the block is used

    def parse(self, chunk: bytes) -> FrameBlock:
        if b"\r" in chunk:  # universal newlines, as the streaming reader's text mode
            chunk = chunk.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        a = np.frombuffer(chunk, dtype=np.uint8)
        ends = np.flatnonzero(a == 10)
        if a.size and a[-1] != 10:
            ends = np.append(ends, a.size)  # the last line of a file without a final newline
        starts = np.empty_like(ends)
        starts[:1] = 0
        starts[1:] = ends[:-1] + 1
        n_lines = ends.size
        lengths = ends - starts
        line_of = np.repeat(np.arange(n_lines), lengths + 1)[: a.size]  # line index of every byte
        canon = np.zeros(n_lines, dtype=bool)
        cols: list[tuple[np.ndarray, ...]] = []
        spaces = np.flatnonzero(a == 32)
        hashes = np.flatnonzero(a == ord("#"))
        n_sp = np.bincount(line_of[spaces], minlength=n_lines)
        n_hash = np.bincount(line_of[hashes], minlength=n_lines)
        cand = (n_sp == 2) & (n_hash == 1) & (lengths > 0)
        if cand.any():
            first_sp = np.full(n_lines, -1)
            sp_lines = line_of[spaces]
            # first and second space of each candidate line
            order_in_line = np.arange(spaces.size) - np.searchsorted(sp_lines, sp_lines)
            first_sp[sp_lines[order_in_line == 0]] = spaces[order_in_line == 0]
            second_sp = np.full(n_lines, -1)
            second_sp[sp_lines[order_in_line == 1]] = spaces[order_in_line == 1]
            hash_at = np.full(n_lines, -1)
            hash_at[line_of[hashes]] = hashes
            rows = np.flatnonzero(cand)
            key = np.stack([lengths[rows], first_sp[rows] - starts[rows], second_sp[rows] - starts[rows],
                            hash_at[rows] - starts[rows]], axis=1)
            if (key == key[0]).all():  # the usual case: one layout for the whole chunk
                layouts, inverse = key[:1], np.zeros(rows.size, dtype=np.int64)
            else:
                layouts, inverse = np.unique(key, axis=0, return_inverse=True)
                inverse = inverse.reshape(-1)
            for g, (width, sp1, sp2, hpos) in enumerate(layouts.tolist()):
                grows = rows if layouts.shape[0] == 1 else rows[inverse == g]
                m = a[starts[grows, None] + np.arange(width)]
                parsed = _parse_group(m, sp1, sp2, hpos)
                if parsed is None:
                    continue
                ok = parsed[0]
                canon[grows[ok]] = True
                cols.append((grows[ok], *(c[ok] for c in parsed[1:])))
        # the reference parser for every other line, in order, counting as the streaming reader
        stats = self.stats
        extra_rows: list[int] = []
        extra: list[tuple[float, int, bytes, bool]] = []
        stop_at = n_lines
        for i in np.flatnonzero(~canon).tolist():
            line = chunk[starts[i]:ends[i] + 1].decode("ascii", errors="replace")
            if line[:1] != "(" and (not line.strip() or line.lstrip().startswith("#")):
                continue
            try:
                frame = parse_candump_line(line, self.ids)
            except LogFormatError as exc:
                stats.note(f"{self.name}:{self.lines_before + i + 1}", f"{exc}: {line.strip()[:80]!r}")
                if self.strict:
                    self.error = LogFormatError(stats.first_errors[-1])
                    stop_at = i
                    break
                continue
            if frame is None:
                stats.skipped_special += 1
                continue
            stats.frames += 1
            if frame is _FILTERED:
                stats.filtered += 1
                continue
            extra_rows.append(i)
            extra.append(frame)
        stats.lines += stop_at + 1 if self.error is not None else n_lines
        self.lines_before += n_lines
        block = self._assemble(cols, extra_rows, extra, stop_at)
        return block

    def _assemble(self, cols: list[tuple[np.ndarray, ...]], extra_rows: list[int],
                  extra: list[tuple[float, int, bytes, bool]], stop_at: int) -> FrameBlock:
        stats = self.stats
        if cols:
            row, t, arb, ext, dlc, payload = (np.concatenate(c) for c in zip(*cols, strict=True))
        else:
            row, t, arb = np.empty(0, np.int64), np.empty(0), np.empty(0, np.int64)
            ext, dlc, payload = np.empty(0, bool), np.empty(0, np.int64), np.empty((0, CLASSIC_MAX), np.uint8)
        keep = row < stop_at
        stats.frames += int(keep.sum())
        if self.id_array is not None:
            wanted = np.isin(arb, self.id_array) & keep
            stats.filtered += int((keep & ~wanted).sum())
            keep = wanted
        row, t, arb, ext, dlc, payload = row[keep], t[keep], arb[keep], ext[keep], dlc[keep], payload[keep]
        long_data: dict[int, bytes] = {}
        if extra:
            e_row = np.array(extra_rows, dtype=np.int64)
            e_t = np.array([f[0] for f in extra], dtype=np.float64)
            e_arb = np.array([f[1] for f in extra], dtype=np.int64)
            e_ext = np.array([f[3] for f in extra], dtype=bool)
            e_dlc = np.array([len(f[2]) for f in extra], dtype=np.int64)
            e_payload = np.zeros((len(extra), CLASSIC_MAX), dtype=np.uint8)
            for k, f in enumerate(extra):
                if len(f[2]) <= CLASSIC_MAX:
                    e_payload[k, : len(f[2])] = np.frombuffer(f[2], dtype=np.uint8)
            row = np.concatenate([row, e_row])
            order = np.argsort(row, kind="stable")
            t = np.concatenate([t, e_t])[order]
            arb = np.concatenate([arb, e_arb])[order]
            ext = np.concatenate([ext, e_ext])[order]
            dlc = np.concatenate([dlc, e_dlc])[order]
            payload = np.concatenate([payload, e_payload])[order]
            position = np.empty_like(order)
            position[order] = np.arange(order.size)
            base = order.size - len(extra)
            for k, f in enumerate(extra):
                if len(f[2]) > CLASSIC_MAX:
                    long_data[int(position[base + k])] = f[2]
        elif row.size > 1 and not (row[1:] > row[:-1]).all():  # several layouts: back into line order
            order = np.argsort(row, kind="stable")
            t, arb, ext, dlc, payload = t[order], arb[order], ext[order], dlc[order], payload[order]
        return FrameBlock(t, arb, ext, dlc, payload, long_data)


def read_candump_blocks(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
                        strict: bool = False, chunk_bytes: int = 1 << 20) -> Iterator[FrameBlock]:
    """Blocks of the frames of a candump -L log, as ``read_candump`` yields them one by one.

    Same filter (``ids``), same ``stats``; with ``strict``, the block up to the first malformed line
    is yielded, then LogFormatError (naming file:line) is raised.
    """
    stats = stats if stats is not None else LogStats()
    parser = _ChunkParser(str(path), stats, ids, strict)
    with open(path, "rb") as f:
        rest = b""
        while True:
            data = f.read(chunk_bytes)
            if not data:
                if rest:
                    yield parser.parse(rest)
                break
            data = rest + data
            cut = data.rfind(b"\n") + 1
            if cut == 0:  # no line end yet: a very long line; read on
                rest = data
                continue
            rest = data[cut:]
            block = parser.parse(data[:cut])
            yield block
            if parser.error is not None:
                raise parser.error
        if parser.error is not None:
            raise parser.error
