"""Replay's batch path: a candump log parsed and decoded in numpy blocks, then the one pipeline.

``motoekf replay`` (offline/replay.py, one dispatch point) sends a candump log through
``read_candump_blocks`` (bus/candump_bulk.py) and ``BulkDecoder`` (bus/bulk_decoder.py), and the
decoded values of each frame, in file order, into ``AttitudePipeline.process_decoded``: the same
E2E checks, sample assembly, wheel speed and estimators as the live service. Other logs, standard
input and ``--frames-out`` take the streaming path (``read_log`` + ``AttitudePipeline.process``),
which is the reference: both give the same results, counters and CSV
(tests/offline/test_batch_replay.py).

Parsing and decoding are about a sixth of a replay's time; the rest is the sequential pipeline
in Python. Both filters' steps are already plain functions on flat state vectors that numba
compiles (attitude_ekf_step.py, attitude_bias_ekf_step.py; the tuning banks run them), and so
are the sample assembly (bus/sample_assembler.py: latest-value table, staleness rules, an action
table per frame ID) and both wheel-speed estimators (estimation/wheel_speed.py: tooth-edge
timing, front/rear selection and lock hand-over, standstill), which the live service runs as
Python through their holders. A compiled sequential kernel would need the same for the rest:
the standstill gyro bias, the input checks, both monitors, the frequency-separation baseline
and the status bits. Not done yet.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..attitude_pipeline import MAX_ABS_TIMESTAMP_S, AttitudePipeline, AttitudeResult
from ..bus.bulk_decoder import BulkDecoder
from ..bus.can_log import CANDUMP_SUFFIXES, STDIN, LogStats, read_log
from ..bus.candump_bulk import FrameBlock, read_candump_blocks


def batch_readable(path: str | Path) -> bool:
    """True for the logs the batch path reads: candump text, as ``read_log`` decides (not standard input)."""
    return str(path) != STDIN and Path(path).suffix.lower() in CANDUMP_SUFFIXES


def _timed_blocks(pipeline: AttitudePipeline, blocks: Iterator[FrameBlock]) -> Iterator[FrameBlock]:
    """The blocks less the frames whose timestamp ``AttitudePipeline.assemble`` refuses before decoding
    (beyond +-MAX_ABS_TIMESTAMP_S), counted in its BadTimestamps as there."""
    for block in blocks:
        t = block.t
        good = (t >= -MAX_ABS_TIMESTAMP_S) & (t <= MAX_ABS_TIMESTAMP_S)  # assemble's test, for a whole block
        if not good.all():
            pipeline.stats.bad_timestamps += int((~good).sum())
            block = block.select(good)
        yield block


def run_log_batch(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                  ids: frozenset[int] | None = None, strict: bool = False, channel: str | None = None
                  ) -> Iterator[AttitudeResult]:
    """Results of a candump log through the pipeline, parsed and decoded in blocks."""
    bulk = BulkDecoder(pipeline.decoder)
    process = pipeline.process_decoded
    e2e = pipeline.e2e is not None
    for block in _timed_blocks(pipeline, read_candump_blocks(path, stats, ids, strict, channel)):
        values = bulk.decode_block(block)
        if e2e:  # the E2E checks read the frame's bytes
            rows = zip(range(len(block)), block.t.tolist(), block.arb.tolist(), values, strict=True)
            for i, t, frame_id, v in rows:
                if v is not None:
                    result = process(t, frame_id, v, block.data(i))
                    if result is not None:
                        yield result
            continue
        for t, frame_id, v in zip(block.t.tolist(), block.arb.tolist(), values, strict=True):
            if v is not None:
                result = process(t, frame_id, v)
                if result is not None:
                    yield result


def decoded_frames(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                   keep_data: frozenset[int] = frozenset()) -> Iterator[tuple[float, int, bytes | None, Any]]:
    """(t, frame ID, data if the ID is in ``keep_data`` else None, ``decoder.decode``'s values or None) for every
    frame of a log, in order: the batch path for candump logs, else read_log + decode."""
    decoder = pipeline.decoder
    if not batch_readable(path):
        decode = decoder.decode
        for t, arb, data, ext in read_log(path, stats):
            yield t, arb, (data if arb in keep_data else None), decode(arb, data, ext)
        return
    bulk = BulkDecoder(decoder)
    for block in read_candump_blocks(path, stats):
        values = bulk.decode_block(block)
        arb = block.arb.tolist()
        for i, t in enumerate(block.t.tolist()):
            a = arb[i]
            yield t, a, (block.data(i) if a in keep_data else None), values[i]
