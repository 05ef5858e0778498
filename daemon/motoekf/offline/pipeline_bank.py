"""A bank of M whole pipelines over the same decoded frames: one per default-filter parameter set.

``motoekf tune --model extended`` scores each candidate by what a user reads from it: the roll, its
standard deviation and the Valid bit. Valid comes from the innovation and correction monitors, the
std gate and the settling rules around the filter, so every member runs the pipeline's whole frame
step (``attitude_pipeline_step.frame_step``: assembly, input checks, both filters, both monitors,
status bits), the very function the live service and ``motoekf replay`` run; the members differ in
the default filter's constants alone (``estimator.extended``). A member is therefore exactly a
replay of the log with ``config`` and its parameters (tests/offline/test_bias_tuning.py).

The log is read, decoded and E2E-checked once (``decode_log``; as replay's compiled engine does,
offline/batch_replay.py): those steps do not depend on the filter's constants. Then the frames go
through the members chunk by chunk: compiled with numba (``motoekf[fast]``), members on the kernel
threads (``jit_compiler.set_kernel_threads``), or as Python, member after member.
Units: s, rad (the results' R_* layout of attitude_pipeline_step).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import attitude_pipeline_step as step
from ..attitude_pipeline import AttitudePipeline
from ..attitude_pipeline_step import RECORD_SIZE, RESULT_SIZE, STATE_VECTORS
from ..bus.bulk_decoder import BulkDecoder
from ..bus.can_log import LogStats
from ..bus.sample_assembler import ROW_TRIGGER, SAMPLE_SIZE
from ..estimation.attitude_bias_ekf import BiasEkfParams
from .batch_replay import _e2e_codes, _timed_blocks, log_blocks
from .jit_compiler import compile_kernel, jit_functions, kernel_in_cache, numba_missing_reason

ChunkCallback = Callable[[int, np.ndarray], None]
# below this many member-samples the Python step beats loading (~2-9 s) or compiling (~60 s) the kernel
# (Python: ~225 us per member-sample, compiled ~5-9 us; 2-core machine under load)
COMPILE_MIN_WORK_CACHED = 40_000
COMPILE_MIN_WORK_COLD = 300_000


@dataclass(frozen=True)
class DecodedLog:
    """The frames of one log the pipeline steps on (decoded values), with their E2E verdicts.

    ``rows[i]``: the frame's row of the assembler's action table ``table``; ``values[i]``: its decoded
    values (padded); ``codes[i]``: its E2E_* verdict bits (0 without inputs.e2e); ``t[i]``: host time, s.
    """

    table: np.ndarray  # (K, W) float
    rows: np.ndarray  # (F,) int64
    t: np.ndarray  # (F,) s
    values: np.ndarray  # (F, V) float
    codes: np.ndarray  # (F,) int64
    samples: int  # trigger frames: at most one result each

    @property
    def frames(self) -> int:
        return len(self.t)


def _frame_rows(pipeline: AttitudePipeline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sorted frame keys, their order in the action table, the table as an array) of the pipeline's assembler."""
    ids = np.array(pipeline.assembler.action_ids, dtype=np.int64)
    order = np.argsort(ids)
    table = np.array(pipeline.assembler.action_rows, dtype=float).reshape(len(ids), -1)
    return ids[order], order, table


def decode_log(config: Any, path: str | Path, stats: LogStats | None = None) -> DecodedLog:
    """Every frame of a log file the pipeline would step on, decoded, with its E2E verdict (a fresh pipeline of
    ``config`` reads it: the same frames, times and verdicts as ``batch_replay.run_log_kernel``)."""
    pipeline = AttitudePipeline(config)
    bulk = BulkDecoder(pipeline.decoder)
    sorted_ids, order, table = _frame_rows(pipeline)
    width = max([len(pipeline.decoder.keys(i)) for i in pipeline.decoder.frame_ids] + [1])
    clock = list(pipeline.state_vectors[step.X_PIPE]) if pipeline.e2e is not None else None
    parts: list[tuple[np.ndarray, ...]] = []
    for block in _timed_blocks(pipeline, log_blocks(path, stats)):
        decoded, values = bulk.decode_block_array(block, width)
        key = block.keys()
        pos = np.minimum(np.searchsorted(sorted_ids, key), len(sorted_ids) - 1)
        rows = np.where(decoded & (sorted_ids[pos] == key), order[pos], -1)
        codes = np.zeros(len(block), dtype=np.int64) if clock is None else _e2e_codes(pipeline, block, rows, clock)
        keep = rows >= 0
        parts.append((rows[keep], block.t[keep], values[keep], codes[keep]))
    if not parts:
        parts.append((np.zeros(0, np.int64), np.zeros(0), np.zeros((0, width)), np.zeros(0, np.int64)))
    rows, t, values, codes = (np.concatenate([p[k] for p in parts]) for k in range(4))
    samples = int(np.count_nonzero(table[rows, ROW_TRIGGER] != 0.0)) if len(rows) else 0
    return DecodedLog(table, rows.astype(np.int64), t, np.ascontiguousarray(values), codes.astype(np.int64), samples)


