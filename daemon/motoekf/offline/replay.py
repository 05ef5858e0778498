"""Offline driver: a recorded log through the same pipeline as the live service.

``motoekf replay LOG... [--out FILE.csv | --out-dir DIR] [--truth TRUTH.csv] [--frames-out FILE]``:
one CSV row per estimator step; with a truth file, RMSE / max error / ESR of roll and pitch
for the EKF and the frequency-separation baseline, side by side; with ``--frames-out``, the
log's frames with our attitude and diagnostics frames merged in, in any python-can format.
Streams: memory stays constant whatever the log's length.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np

from ..attitude_pipeline import VALID, AttitudePipeline, AttitudeResult
from ..bus.attitude_frames import AttitudeFrameEncoder, DiagnosticsFrameEncoder
from ..bus.can_log import (
    CANDUMP_SUFFIXES,
    STDIN,
    ExactASCWriter,
    Frame,
    LogError,
    LogFormatError,
    LogStats,
    read_log,
)
from ..config import DEFAULT_CONFIG, Config, ConfigError, load_config
from ..config.command_files import OutputError, OutputFile, check_outputs, input_problem
from ..estimation.attitude_result import DEGRADED, INPUT_REJECTED
from ..exit_codes import EX_CONFIG, EX_DATAERR, EX_IOERR, EX_SOFTWARE, EX_UNAVAILABLE, EX_USAGE
from .accuracy import Accuracy, AccuracySums, TimeMatcher, iter_csv_rows
from .batch_replay import (
    ENGINES,
    KERNEL_COMPILE_S,
    KERNEL_MIN_BYTES_CACHED,
    KERNEL_MIN_BYTES_COLD,
    EngineError,
    batch_readable,
    choose_engine,
    kernel_failure,
    replay_kernel_cache_location,
    replay_kernel_cached,
    run_log_batch,
    run_log_kernel,
)
from .jit_compiler import numba_missing_reason
from .progress_bar import ProgressBar
from .smoother import SMOOTH_COLUMNS

CSV_HEADER = (
    "t,roll_deg,pitch_deg,roll_std_deg,pitch_std_deg,speed_mps,accel_mps2,status,baseline_roll_deg,nis,"
    "innov_ax_mps2,innov_ay_mps2,innov_az_mps2,paper_roll_deg,paper_pitch_deg,"
    "bias_x_dps,bias_y_dps,bias_z_dps,checks"
)
_DEG = 180.0 / math.pi
FRAME_SUFFIXES = (".log", ".blf", ".asc", ".mf4", ".trc", ".csv", ".db")


class ReplayError(Exception):
    """A replay that cannot be done or gave nothing: one line for stderr and a sysexits code."""

    def __init__(self, message: str, exit_code: int = EX_DATAERR) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def run_frames(pipeline: AttitudePipeline, frames: Iterable[Frame]) -> Iterator[AttitudeResult]:
    """Feed frames to the pipeline; yield each estimator result."""
    process = pipeline.process
    for t, arb, data, ext in frames:
        result = process(t, arb, data, ext)
        if result is not None:
            yield result


# one CSV row's formats, column for column as CSV_HEADER (fixed precision so replays compare byte for byte)
_ROW_FORMAT = "%.6f,%.6f,%.6f,%.6f,%.6f,%.4f,%.4f,%d,%.6f,%.4f,%.4f,%.4f,%.4f,%.6f,%.6f,%.5f,%.5f,%.5f,%d\n"


def format_row(r: AttitudeResult) -> str:
    """One CSV row (degrees, m/s, m/s^2), fixed precision so replays compare byte for byte."""
    e, b = r.innovation, r.gyro_bias
    return _ROW_FORMAT % (
        r.t, r.roll * _DEG, r.pitch * _DEG, r.roll_std * _DEG, r.pitch_std * _DEG, r.speed, r.accel, r.status,
        r.baseline_roll * _DEG, r.nis, e[0], e[1], e[2], r.paper_roll * _DEG, r.paper_pitch * _DEG,
        b[0] * _DEG, b[1] * _DEG, b[2] * _DEG, r.checks,
    )


def write_results(results: Iterable[AttitudeResult], out: TextIO) -> int:
    """Header and one row per result, written in blocks; returns the number of rows."""
    out.write(CSV_HEADER + "\n")
    n = 0
    rows = []
    for r in results:
        rows.append(format_row(r))
        n += 1
        if len(rows) >= 4096:
            out.write("".join(rows))
            rows.clear()
    out.write("".join(rows))
    return n


class TruthComparison:
    """Streaming accuracy of the estimates against a truth CSV (degrees; joined on t within 1 ms).

    Rows: the filter that drives the outputs (``output``), the paper's EKF (``paper``), the
    frequency-separation baseline (roll only); and for the output how far its Valid bit and its
    standard deviation can be trusted: the share of valid samples, the seconds flagged valid
    while |roll error| > 5 deg, the largest |roll error| while valid, the share of valid samples
    within 3 sigma; the same seconds and largest error for pitch (``valid_wrong_pitch_s``,
    ``max_valid_pitch_error_deg``). The first ``skip_s`` seconds after the first estimate are left out.
    """

    WRONG_DEG = 5.0  # an output flagged valid but further than this from the truth is valid while wrong
    MAX_INTERVAL_S = 0.1  # a sample stands for the time since the one before, at most this (a gap is no time)

    def __init__(self, truth_path: str | Path, skip_s: float = 0.0, sample_s: float = 0.01,
                 model: str = "extended") -> None:
        self.path = truth_path
        self.model = model
        header, rows = iter_csv_rows(truth_path, ("t", "roll_deg", "pitch_deg"))
        self._roll_i, self._pitch_i = header.index("roll_deg"), header.index("pitch_deg")
        self.matcher = TimeMatcher(truth_path, rows, header.index("t"))
        self.skip_s = skip_s
        self.sample_s = sample_s
        self._start: float | None = None
        self.sums = {k: AccuracySums() for k in ("output_roll", "output_pitch", "paper_roll", "paper_pitch",
                                                  "baseline_roll")}
        self.n = self.valid = self.within_3sigma = 0
        self.valid_wrong_s = self.valid_wrong_pitch_s = 0.0  # each sample counts for its interval (any rate)
        self.max_valid_error = self.max_valid_pitch_error = 0.0
        self._prev_t: float | None = None

    def add(self, t: float, roll_deg: float, pitch_deg: float, baseline_roll_deg: float,
            paper_roll_deg: float = math.nan, paper_pitch_deg: float = math.nan, status: int = 0,
            roll_std_deg: float = math.nan) -> None:
        if self._start is None:
            self._start = t
        dt = self.sample_s if self._prev_t is None else min(max(t - self._prev_t, 0.0), self.MAX_INTERVAL_S)
        self._prev_t = t
        if t < self._start + self.skip_s:
            return
        ref = self.matcher.match(t)
        if ref is None:
            return
        s = self.sums
        roll_ref, pitch_ref = ref[self._roll_i], ref[self._pitch_i]
        s["output_roll"].add(roll_deg, roll_ref)
        s["output_pitch"].add(pitch_deg, pitch_ref)
        s["paper_roll"].add(paper_roll_deg, roll_ref)
        s["paper_pitch"].add(paper_pitch_deg, pitch_ref)
        s["baseline_roll"].add(baseline_roll_deg, roll_ref)
        self.n += 1
        if status & VALID:
            err = abs(roll_deg - roll_ref)
            self.valid += 1
            self.valid_wrong_s += dt if err > self.WRONG_DEG else 0.0
            self.within_3sigma += err <= 3.0 * roll_std_deg
            if err > self.max_valid_error:
                self.max_valid_error = err
            err = abs(pitch_deg - pitch_ref)
            self.valid_wrong_pitch_s += dt if err > self.WRONG_DEG else 0.0
            if err > self.max_valid_pitch_error:
                self.max_valid_pitch_error = err

    def add_result(self, r: AttitudeResult) -> None:
        self.add(r.t, r.roll * _DEG, r.pitch * _DEG, r.baseline_roll * _DEG, r.paper_roll * _DEG,
                 r.paper_pitch * _DEG, r.status, r.roll_std * _DEG)

    def result(self) -> dict[str, Any]:
        """The accuracy table's values; ValueError if no truth sample matched."""
        if self.matcher.prev is None and self.matcher.next is None or self.sums["output_roll"].n == 0:
            raise ValueError(f"{self.path}: no truth sample matches the log's times (within 1 ms)")
        out: dict[str, Any] = {k: v.result() for k, v in self.sums.items()}
        out["model"] = self.model
        out["valid_pct"] = 100.0 * self.valid / max(self.n, 1)
        out["valid_wrong_s"] = self.valid_wrong_s
        out["max_valid_error_deg"] = self.max_valid_error
        out["valid_wrong_pitch_s"] = self.valid_wrong_pitch_s
        out["max_valid_pitch_error_deg"] = self.max_valid_pitch_error
        out["within_3sigma_pct"] = 100.0 * self.within_3sigma / max(self.valid, 1)
        return out


