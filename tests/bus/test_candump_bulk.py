"""The bulk candump reader and the vectorised decoder against the streaming reference (can_log, FrameDecoder)."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest

from motoekf.bus.bulk_decoder import BulkDecoder
from motoekf.bus.can_log import LogFormatError, LogStats, read_candump
from motoekf.bus.candump_bulk import FrameBlock, read_candump_blocks
from motoekf.bus.frame_decoder import FrameDecoder
from motoekf.config import REPO_ROOT, load_config
from odd_candump_lines import ODD_LINES


def odd_log(path, seed: int = 3, n: int = 600, final_newline: bool = True):
    """A log of canonical frames with every odd line mixed in, as bytes (CR, non-ASCII included)."""
    rnd = random.Random(seed)
    lines = []
    t = 1_700_000_000.0
    for k in range(n):
        t += rnd.choice([0.000123, 0.001, 0.0005])
        fid = rnd.choice(["100", "101", "110", "111", "555", "1FFFFFFF"])
        data = bytes(rnd.randrange(256) for _ in range(rnd.choice([8, 8, 8, 2, 0])))
        lines.append(f"({t:.6f}) can0 {fid}#{data.hex().upper()}")
        if k % 17 == 0:
            lines.append(ODD_LINES[(k // 17) % len(ODD_LINES)])
    lines += ODD_LINES
    text = "\n".join(lines) + ("\n" if final_newline else "")
    path.write_bytes(text.encode("utf-8"))
    return path


def stats_dict(s: LogStats) -> dict:
    """The log's statistics, less how far a reader has read (its chunks differ where --strict stops it)."""
    d = dataclasses.asdict(s)
    d.pop("bytes_read")
    return d


def block_frames(blocks: list[FrameBlock]) -> list[tuple[float, int, bytes, bool]]:
    return [(float(b.t[i]), int(b.arb[i]), b.data(i), bool(b.ext[i])) for b in blocks for i in range(len(b))]


@pytest.mark.parametrize("chunk_bytes", [64, 997, 1 << 20])
@pytest.mark.parametrize("ids", [None, frozenset({0x100, 0x101, 0x110, 0x111, 0x123, 0x1ABCDEF0})])
@pytest.mark.parametrize("final_newline", [True, False])
def test_blocks_equal_the_streaming_reader(tmp_path, chunk_bytes, ids, final_newline):
    """Same frames (bit for bit: times, IDs, data, extended flag), same counts, same error texts."""
    log = odd_log(tmp_path / "odd.log", final_newline=final_newline)
    ref_stats, stats = LogStats(), LogStats()
    ref = list(read_candump(log, ref_stats, ids))
    got = block_frames(list(read_candump_blocks(log, stats, ids, chunk_bytes=chunk_bytes)))
    assert got == ref
    assert [type(f[0]) for f in got] == [float] * len(got)
    assert stats_dict(stats) == stats_dict(ref_stats)
    assert ref_stats.malformed >= 8 and ref_stats.skipped_special >= 3 and (ids is None or ref_stats.filtered)


@pytest.mark.parametrize("chunk_bytes", [64, 1 << 20])
def test_strict_stops_at_the_same_line(tmp_path, chunk_bytes):
    log = odd_log(tmp_path / "odd.log")
    ref_stats, stats = LogStats(), LogStats()
    ref: list = []
    with pytest.raises(LogFormatError) as ref_err:
        for f in read_candump(log, ref_stats, strict=True):
            ref.append(f)  # noqa: PERF402 - the frames before the error are kept
    blocks: list[FrameBlock] = []
    with pytest.raises(LogFormatError) as err:
        for b in read_candump_blocks(log, stats, strict=True, chunk_bytes=chunk_bytes):
            blocks.append(b)  # noqa: PERF402 - the blocks before the error are kept
    assert str(err.value) == str(ref_err.value)
    assert block_frames(blocks) == ref
    assert stats_dict(stats) == stats_dict(ref_stats)


@pytest.fixture
def reference_calls(monkeypatch):
    """Counts the lines the bulk reader hands to the reference parser."""
    import motoekf.bus.candump_bulk as bulk

    calls = []
    real = bulk._parse_fields
    monkeypatch.setattr(bulk, "_parse_fields",
                        lambda parts, ids=None, clock=None: calls.append(" ".join(parts)) or real(parts, ids, clock))
    return calls


