"""Replay's batch path: a candump log parsed and decoded in numpy blocks, then the one pipeline.

``motoekf replay`` (offline/replay.py, one dispatch point) sends a log file through ``log_blocks``
(candump text parsed in bulk, bus/candump_bulk.py; python-can's formats gathered into blocks) and
``BulkDecoder`` (bus/bulk_decoder.py), then the decoded values of each frame, in file order,
through the pipeline's step: the same E2E checks, sample assembly, wheel speed and estimators as
the live service. Standard input and ``--frames-out`` take the streaming path (``read_log`` +
``AttitudePipeline.process``), which is the reference: all give the same results, counters and CSV
(tests/offline/test_batch_replay.py).

Two engines step the decoded frames (``choose_engine``; ``motoekf replay --engine``):

- python (``run_log_batch``): each frame into ``AttitudePipeline.process_decoded``, which runs the
  pipeline's step functions (attitude_pipeline_step.py) as Python, as the live service does;
- numba (``run_log_kernel``, the ``fast`` extra): the same functions compiled into one kernel
  that steps a whole block of frames on the pipeline's state vectors (copied into arrays and back
  after each block, so the pipeline's counters and state are as after the Python engine). The
  E2E checks (``inputs.e2e``) read each frame's bytes: they run in Python before each block
  (``_e2e_codes``, after the same clock checks), the kernel gets their verdicts. Compiling the
  kernel takes about 20 s, once for this version: numba's on-disk cache keeps it
  (``replay_kernel_cache_location``), after which it loads in about 1 s. ``auto`` takes it where
  that pays (``auto_takes_kernel``: logs of KERNEL_MIN_BYTES_CACHED with the kernel in the cache,
  of KERNEL_MIN_BYTES_COLD without, which then compile it, saying so in one line on stderr, of
  KERNEL_MIN_BYTES_UNCACHED where no cache directory can be written); ``motoekf warm`` compiles
  it ahead.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .. import attitude_pipeline_step as step
from ..attitude_pipeline import MAX_ABS_TIMESTAMP_S, AttitudePipeline, AttitudeResult, result_of
from ..attitude_pipeline_step import (
    CLOCK_OUTLIER,
    CLOCK_STEP,
    E2E_DROPPED,
    E2E_LOST,
    P_BAD_TIMESTAMPS,
    RECORD_SIZE,
    RESULT_SIZE,
    X_PIPE,
    clock_check,
    forget_last_time,
)
from ..bus.bulk_decoder import BulkDecoder
from ..bus.can_log import CANDUMP_SUFFIXES, PYTHON_CAN_SUFFIXES, STDIN, LogStats, log_suffix, read_log
from ..bus.candump_bulk import FrameBlock, frames_to_blocks, read_candump_blocks
from ..bus.frame_keys import frame_key
from ..bus.sample_assembler import SAMPLE_SIZE
from ..exit_codes import EX_SOFTWARE, EX_UNAVAILABLE
from .jit_compiler import (
    compile_kernel,
    jit_functions,
    kernel_cache_location,
    kernel_in_cache,
    numba_missing_reason,
)


def batch_readable(path: str | Path) -> bool:
    """True for the logs the batch path reads: every log file ``read_log`` reads (not standard input, whose
    rows should come as its frames do)."""
    return str(path) != STDIN and log_suffix(path)[0] in CANDUMP_SUFFIXES | PYTHON_CAN_SUFFIXES


def log_blocks(path: str | Path, stats: LogStats | None = None, ids: frozenset[int] | None = None,
               strict: bool = False, channel: str | None = None) -> Iterator[FrameBlock]:
    """The frames of a log file in blocks: candump text parsed in bulk, the other formats (python-can's
    readers, through ``read_log``) gathered into blocks; the same frames, stats and errors as ``read_log``."""
    if Path(path).suffix.lower() in CANDUMP_SUFFIXES:
        return read_candump_blocks(path, stats, ids, strict, channel)
    return frames_to_blocks(read_log(path, stats, ids, strict, channel))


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


def _kernel_factory(njit: Callable[..., Any], prange: Callable[..., Any]) -> Callable[..., Any]:
    """The replay kernel: attitude_pipeline_step.frame_step over a block of decoded frames.

    The step's functions run only inside the kernel: numba builds them no CPython and no C wrapper (it
    would for each, and the first compile took about 20 % longer: 44 s against 36 s, same run)."""
    frame_step = jit_functions(lambda f: njit(f, no_cpython_wrapper=True, no_cfunc_wrapper=True),
                               step.KERNEL_FUNCTIONS)["frame_step"]

    def replay_block(st, prm, table, rows, t, values, codes, out, q, rec):  # pragma: no cover - compiled
        n = 0
        for i in range(t.shape[0]):
            r = rows[i]
            if r >= 0 and frame_step(st, prm, table[r], t[i], values[i], q, out[n], rec, codes[i]):
                n += 1
        return n

    return replay_block


def replay_kernel() -> Callable[..., Any] | None:
    """The compiled replay kernel, or None without numba (the ``fast`` extra)."""
    return compile_kernel("replay_block", _kernel_factory, cache_sources=step.KERNEL_FUNCTIONS)


def replay_kernel_cache_location() -> Path | None:
    """Where numba's cache keeps the replay kernel (created), or None (no numba, nowhere to write)."""
    return kernel_cache_location(_kernel_factory, step.KERNEL_FUNCTIONS)