def compare_with_truth(
    estimate: dict[str, np.ndarray], truth_path: str | Path, skip_s: float = 0.0, model: str = "extended"
) -> dict[str, Any]:
    """``TruthComparison`` of result columns (``results_to_columns``, degrees) against a truth CSV."""
    comparison = TruthComparison(truth_path, skip_s, model=model)
    keys = ("t", "roll_deg", "pitch_deg", "baseline_roll_deg", "paper_roll_deg", "paper_pitch_deg", "status",
            "roll_std_deg")
    for row in zip(*(estimate[k] for k in keys), strict=True):
        comparison.add(*(float(v) for v in row[:6]), int(row[6]), float(row[7]))
    return comparison.result()


def format_accuracy_table(acc: dict[str, Any]) -> str:
    """The accuracy table: the output filter, the paper's EKF and the baseline side by side, then validity."""
    model = acc.get("model", "extended")
    lines = [
        f"{'':26}{'roll RMSE':>10}{'roll max':>10}{'roll ESR':>10}   {'pitch RMSE':>10}{'pitch max':>10}",
        f"{'':26}{'[deg]':>10}{'[deg]':>10}{'[%]':>10}   {'[deg]':>10}{'[deg]':>10}",
    ]
    rows = [("paper", "EKF (the paper's)")] if model == "paper" else [
        ("output", "EKF (motoekf default)"), ("paper", "EKF (the paper's)")]
    for key, label in rows:
        e = acc["output_roll" if key == "output" or model == "paper" else "paper_roll"]
        p = acc["output_pitch" if key == "output" or model == "paper" else "paper_pitch"]
        lines.append(f"{label:26}{e.rmse_deg:10.3f}{e.max_abs_deg:10.3f}{e.esr_pct:10.3f}   "
                     f"{p.rmse_deg:10.3f}{p.max_abs_deg:10.3f}")
    b = acc["baseline_roll"]
    lines.append(f"{'frequency separation':26}{b.rmse_deg:10.3f}{b.max_abs_deg:10.3f}{b.esr_pct:10.3f}   "
                 f"{'-':>10}{'-':>10}")
    lines.append(f"({acc['output_roll'].n} samples) output valid {acc['valid_pct']:.1f} %, valid while |roll error| "
                 f"> 5 deg {acc['valid_wrong_s']:.2f} s, max |roll error| while valid "
                 f"{acc['max_valid_error_deg']:.2f} deg, within 3 sigma {acc['within_3sigma_pct']:.1f} %")
    return "\n".join(lines)