@pytest.mark.parametrize("digits", [(10, 6), (4, 9), (1, 3), (13, 3), (0, 6)])
def test_timestamps_are_the_correctly_rounded_decimal(tmp_path, reference_calls, digits):
    """N / 10^d in one IEEE division is float(text), over random times of up to 16 digits (all on the fast path)."""
    whole, frac = digits
    rnd = np.random.default_rng(whole * 10 + frac)
    n = rnd.integers(0, min(10 ** (whole + frac), 2**53), 20000, dtype=np.int64)  # beyond 2^53: reference parser
    log = tmp_path / "t.log"
    text = "".join(f"({int(u) // 10**frac:0{whole}d}.{int(u) % 10**frac:0{frac}d}) can0 100#00\n".replace("(.", "(0.")
                   if whole else f"(.{int(u):0{frac}d}) can0 100#00\n" for u in n.tolist())
    log.write_text(text)
    got = np.concatenate([b.t for b in read_candump_blocks(log)])
    ref = [f[0] for f in read_candump(log)]
    assert got.tolist() == ref and len(ref) == 20000
    assert len(reference_calls) == 1  # the first line only: it names the interface


def test_canonical_lines_take_the_fast_path(tmp_path, reference_calls):
    """A simulated log goes through numpy entirely; the odd lines of odd_log, and only those, are handed over."""
    from motoekf.sim.ride_simulator import simulate, write_candump

    log = tmp_path / "sim.log"
    write_candump(simulate("urban", duration_s=5.0, seed=1), log)
    assert sum(len(b) for b in read_candump_blocks(log)) == 2505
    assert len(reference_calls) == 1  # the first line only: it names the interface
    reference_calls.clear()
    odd = odd_log(tmp_path / "odd.log")
    list(read_candump_blocks(odd))
    handed = {line for line in reference_calls[1:] if "\ufffd" not in line}  # less the first and the non-ASCII one
    assert handed <= {" ".join(line.split()) for line in ODD_LINES} and len(handed) >= 20
    assert ODD_LINES[0] not in handed and ODD_LINES[1] not in handed


def narrowed(dec: FrameDecoder) -> FrameDecoder:
    """The decoder with every signal's range cut to its middle half (the shipped DBCs' ranges are the raw
    ranges, so nothing is ever out of range otherwise)."""
    for fid in dec.frame_ids:
        plan = dec.plan(fid)
        scaling = []
        for scale, offset, factor, _, _ in plan.scaling:
            lo, hi = sorted((offset - 2**14 * scale, offset + 2**14 * scale))
            scaling.append((scale, offset, factor, lo, hi))
        dec._plans[fid] = dataclasses.replace(plan, scaling=tuple(scaling))
    return dec


@pytest.mark.parametrize("narrow", [False, True])
@pytest.mark.parametrize("config_name", ["motoekf.yaml", "mm710_abs.yaml"])
def test_bulk_decoder_equals_frame_decoder(config_name, narrow):
    """Random payloads (some of the wrong length, out of range) of every input message: the same values, types
    and counters as FrameDecoder.decode frame by frame."""
    cfg = load_config(REPO_ROOT / "config" / config_name)
    rnd = random.Random(9)
    ids = cfg.input_ids
    rows = []
    for _ in range(3000):
        fid = rnd.choice([*ids, 0x7FF])
        n = rnd.choice([8, 8, 8, 8, 3, 0])
        rows.append((fid, bytes(rnd.randrange(256) for _ in range(n))))
    block = FrameBlock(
        t=np.arange(len(rows), dtype=float), arb=np.array([r[0] for r in rows]), ext=np.zeros(len(rows), bool),
        dlc=np.array([len(r[1]) for r in rows]),
        payload=np.array([list(r[1].ljust(8, b"\0")) for r in rows], dtype=np.uint8))
    ref_dec, dec = FrameDecoder(cfg), FrameDecoder(cfg)
    if narrow:
        ref_dec, dec = narrowed(ref_dec), narrowed(dec)
    ref = [ref_dec.decode(fid, data) for fid, data in rows]
    got = BulkDecoder(dec).decode_block(block)
    assert got == ref
    assert [None if v is None else [type(x) for x in v] for v in got] == \
        [None if v is None else [type(x) for x in v] for v in ref]
    assert dataclasses.asdict(dec.counters) == dataclasses.asdict(ref_dec.counters)
    assert ref_dec.counters.decoded > 50 and ref_dec.counters.wrong_length > 100
    assert ref_dec.counters.ignored > 100 and (ref_dec.counters.out_of_range > 100) == narrow