def replay_kernel_cached() -> bool:
    """True when ``replay_kernel`` would load from numba's on-disk cache instead of compiling."""
    return kernel_in_cache("replay_block", _kernel_factory, step.KERNEL_FUNCTIONS)


ENGINES = ("auto", "numba", "python")
# auto's rule, from whole `motoekf replay` processes (bench/bench_replay.py, median of 3, the 2-core development
# machine when quiet): a frame costs about 19 us in Python and 2.3 us with the kernel (parse, decode, step and
# CSV), and the kernel's process about 0.9 s more to start (numba's import and registries, the kernel from its
# cache), so it is faster from about 2 minutes of log at 100 Hz (2.5 MB of candump text at 23 kB a second; 2.7
# MB measured under load). Compiling it takes about 16 s (30-40 s on a loaded machine), once for this version
# (numba's cache, ``replay_kernel_cache_location``): the first log of KERNEL_MIN_BYTES_COLD (about 4 1/2
# minutes), where each later replay of such a log saves about 3 s, compiles it. A 30-minute log's first
# replay, compiling, costs about what Python's does (19.6 against 18.0 s CPU), each later one 3.6 s.
KERNEL_MIN_BYTES_CACHED = 3_000_000
KERNEL_MIN_BYTES_COLD = 6_000_000
# no cache directory that can be written: every process compiles it, so only a log whose own replay saves about
# the compile (17 us a frame against 16 s quiet, 24 us against 31 s loaded: 40-60 MB, 30-45 minutes)
KERNEL_MIN_BYTES_UNCACHED = 50_000_000
KERNEL_COMPILE_S = 20  # about, for the line that says it compiles


class EngineError(ValueError):
    """``--engine numba`` asked for where the compiled kernel cannot run (the message says why, in one line)."""

    def __init__(self, message: str, exit_code: int = EX_UNAVAILABLE) -> None:
        super().__init__(message)
        self.exit_code = exit_code  # EX_UNAVAILABLE (no numba), EX_SOFTWARE (it failed to build)


_built: list[str] = []


def kernel_failure() -> str:
    """'' once the compiled kernel runs in this process (compiled, or loaded from the cache, on empty input),
    else why not in one line."""
    if not _built:
        try:
            kernel = replay_kernel()
            if kernel is None:
                _built.append(numba_missing_reason())
            else:
                e = np.zeros(0)
                kernel(tuple(e for _ in range(step.STATE_VECTORS)), tuple(e for _ in range(step.STATE_VECTORS)),
                       np.zeros((0, 1)), np.zeros(0, np.int64), e, np.zeros((0, 1)), np.zeros(0, np.int64),
                       np.zeros((0, RESULT_SIZE)), np.zeros(SAMPLE_SIZE), np.zeros(RECORD_SIZE))
                _built.append("")
        except Exception as exc:  # noqa: BLE001 - numba's errors are many; any means no kernel
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            _built.append(f"the compiled kernel failed to build ({type(exc).__name__}: {first})")
    return _built[0]