def results_to_columns(results: list[AttitudeResult]) -> dict[str, np.ndarray]:
    return {
        "t": np.array([r.t for r in results]),
        "roll_deg": np.degrees([r.roll for r in results]),
        "pitch_deg": np.degrees([r.pitch for r in results]),
        "roll_std_deg": np.degrees([r.roll_std for r in results]),
        "baseline_roll_deg": np.degrees([r.baseline_roll for r in results]),
        "paper_roll_deg": np.degrees([r.paper_roll for r in results]),
        "paper_pitch_deg": np.degrees([r.paper_pitch for r in results]),
        "status": np.array([r.status for r in results]),
    }


def _check_mf4(path: str | Path, what: str) -> None:
    if Path(path).suffix.lower() == ".mf4":
        import importlib.util

        if importlib.util.find_spec("asammdf") is None:
            raise ReplayError(f"{path}: {what} MF4 needs asammdf: install motoekf[mf4]", EX_UNAVAILABLE)


class FrameRecorder:
    """The log's frames with ours merged in, in time order, written by python-can's writer for the file's
    extension: the attitude frame after each trigger frame (at its time), the diagnostics frame
    every diagnostics period from the first frame, as the live service sends them."""

    def __init__(self, path: str | Path, config: Config, pipeline: AttitudePipeline) -> None:
        suffix = Path(path).suffix.lower()
        if suffix not in FRAME_SUFFIXES:
            raise ReplayError(f"{path}: --frames-out writes {', '.join(FRAME_SUFFIXES)}, not {suffix or 'no suffix'!r}",
                              EX_USAGE)
        _check_mf4(path, "writing")
        self.attitude = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals,
                                             config.attitude_cycle_s)
        self.diagnostics = [DiagnosticsFrameEncoder(config.db, name) for name in config.diagnostics_messages]
        self.period = config.diagnostics_period_s
        self.pipeline = pipeline
        # our own output frames, if the log already holds some (a log recorded beside the service)
        self.own = {(e.frame_id, e.is_extended) for e in (self.attitude, *self.diagnostics)}
        self.own_dropped = 0
        self.suppressed = 0  # steps without an attitude frame (the output's rate bound)
        self.channel: str | None = None
        self.next_diag: float | None = None
        self.written = 0
        try:  # python-can's ASCWriter shifts every time by the first frame's sub-millisecond part
            self.writer = ExactASCWriter(str(path)) if suffix == ".asc" else can.Logger(str(path))
        except Exception as exc:  # noqa: BLE001 - python-can's writers raise OSError and others
            raise ReplayError(f"{path}: cannot write: {exc}", EX_IOERR) from None

    def _write(self, t: float, arb: int, data: bytes, ext: bool) -> None:
        self.writer.on_message_received(can.Message(timestamp=t, arbitration_id=arb, data=data, is_extended_id=ext,
                                                    channel=self.channel))
        self.written += 1

    def frame(self, t: float, arb: int, data: bytes, ext: bool) -> None:
        """An input frame: first the diagnostics frames due before it, then the frame itself; a frame of
        our own outputs already in the log is left out (counted in ``own_dropped``): this replay's replace it."""
        if (arb, ext) in self.own:
            self.own_dropped += 1
            return
        if self.next_diag is None:
            self.next_diag = t + self.period
        elif math.isfinite(t):
            while t >= self.next_diag:
                counters = self.pipeline.counters()
                for enc in self.diagnostics:  # every configured diagnostics message, as the live service
                    self._write(self.next_diag, enc.frame_id, enc.encode(counters), enc.is_extended)
                self.next_diag += self.period
        self._write(t, arb, data, ext)

    def result(self, r: AttitudeResult) -> None:
        """Our attitude frame for this step, paced as the live service paces it (a babbling trigger is not
        mirrored; the steps left without a frame are counted in ``suppressed``)."""
        enc = self.attitude
        if not enc.due(r.t):
            self.suppressed += 1
            return
        self._write(r.t, enc.frame_id, enc.encode(r), enc.is_extended)

    def close(self) -> None:
        queue = getattr(self.writer, "buffer", None)  # python-can's SqliteWriter writes from a queue in a
        while queue is not None and not queue.empty():  # thread and drops what is still queued at stop()
            time.sleep(0.01)
        self.writer.stop()


