"""Replay's batch path: a candump log parsed and decoded in numpy blocks, then the one pipeline.

``replay_results`` is the one dispatch point of ``motoekf replay``: a candump ``-L`` log goes
through ``read_candump_blocks`` (bus/candump_bulk.py) and ``BulkDecoder`` (bus/bulk_decoder.py),
and the decoded values of each frame, in file order, into ``AttitudePipeline.process_decoded``:
the same sample assembly, wheel speed and estimators as the live service. Any other log, or
``batch=False``, takes the streaming path (``read_log`` + ``AttitudePipeline.process``), which
is the reference: both give the same results, counters and CSV (tests/offline/test_batch_replay.py).

Parsing and decoding are about a third of a replay's time; the rest is the sequential pipeline
in Python. A compiled sequential kernel for that rest would need, as plain float functions that
numba can type (as attitude_ekf_step.py is for the filter): the sample assembler's latest-value
table and staleness rules, both wheel-speed estimators (tooth-edge timing, front/rear selection
and lock hand-over, standstill), the standstill gyro bias, the frequency-separation baseline,
the status bits and the result record, with their state in arrays instead of objects; and it
would be a second definition of all of them unless the live service ran the same functions.
It is not done here: the estimator is being extended (a default filter with bias states), and
those objects are the single definition for now.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..attitude_pipeline import AttitudePipeline, AttitudeResult
from ..bus.bulk_decoder import BulkDecoder
from ..bus.can_log import LogStats, read_log
from ..bus.candump_bulk import read_candump_blocks
from ..bus.frame_decoder import FrameDecoder


def batch_readable(path: str | Path) -> bool:
    """True for the logs the batch path reads (candump -L ``.log``, as ``read_log`` decides)."""
    return Path(path).suffix.lower() == ".log"


def run_log_batch(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                  ids: frozenset[int] | None = None, strict: bool = False) -> Iterator[AttitudeResult]:
    """Results of a candump log through the pipeline, parsed and decoded in blocks."""
    bulk = BulkDecoder(pipeline.decoder)
    process = pipeline.process_decoded
    for block in read_candump_blocks(path, stats, ids, strict):
        for t, frame_id, values in zip(block.t.tolist(), block.arb.tolist(), bulk.decode_block(block),
                                       strict=True):
            if values is not None:
                result = process(t, frame_id, values)
                if result is not None:
                    yield result


def decoded_frames(decoder: FrameDecoder, path: str | Path, stats: LogStats | None = None,
                   keep_data: frozenset[int] = frozenset()) -> Iterator[tuple[float, int, bytes | None, Any]]:
    """(t, frame ID, data if the ID is in ``keep_data`` else None, ``decoder.decode``'s values or None) for every
    frame of a log, in order: the batch path for candump logs, else read_log + decode."""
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


def replay_results(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                   ids: frozenset[int] | None = None, strict: bool = False, batch: bool = True
                   ) -> Iterator[AttitudeResult]:
    """Results of a log through the pipeline: the batch path where it applies, else streaming."""
    if batch and batch_readable(path):
        return run_log_batch(pipeline, path, stats, ids, strict)
    process = pipeline.process
    return (r for r in (process(t, arb, data, ext) for t, arb, data, ext in read_log(path, stats, ids, strict))
            if r is not None)