def kernel_ready() -> bool:
    """True when the kernel runs in this process already or loads from the cache (no compiling)."""
    return (bool(_built) and not _built[0]) or replay_kernel_cached()


def build_kernel() -> str:
    """``kernel_failure()``, saying first in one line on stderr when that compiles the kernel (numba there, the
    kernel neither in this process nor in the cache)."""
    if not _built and not numba_missing_reason() and not replay_kernel_cached():
        where = replay_kernel_cache_location()
        kept = f"cached in {where}" if where else "no cache directory to keep it in: set MOTOEKF_CACHE_DIR"
        print(f"motoekf: compiling the replay kernel once for this version (about {KERNEL_COMPILE_S} s; {kept})",
              file=sys.stderr, flush=True)
    return kernel_failure()


def auto_takes_kernel(size: int) -> bool:
    """True when ``--engine auto`` steps a log of ``size`` bytes with the kernel (numba there): KERNEL_MIN_BYTES_*."""
    if size < KERNEL_MIN_BYTES_CACHED:
        return False
    if size >= KERNEL_MIN_BYTES_UNCACHED or kernel_ready():
        return True
    return size >= KERNEL_MIN_BYTES_COLD and replay_kernel_cache_location() is not None


def choose_engine(path: str | Path, engine: str = "auto") -> tuple[str, str]:
    """("numba" (``run_log_kernel``) or "python" (``run_log_batch``), a note or '') for a log file.

    auto: numba when it is installed and the log is large enough (``auto_takes_kernel``), the kernel compiled
    first if need be (``build_kernel``); the note says why not when it failed to build. numba: EngineError
    (exit 69 without numba, 70 when the kernel fails to build).
    """
    if engine == "python":
        return "python", ""
    if engine == "numba":
        if numba_missing_reason():
            raise EngineError(f"--engine numba: {numba_missing_reason()}")
        if build_kernel():
            raise EngineError(f"--engine numba: {kernel_failure()}", EX_SOFTWARE)
        return "numba", ""
    if numba_missing_reason():
        return "python", ""
    try:
        size = Path(path).stat().st_size
    except OSError:
        return "python", ""  # the reader reports it
    if not auto_takes_kernel(size):
        return "python", ""
    if build_kernel():
        return "python", f"{kernel_failure()}: replayed in Python"
    return "numba", ""


def _e2e_codes(pipeline: AttitudePipeline, block: FrameBlock, rows: np.ndarray, clock: list[float]) -> np.ndarray:
    """The E2E verdict (attitude_pipeline_step's E2E_* bits) of each frame the kernel steps, in frame order, as
    the pipeline's frame entry works it out (after the same clock check, on ``clock``: a copy of the pipeline's
    state vector, carried from block to block, for its newest frame time)."""
    e2e = pipeline.e2e
    assert e2e is not None
    check, sample_ok, trigger = e2e.check, e2e.sample_ok, pipeline.assembler.trigger_id
    codes = np.zeros(len(block), dtype=np.int64)
    t, key = block.t.tolist(), block.keys().tolist()
    for i in np.flatnonzero(rows >= 0).tolist():
        verdict = clock_check(clock, t[i])
        if verdict == CLOCK_OUTLIER:  # the kernel drops it before its E2E checks
            continue
        if verdict == CLOCK_STEP:  # the kernel restarts the pipeline here: the E2E history goes too
            e2e.reset()
            forget_last_time(clock)
        code = 0 if check(key[i], block.data(i)) else E2E_DROPPED
        if key[i] == trigger and not sample_ok():
            code |= E2E_LOST
        codes[i] = code
    return codes