@dataclass
class StepFates:
    """What became of each estimator step: valid, or why not (the first that applies, in this order)."""

    valid: int = 0
    input_rejected: int = 0  # the input checks or the E2E checks refused the sample
    degraded: int = 0  # the innovation or correction monitor
    other: int = 0  # converging, standstill, stale inputs, the std gate

    def add(self, status: int) -> None:
        if status & VALID:
            self.valid += 1
        elif status & INPUT_REJECTED:
            self.input_rejected += 1
        elif status & DEGRADED:
            self.degraded += 1
        else:
            self.other += 1

    def main_cause(self) -> str:
        """The most frequent reason a step was not valid."""
        return max((self.input_rejected, "the input or E2E checks rejected them"),
                   (self.degraded, "the innovation or correction monitor found the model at odds"),
                   (self.other, "converging, standstill, stale inputs or the std gate"))[1]


@dataclass
class ReplaySummary:
    log: str
    out: str
    steps: int
    stats: LogStats
    decode_errors: int
    rejected: int
    resets: int
    frames_out: str | None = None
    frames_written: int = 0
    accuracy: dict[str, Accuracy] | None = field(default=None)
    e2e_errors: tuple[int, int, int] | None = None  # CRC, counter, status (inputs.e2e configured)
    fates: StepFates = field(default_factory=StepFates)
    bad_timestamps: int = 0
    outlier_times: int = 0  # frames dropped for a time far from the others' (not a clock step)
    own_frames: int = 0  # motoekf's own output frames found in the log and left out (--frames-out)
    smoothed: dict[str, Any] | None = None  # --smooth --truth: the smoothed estimate's accuracy (smoother.py)
    smoothed_counts: dict[str, int] | None = None  # --smooth: the forward pass's records by kind
    gyro_track: Any = None  # --smooth: (n, 4) rows of t (s) and the body rates (rad/s) the filter was given

    def line(self) -> str:
        """One line: every frame and every step by its fate."""
        f, st = self.fates, self.stats
        extra = f"; {self.frames_written} frames -> {self.frames_out}" if self.frames_out else ""
        if self.own_frames:
            extra += f" (the log's own {self.own_frames} motoekf output frames replaced by this replay's)"
        if self.e2e_errors is not None:
            crc, counter, status = self.e2e_errors
            extra = f"; E2E errors: CRC {crc}, counter {counter}, status {status}{extra}"
        dropped = f", malformed lines {st.malformed}" if st.malformed else ""
        dropped += f", bad timestamps {self.bad_timestamps}" if self.bad_timestamps else ""
        dropped += f", outlier times {self.outlier_times}" if self.outlier_times else ""
        dropped += f", lost before the log (candump DROPCOUNT) {st.dropped_frames}" if st.dropped_frames else ""
        return (f"{self.log}: {st.frames} frames, {self.steps} estimator steps -> {self.out}: "
                f"valid {f.valid} ({100.0 * f.valid / max(self.steps, 1):.1f} %), input rejected "
                f"{f.input_rejected}, degraded {f.degraded}, otherwise not valid {f.other} (other IDs "
                f"{st.filtered}, decode errors {self.decode_errors}{dropped}, resets {self.resets}){extra}")

    def warning(self) -> str | None:
        """The stderr line for a replay in which no step was valid, or None."""
        if self.steps == 0 or self.fates.valid:
            return None
        return (f"motoekf: {self.log}: warning: none of {self.steps} estimator steps was valid "
                f"(most: {self.fates.main_cause()})")


def _hex_ids(ids: Iterable[int]) -> str:
    return ", ".join(f"0x{i:X}" for i in ids)