def make_pipeline_bank_kernel(frame_step: Callable[..., bool], prange: Callable[..., Any]) -> Callable[..., None]:
    """The bank kernel over ``frame_step`` (plain, or compiled by ``jit_functions``).

    ``pipeline_bank_chunk(states, constants, table, rows, t, values, codes, out, q, rec, counts)`` steps every
    member j (``prange``) through the frames, on its own state vectors ``states[j]`` with its constants
    ``constants[j]`` (attitude_pipeline_step's tuples), writing its n-th result of the chunk to ``out[j][n]``
    and the number of results to ``counts[j]``; ``out[j]`` has a row more than the chunk's results (every
    frame names the next row). Indexing is ``a[i][k]`` throughout so that the same source runs
    on numpy arrays (compiled) and on nested lists (Python).
    """

    def pipeline_bank_chunk(states, constants, table, rows, t, values, codes, out, q, rec, counts):
        for j in prange(len(states)):
            st, prm, qj, rj, oj = states[j], constants[j], q[j], rec[j], out[j]
            n = 0
            for i in range(len(t)):
                if frame_step(st, prm, table[rows[i]], t[i], values[i], qj, oj[n], rj, codes[i]):
                    n += 1
            counts[j] = n

    return pipeline_bank_chunk


def _factory(njit: Callable[..., Any], prange: Callable[..., Any]) -> Callable[..., None]:
    return make_pipeline_bank_kernel(jit_functions(njit, step.KERNEL_FUNCTIONS)["frame_step"], prange)


def _compiled_kernel() -> Callable[..., None] | None:
    return compile_kernel("pipeline_bank", _factory, parallel=True, cache_sources=step.KERNEL_FUNCTIONS)


_python_kernel = make_pipeline_bank_kernel(step.frame_step, range)


def compile_pays(member_samples: int) -> bool:
    """True when the compiled kernel is worth it for this much work (members x samples): numba installed and
    the work larger than what loading it from the cache (or compiling it) costs."""
    if numba_missing_reason():
        return False
    cached = kernel_in_cache("pipeline_bank", _factory, step.KERNEL_FUNCTIONS)
    return member_samples >= (COMPILE_MIN_WORK_CACHED if cached else COMPILE_MIN_WORK_COLD)


class PipelineBank:
    """M pipelines of ``config``, member j with the default filter's parameters ``params[j]``.

    ``compiled``: True needs numba, False runs the step as Python, None (default) compiles when numba is
    installed. ``run`` steps them through a log; a second ``run`` goes on from where the first left them
    (as the live pipeline would with the frames of one log after the other's).
    """

    def __init__(self, config: Any, params: Sequence[BiasEkfParams], compiled: bool | None = None) -> None:
        if not params:
            raise ValueError("a bank needs at least one parameter set")
        if compiled and numba_missing_reason():
            raise RuntimeError(numba_missing_reason())
        self.size = len(params)
        self._kernel = _compiled_kernel() if compiled is None or compiled else None
        self.compiled = self._kernel is not None
        pipelines = [AttitudePipeline(dataclasses.replace(config, bias_ekf=p)) for p in params]
        self.states, self.constants = (self._members([getattr(p, name) for p in pipelines])
                                       for name in ("state_vectors", "constant_vectors"))

    def _members(self, vectors: list[tuple[Sequence[float], ...]]) -> Any:
        """The members' tuples of vectors as the kernel takes them: a numba typed list of tuples of row views
        of one (M, len) array per vector (compiled), or a list of tuples of lists (Python). The state stays in
        them from one ``run`` to the next."""
        if self._kernel is None:
            return [tuple(list(v) for v in member) for member in vectors]
        from numba.typed import List

        arrays = [np.array([member[k] for member in vectors], dtype=float).reshape(self.size, len(vectors[0][k]))
                  for k in range(STATE_VECTORS)]
        return List([tuple(a[j] for a in arrays) for j in range(self.size)])

    def run(self, log: DecodedLog, on_chunk: ChunkCallback, chunk: int = 2048) -> int:
        """Step every member through the log's frames; ``on_chunk(first, results)`` gets each chunk's results
        as (M, n, RESULT_SIZE) (``first``: the index of its first result in the run). Returns the results per
        member (the same for every member: the samples do not depend on the filter's constants)."""
        states, constants = self.states, self.constants
        python = self._kernel is None
        table = log.table.tolist() if python else log.table
        q = [[0.0] * SAMPLE_SIZE for _ in range(self.size)] if python else np.zeros((self.size, SAMPLE_SIZE))
        rec = [[0.0] * RECORD_SIZE for _ in range(self.size)] if python else np.zeros((self.size, RECORD_SIZE))
        counts = [0] * self.size if python else np.zeros(self.size, dtype=np.int64)
        done = 0
        for start in range(0, log.frames, chunk):
            sl = slice(start, min(log.frames, start + chunk))
            rows, t, values, codes = log.rows[sl], log.t[sl], log.values[sl], log.codes[sl]
            # a result per trigger frame at most, and a spare row: the kernel names out[j][n] at every frame
            n_out = int(np.count_nonzero(log.table[rows, ROW_TRIGGER] != 0.0)) + 1
            if python:
                out: Any = [[[0.0] * RESULT_SIZE for _ in range(n_out)] for _ in range(self.size)]
                _python_kernel(states, constants, table, rows.tolist(), t.tolist(), values.tolist(), codes.tolist(),
                               out, q, rec, counts)
            else:
                out = np.empty((self.size, n_out, RESULT_SIZE))
                with warnings.catch_warnings():  # numba's prange index is unsigned, the typed list's signed
                    warnings.filterwarnings("ignore", message="unsafe cast from uint64 to int64")
                    self._kernel(states, constants, table, rows, t, values, codes, out, q, rec, counts)
            n = int(counts[0])
            if any(int(c) != n for c in counts):  # pragma: no cover - the samples do not depend on the constants
                raise RuntimeError("the bank's members gave different numbers of results")
            on_chunk(done, np.asarray(out, dtype=float).reshape(self.size, -1, RESULT_SIZE)[:, :n])
            done += n
        return done