def run_log_kernel(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                   ids: frozenset[int] | None = None, strict: bool = False, channel: str | None = None
                   ) -> Iterator[AttitudeResult]:
    """``run_log_batch`` with the pipeline's step compiled (numba): the same results, counters and final state.

    The pipeline's state vectors are copied into arrays for the kernel and back after every block.
    """
    if kernel_failure():
        raise EngineError(kernel_failure(), EX_UNAVAILABLE if numba_missing_reason() else EX_SOFTWARE)
    kernel = replay_kernel()
    bulk = BulkDecoder(pipeline.decoder)
    frame_ids, table = pipeline.assembler.action_ids, pipeline.assembler.action_rows  # by frame key
    order = np.argsort(np.array(frame_ids, dtype=np.int64))
    sorted_ids = np.array(frame_ids, dtype=np.int64)[order]
    table = np.array(table, dtype=float).reshape(len(frame_ids), -1)
    width = max([len(pipeline.decoder.keys(i)) for i in pipeline.decoder.frame_ids] + [1])
    lists = pipeline.state_vectors
    st = tuple(np.array(v, dtype=float) for v in lists)
    prm = tuple(np.array(v, dtype=float) for v in pipeline.constant_vectors)
    q = np.zeros(SAMPLE_SIZE)
    rec = np.zeros(RECORD_SIZE)
    clock = list(pipeline.state_vectors[X_PIPE]) if pipeline.e2e is not None else None
    try:
        for block in _timed_blocks(pipeline, log_blocks(path, stats, ids, strict, channel)):
            st[X_PIPE][P_BAD_TIMESTAMPS] = pipeline.stats.bad_timestamps  # _timed_blocks counts in the list
            decoded, values = bulk.decode_block_array(block, width)
            key = block.keys()
            pos = np.minimum(np.searchsorted(sorted_ids, key), len(sorted_ids) - 1)
            rows = np.where(decoded & (sorted_ids[pos] == key), order[pos], -1)
            codes = np.zeros(len(block), dtype=np.int64) if clock is None else _e2e_codes(pipeline, block, rows, clock)
            out = np.empty((len(block), RESULT_SIZE))
            n = kernel(st, prm, table, rows, block.t, values, codes, out, q, rec)
            for v, a in zip(lists, st, strict=True):
                v[:] = a.tolist()
            yield from map(result_of, out[:n].tolist())
    finally:
        for v, a in zip(lists, st, strict=True):
            v[:] = a.tolist()


def run_log_batch(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                  ids: frozenset[int] | None = None, strict: bool = False, channel: str | None = None
                  ) -> Iterator[AttitudeResult]:
    """Results of a log file through the pipeline, read and decoded in blocks, stepped in Python."""
    bulk = BulkDecoder(pipeline.decoder)
    process = pipeline.process_decoded
    e2e = pipeline.e2e is not None
    for block in _timed_blocks(pipeline, log_blocks(path, stats, ids, strict, channel)):
        values = bulk.decode_block(block)
        keys = block.keys().tolist()
        if e2e:  # the E2E checks read the frame's bytes
            rows = zip(range(len(block)), block.t.tolist(), keys, values, strict=True)
            for i, t, frame_id, v in rows:
                if v is not None:
                    result = process(t, frame_id, v, block.data(i))
                    if result is not None:
                        yield result
            continue
        for t, frame_id, v in zip(block.t.tolist(), keys, values, strict=True):
            if v is not None:
                result = process(t, frame_id, v)
                if result is not None:
                    yield result


def decoded_frames(pipeline: AttitudePipeline, path: str | Path, stats: LogStats | None = None,
                   keep_data: frozenset[int] = frozenset()) -> Iterator[tuple[float, int, bytes | None, Any]]:
    """(t, frame key, data if the key is in ``keep_data`` else None, ``decoder.decode``'s values or None) for every
    frame of a log, in order: read and decoded in blocks for log files, else (standard input) read_log + decode.
    The frame key (bus/frame_keys.py) is the ID, | EXTENDED_FLAG for an extended one."""
    decoder = pipeline.decoder
    if not batch_readable(path):
        decode = decoder.decode
        for t, arb, data, ext in read_log(path, stats):
            key = frame_key(arb, ext)
            yield t, key, (data if key in keep_data else None), decode(key, data)
        return
    bulk = BulkDecoder(decoder)
    for block in log_blocks(path, stats):
        values = bulk.decode_block(block)
        keys = block.keys().tolist()
        for i, t in enumerate(block.t.tolist()):
            a = keys[i]
            yield t, a, (block.data(i) if a in keep_data else None), values[i]