def no_step_reason(log: str, config: Config, stats: LogStats, decode_errors: int, channel: str | None,
                   bad_timestamps: int = 0, timed_frames: int = 0) -> str:
    """Why a replay gave no estimator step: the frames without a usable time, the IDs the config expects and those
    the log has (``timed_frames``: the frames that reached the pipeline with a usable time)."""
    if bad_timestamps and not timed_frames:
        return (f"{log}: no estimator step: none of its {bad_timestamps} input frames has a usable timestamp (not "
                f"finite, or beyond +-1e10 s: counted as BadTimestamps)")
    where = f" on {channel}" if channel else ""
    expected = f"expected frames on {_hex_ids(sorted(config.input_ids))} (trigger 0x{config.trigger_id:X})"
    if not stats.ids:
        seen = "the log has no CAN data frame"
    else:
        top = ", ".join(f"0x{i:X} ({n})" for i, n in stats.top_ids())
        seen = f"the log has {top}" + (" ..." if len(stats.ids) > 8 else "")
    if bad_timestamps:
        seen += f"; {bad_timestamps} frames had no usable timestamp (BadTimestamps)"
    if decode_errors:
        seen += f"; {decode_errors} input frames did not decode (wrong length?)"
    if stats.malformed:
        seen += f"; {stats.malformed} malformed line(s), first {stats.first_errors[0]}"
    return f"{log}: no estimator step: {expected}{where}; {seen}"


def replay_log(log: str, config: Config, out: TextIO, out_name: str, truth: str | None = None, skip_s: float = 0.0,
               strict: bool = False, channel: str | None = None, frames_out: str | None = None,
               engine: str = "auto", frames_path: str | None = None,
               observer: Callable[[AttitudePipeline], Callable[[AttitudeResult], None]] | None = None,
               progress: ProgressBar | None = None) -> ReplaySummary:
    """One log through a fresh pipeline: CSV rows to ``out``; ReplayError / LogError / LogFormatError on failure.

    ``engine`` (batch_replay.ENGINES): how a candump log's frames are stepped, the same results either way.
    ``frames_path``: where the ``frames_out`` frames are written (default ``frames_out`` itself; the
    command line gives a temporary file renamed into place on success). A run that stops part-way
    has written every row so far to ``out``; its exception carries ``rows_written`` and ``stopped_at`` (s).
    ``observer(pipeline)``, when given, returns a callable that sees every result in order (``--smooth``).
    ``progress``: a bar of the log's bytes (its total the file's size), updated as its blocks are read.
    """
    pipeline = AttitudePipeline(config)
    on_result = observer(pipeline) if observer is not None else None
    stats = LogStats()
    ids = frozenset(config.input_ids)
    comparison = None
    if truth is not None:
        try:
            comparison = TruthComparison(truth, skip_s, model=config.model)
        except (OSError, ValueError) as exc:
            raise ReplayError(str(exc) if isinstance(exc, ValueError) else f"{truth}: {exc.strerror or exc}",
                              EX_DATAERR if isinstance(exc, ValueError) else 66) from None
    recorder = FrameRecorder(frames_path or frames_out, config, pipeline) if frames_out else None
    process = pipeline.process
    steps = 0
    fates = StepFates()
    last_t = math.nan
    rows: list[str] = []
    name = "<stdin>" if log == STDIN else log

    def write(text: str) -> None:
        try:
            out.write(text)
        except BrokenPipeError:  # `replay --out - | head`: the reader left; cli.main exits quietly
            raise
        except OSError as exc:  # a full disk, a closed stream: the output's fault, not the log's
            raise ReplayError(f"{out_name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None

    try:
        write(CSV_HEADER + "\n")
        # the live service's kernel filters pass only the input IDs; so does replay (the frames
        # written to --frames-out are all the log's frames on the interface, so filter here)
        def frame_results() -> Iterator[AttitudeResult]:
            for t, arb, data, ext in read_log(log, stats, None if recorder else ids, strict, channel):
                if recorder is not None:
                    if recorder.channel is None:
                        recorder.channel = stats.channel
                    recorder.frame(t, arb, data, ext)
                    if arb not in ids:
                        stats.filtered += 1
                        continue
                r = process(t, arb, data, ext)
                if r is not None:
                    yield r

        # candump text: the batch path (offline/batch_replay.py), the same results as frame by frame
        results = frame_results()
        if recorder is None and batch_readable(log):
            try:
                chosen, note = choose_engine(log, engine)
            except EngineError as exc:
                raise ReplayError(str(exc), exc.exit_code) from None
            if note:
                print(f"motoekf: {note}", file=sys.stderr)
            kernel = chosen == "numba"
            results = (run_log_kernel if kernel else run_log_batch)(pipeline, log, stats, ids, strict, channel)
        elif engine == "numba":
            raise ReplayError("--engine numba: standard input and --frames-out are replayed frame by frame, "
                              "without the compiled kernel", EX_USAGE)
        try:
            for r in results:
                steps += 1
                last_t = r.t
                fates.add(r.status)
                if on_result is not None:
                    on_result(r)
                rows.append(format_row(r))
                if len(rows) >= 4096:
                    write("".join(rows))
                    rows.clear()
                    if progress is not None:
                        progress.update(stats.bytes_read)
                if comparison is not None:
                    comparison.add_result(r)
                if recorder is not None:
                    recorder.result(r)
        except (ValueError, OSError, LogError, ReplayError) as exc:  # stopped part-way: keep the rows so far
            write("".join(rows))
            plain_value_error = isinstance(exc, ValueError) and not isinstance(exc, LogFormatError)
            stopped = ReplayError(str(exc)) if plain_value_error else exc  # the truth file went wrong mid-way
            stopped.rows_written, stopped.stopped_at = steps, last_t  # type: ignore[union-attr]
            raise stopped from None
        write("".join(rows))
        try:
            out.flush()
        except OSError as exc:
            raise ReplayError(f"{out_name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None
    finally:
        if recorder is not None:
            recorder.close()
    c = pipeline.decoder.counters
    if steps == 0:
        raise ReplayError(no_step_reason(name, config, stats, c.decode_errors, channel or stats.channel,
                                         pipeline.stats.bad_timestamps, c.received))
    summary = ReplaySummary(name, out_name, steps, stats, c.decode_errors, pipeline.stats.rejected_samples,
                            pipeline.resets, frames_out, recorder.written if recorder else 0, fates=fates,
                            bad_timestamps=pipeline.stats.bad_timestamps, outlier_times=pipeline.stats.outlier_times,
                            own_frames=recorder.own_dropped if recorder else 0)
    if config.e2e:
        e = pipeline.counters()
        summary.e2e_errors = (e["E2eCrcErrors"], e["E2eCounterErrors"], e["E2eStatusErrors"])
    if comparison is not None:
        try:
            summary.accuracy = comparison.result()
        except ValueError as exc:
            raise ReplayError(str(exc)) from None
    return summary


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", metavar="LOG",
                        help="recorded log(s): candump -L or candump -ta text (.log, .txt; '-' = standard input), "
                             ".asc, .blf, .trc, .csv, .db, .mf4 (motoekf[mf4])")
    parser.add_argument("--out", "-o", help="CSV of estimates, '-' = standard output (default: LOG with .estimate.csv)")
    parser.add_argument("--out-dir", metavar="DIR", help="write each LOG's CSV as DIR/NAME.estimate.csv")
    parser.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                        help="replay N logs at once, in separate processes (default 1)")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--channel", metavar="IF",
                        help="the interface to replay in a multi-interface log (candump: can0; .asc/.blf: "
                             "python-can's channel number, from 0, where Vector's tools say CAN 1); "
                             "default: the only one in the log")
    parser.add_argument("--truth", help="truth CSV (t, roll_deg, pitch_deg) to compute accuracy against")
    parser.add_argument("--skip", type=float, default=0.0, metavar="SECONDS",
                        help="leave the first SECONDS out of the accuracy (default 0)")
    parser.add_argument("--frames-out", metavar="FILE",
                        help="write the log's frames with the attitude and diagnostics frames merged in "
                             f"(by extension: {', '.join(FRAME_SUFFIXES)})")
    parser.add_argument("--engine", choices=ENGINES, default="auto",
                        help="how log files are stepped: numba = the pipeline's step compiled (the fast extra), "
                             "python = the same step in Python; auto = numba where it pays: a log of "
                             f"{KERNEL_MIN_BYTES_CACHED / 1e6:g} MB or more (about 2 minutes at 100 Hz) with the "
                             f"kernel in its cache; the first of {KERNEL_MIN_BYTES_COLD / 1e6:g} MB or more compiles "
                             f"it, once for this version (about {KERNEL_COMPILE_S} s; motoekf warm does it ahead). "
                             "The same CSV either way")
    parser.add_argument("--smooth", action="store_true",
                        help="also the default filter smoothed over the whole log (RTS, offline/smoother.py): the "
                             "columns " + ", ".join(SMOOTH_COLUMNS) + " after the usual ones, stepped in Python")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first malformed log line (exit 65) instead of counting and skipping it")


def _out_path(log: str, args: argparse.Namespace) -> str:
    if args.out:
        return args.out
    if log == STDIN:
        return STDIN
    if args.out_dir:
        return str(Path(args.out_dir) / (Path(log).stem + ".estimate.csv"))
    return str(Path(log).with_suffix(".estimate.csv"))


def _replay_one(log: str, out_path: str, config: Config, args: argparse.Namespace,
                progress: bool = False) -> tuple[int, list[str], str]:
    """(exit status, lines for stdout, lines for stderr or '') of one log; never raises. ``progress``: a bar on
    stderr while a candump text file is read (on a terminal only).

    The CSV and the frames file are written whole or not at all (config.command_files.OutputFile):
    a replay that stops part-way keeps its rows in NAME.partial.csv and says so.
    """
    try:
        csv_file = None if out_path == STDIN else OutputFile(out_path)
        frames_file = OutputFile(args.frames_out) if args.frames_out else None
    except OutputError as exc:
        return exc.exit_code, [], f"motoekf: {exc}"
    run = replay_log
    if getattr(args, "smooth", False):
        from .smoother import replay_smoothed as run
    bar = _log_bar(log) if progress else None
    try:
        if csv_file is None:
            summary = run(log, config, sys.stdout, "<stdout>", args.truth, args.skip, args.strict,
                          args.channel, args.frames_out, args.engine, frames_file.path if frames_file else None,
                          progress=bar)
        else:
            problem = input_problem(log)
            if problem:
                raise LogError(problem, 66)
            try:
                out = open(csv_file.path, "w", encoding="utf-8", newline="\n")
            except OSError as exc:
                raise ReplayError(f"{out_path}: cannot write: {exc.strerror or exc}", 73) from None
            try:
                summary = run(log, config, out, out_path, args.truth, args.skip, args.strict, args.channel,
                              args.frames_out, args.engine, frames_file.path if frames_file else None,
                              progress=bar)
            finally:
                _close_output(out, out_path, failed=sys.exc_info()[0] is not None)
    except BrokenPipeError:
        raise
    except (LogFormatError, LogError, ReplayError, OSError) as exc:
        code, message = _failure(exc, log)
        return code, [], message + _kept_rows(exc, out_path, csv_file, frames_file)
    finally:
        if bar is not None:  # the summary lines take its place
            bar.clear()
    try:
        for output in (csv_file, frames_file):
            if output is not None:
                output.commit()
    except OutputError as exc:
        return exc.exit_code, [], f"motoekf: {exc}"
    lines = [summary.line()]
    errs = []
    if summary.stats.malformed:
        errs.append(f"motoekf: {summary.log}: skipped {summary.stats.malformed} malformed line(s); first: "
                    + "; ".join(summary.stats.first_errors))
    errs += [f"motoekf: {summary.log}: note: {note}" for note in summary.stats.notes]
    if summary.warning():
        errs.append(summary.warning() + (" (--strict: exit 65)" if args.strict else ""))
    if summary.accuracy is not None:
        lines.append(format_accuracy_table(summary.accuracy))
    if summary.smoothed is not None:
        from .smoother import format_smoothed_rows

        lines.append(format_smoothed_rows(summary.smoothed))
    failed = args.strict and (summary.stats.malformed or summary.warning())
    return (EX_DATAERR if failed else 0), lines, "\n".join(errs)


def _log_bar(log: str) -> ProgressBar | None:
    """A bar of a candump text file's bytes on stderr when that is a terminal; None for other logs or a pipe."""
    if log == STDIN or Path(log).suffix.lower() not in CANDUMP_SUFFIXES:
        return None
    try:
        size = os.path.getsize(log)
    except OSError:
        return None
    bar = ProgressBar(f"replay {Path(log).name}", size)
    return bar if bar.enabled else None


def _close_output(out: TextIO, name: str, failed: bool) -> None:
    """Close the CSV; a failure to flush is the output's (ReplayError), or moot when the run failed anyway."""
    try:
        out.close()
    except OSError as exc:
        if not failed:
            raise ReplayError(f"{name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None


def _failure(exc: Exception, log: str) -> tuple[int, str]:
    """Exit status and the one stderr line of a replay that raised ``exc``."""
    if isinstance(exc, LogFormatError):
        return EX_DATAERR, f"motoekf: malformed line (--strict): {exc}"
    if isinstance(exc, (LogError, ReplayError)):
        return exc.exit_code, f"motoekf: {exc}"
    return EX_IOERR, f"motoekf: {log}: {getattr(exc, 'strerror', None) or exc}"


def _kept_rows(exc: Exception, out_path: str, csv_file: OutputFile | None, frames_file: OutputFile | None) -> str:
    """Abandon the outputs of a failed replay; the message's tail saying where the rows so far are."""
    rows = getattr(exc, "rows_written", 0)
    kept = csv_file.abandon(keep=rows > 0) if csv_file is not None else None
    frames_kept = frames_file.abandon(keep=rows > 0) if frames_file is not None else None
    if not rows:
        return ""
    where = f"in {kept}, {out_path} left as it was" if kept else "on standard output" if csv_file is None \
        else f"in {out_path}"
    tail = f" (stopped at t = {exc.stopped_at:.3f} s after {rows} rows: they are {where}"  # type: ignore[attr-defined]
    return tail + (f"; the frames so far in {frames_kept})" if frames_kept else ")")


def _replay_job(log: str, out_path: str, args: argparse.Namespace) -> tuple[int, list[str], str]:
    """One log in a worker process (loads its own config)."""
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return EX_CONFIG, [], f"motoekf: {exc}"
    return _replay_one(log, out_path, config, args)


def _replay_inputs(logs: list[str], config: Config, args: argparse.Namespace) -> list[tuple[str, str]]:
    """Every file a replay reads, as (what, path): the logs, the truth, the config and its bus definitions."""
    inputs = [("LOG", log) for log in logs] + [("--config", str(config.path))]
    inputs += [("the config's bus definition", str(p)) for p in config.dbc_paths]
    return inputs + ([("--truth", args.truth)] if args.truth else [])


def _kernel_before_workers(logs: list[str], engine: str) -> None:
    """Before the worker processes of ``--jobs``: the compiled kernel built here (compiled once, or loaded) when
    the largest log takes it, so that the workers, forked from here, do not each compile it. Its failures are
    the workers' to report, log by log."""
    readable = [log for log in logs if batch_readable(log)]
    if engine == "python" or not readable:
        return
    try:
        choose_engine(max(readable, key=_file_size), engine)
    except EngineError:
        pass


def _file_size(path: str) -> int:
    try:
        return Path(path).stat().st_size
    except OSError:
        return -1


def replay_command(args: argparse.Namespace) -> int:
    logs: list[str] = args.logs
    several = len(logs) > 1
    usage = None
    if several and (args.out or args.truth or args.frames_out):
        usage = "--out, --truth and --frames-out take one LOG; with several, use --out-dir"
    elif several and STDIN in logs:
        usage = "'-' (standard input) cannot be one of several logs"
    elif args.out and args.out_dir:
        usage = "give --out or --out-dir, not both"
    elif not all(logs):
        usage = "a LOG is an empty name: give a log file, or '-' for standard input"
    elif args.jobs < 1:
        usage = f"--jobs must be >= 1, got {args.jobs}"
    elif args.frames_out == STDIN:
        usage = "--frames-out needs a file name (its extension chooses the format)"
    if usage:
        print(f"motoekf replay: {usage}", file=sys.stderr)
        return EX_USAGE
    config = load_config(args.config)
    outs = [_out_path(log, args) for log in logs]
    dupes = sorted({o for o in outs if outs.count(o) > 1})
    if dupes:
        print(f"motoekf replay: several logs would write {dupes[0]}: rename them or replay them apart", file=sys.stderr)
        return EX_USAGE
    try:
        check_outputs(_replay_inputs(logs, config, args),
                      [("--out" if args.out else "the CSV", o) for o in outs]
                      + ([("--frames-out", args.frames_out)] if args.frames_out else []))
    except OutputError as exc:
        print(f"motoekf replay: {exc}", file=sys.stderr)
        return exc.exit_code
    if args.out_dir:
        try:
            Path(args.out_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"motoekf replay: {args.out_dir}: {exc.strerror or exc}", file=sys.stderr)
            return 73  # EX_CANTCREAT
    to_stdout = STDIN in outs  # the CSV goes to standard output: the summary goes to stderr
    report: TextIO = sys.stderr if to_stdout else sys.stdout
    status = 0
    bar: ProgressBar | None = None  # several logs: their bar, blanked before each log's lines

    def show(code: int, lines: list[str], err: str) -> None:
        nonlocal status
        if bar is not None:
            bar.clear()
        if lines:
            print("\n".join(lines), file=report, flush=True)
        if err:
            print(err, file=sys.stderr, flush=True)
        if code and not status:
            status = code

    if not several:
        show(*_replay_one(logs[0], outs[0], config, args, progress=True))
        return status
    bar = ProgressBar(f"replay {len(logs)} logs", len(logs))
    if args.jobs == 1:
        for i, (log, out) in enumerate(zip(logs, outs, strict=True)):
            show(*_replay_one(log, out, config, args))
            bar.update(i + 1)
    else:
        _kernel_before_workers(logs, args.engine)
        with cf.ProcessPoolExecutor(min(args.jobs, len(logs))) as pool:
            futures = [pool.submit(_replay_job, log, out, args) for log, out in zip(logs, outs, strict=True)]
            for i, fut in enumerate(futures):  # in the order given, so the report reads like one by one
                try:
                    show(*fut.result())
                except Exception as exc:  # noqa: BLE001 - a worker that died: say which log, go on
                    show(EX_SOFTWARE, [], f"motoekf: {logs[i]}: replay failed: {exc}")
                bar.update(i + 1)
    bar.close()
    return status



def add_warm_arguments(parser: argparse.ArgumentParser) -> None:
    """``motoekf warm`` takes no arguments."""


def warm_command(args: argparse.Namespace) -> int:
    """``motoekf warm``: the replay kernel compiled into numba's on-disk cache, or loaded from it; one line.

    Exit 69 without numba (the ``fast`` extra), 70 when it fails to build, 73 when it could not be kept
    (no cache directory that can be written: MOTOEKF_CACHE_DIR, jit_compiler.kernel_cache_dir)."""
    if numba_missing_reason():
        print(f"motoekf warm: {numba_missing_reason()}", file=sys.stderr)
        return EX_UNAVAILABLE
    cached = replay_kernel_cached()
    start = time.perf_counter()
    failure = kernel_failure()
    took = time.perf_counter() - start
    if failure:
        print(f"motoekf warm: {failure}", file=sys.stderr)
        return EX_SOFTWARE
    where = replay_kernel_cache_location()
    if where is None or not replay_kernel_cached():
        print(f"motoekf warm: the replay kernel runs ({took:.0f} s) but could not be kept in "
              f"{where or 'a cache directory'}: set MOTOEKF_CACHE_DIR to one that can be written", file=sys.stderr)
        return 73  # EX_CANTCREAT
    did = f"loaded the replay kernel from {where} in {took:.1f} s" if cached else \
        f"compiled the replay kernel in {took:.0f} s into {where}"
    print(f"motoekf warm: {did}; replay takes it for logs of {KERNEL_MIN_BYTES_CACHED / 1e6:g} MB or more")
    return 0
