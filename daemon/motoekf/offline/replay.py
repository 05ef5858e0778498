"""Offline driver: a recorded log through the same pipeline as the live service.

``motoekf replay LOG... [--out FILE.csv | --out-dir DIR] [--truth TRUTH.csv] [--frames-out FILE]``:
one CSV row per estimator step; with a truth file, RMSE / max error / ESR of roll and pitch
for the EKF and the frequency-separation baseline, side by side; with ``--frames-out``, the
log's frames with our attitude and diagnostics frames merged in, in any python-can format.
Streams: memory stays constant whatever the log's length. This module replays one log (``replay_log``); the
command line (several logs, --jobs, the outputs) is replay_command.py, ``--smooth`` smoothed_replay.py.
"""

from __future__ import annotations

import math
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
    STDIN,
    ExactASCWriter,
    Frame,
    LogError,
    LogFormatError,
    LogStats,
    read_log,
)
from ..config import Config
from ..estimation.attitude_result import DEGRADED, INPUT_REJECTED
from ..exit_codes import EX_DATAERR, EX_IOERR, EX_UNAVAILABLE, EX_USAGE
from .accuracy import Accuracy, AccuracySums, TimeMatcher, iter_csv_rows
from .batch_replay import (
    EngineError,
    batch_readable,
    choose_engine,
    run_log_batch,
    run_log_kernel,
)
from .progress_bar import ProgressBar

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
        if self.n and self.sums["output_roll"].n == 0:  # the times match, but no step there has an estimate
            raise ValueError(f"{self.path}: no estimate to compare with the truth after the first {self.skip_s:g} s "
                             f"(all {self.n} matching steps without a roll)")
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


def _truth_comparison(truth: str | None, skip_s: float, model: str) -> TruthComparison | None:
    """The comparison with a truth CSV (None without one); ReplayError 65 for a bad file, 66 for an unreadable one."""
    if truth is None:
        return None
    try:
        return TruthComparison(truth, skip_s, model=model)
    except (OSError, ValueError) as exc:
        raise ReplayError(str(exc) if isinstance(exc, ValueError) else f"{truth}: {exc.strerror or exc}",
                          EX_DATAERR if isinstance(exc, ValueError) else 66) from None


def _frame_results(pipeline: AttitudePipeline, log: str, stats: LogStats, ids: frozenset[int], strict: bool,
                   channel: str | None, recorder: FrameRecorder | None) -> Iterator[AttitudeResult]:
    """The log frame by frame through the pipeline. The live service's kernel filters pass only the input IDs, and
    so does replay; with a recorder (--frames-out: every frame of the interface) the filter is here."""
    process = pipeline.process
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


def _log_results(pipeline: AttitudePipeline, log: str, stats: LogStats, ids: frozenset[int], strict: bool,
                 channel: str | None, recorder: FrameRecorder | None, engine: str) -> Iterator[AttitudeResult]:
    """The results of the log: candump text by the batch path or the compiled kernel (offline/batch_replay.py, the
    same results as frame by frame), anything else (and --frames-out) frame by frame."""
    if recorder is None and batch_readable(log):
        try:
            chosen, note = choose_engine(log, engine)
        except EngineError as exc:
            raise ReplayError(str(exc), exc.exit_code) from None
        if note:
            print(f"motoekf: {note}", file=sys.stderr)
        return (run_log_kernel if chosen == "numba" else run_log_batch)(pipeline, log, stats, ids, strict, channel)
    if engine == "numba":
        raise ReplayError("--engine numba: standard input and --frames-out are replayed frame by frame, "
                          "without the compiled kernel", EX_USAGE)
    return _frame_results(pipeline, log, stats, ids, strict, channel, recorder)


class _RowWriter:
    """The CSV rows to ``out`` in blocks of 4096; the steps and their fates counted, the last time kept."""

    def __init__(self, out: TextIO, out_name: str) -> None:
        self.out, self.out_name = out, out_name
        self.rows: list[str] = []
        self.steps = 0
        self.last_t = math.nan
        self.fates = StepFates()

    def write(self, text: str) -> None:
        try:
            self.out.write(text)
        except BrokenPipeError:  # `replay --out - | head`: the reader left; cli.main exits quietly
            raise
        except OSError as exc:  # a full disk, a closed stream: the output's fault, not the log's
            raise ReplayError(f"{self.out_name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None

    def count(self, r: AttitudeResult) -> None:
        """One more step: its time and fate."""
        self.steps += 1
        self.last_t = r.t
        self.fates.add(r.status)

    def add(self, r: AttitudeResult) -> bool:
        """One result's row; True when a block was written."""
        self.rows.append(format_row(r))
        if len(self.rows) < 4096:
            return False
        self.write_rows()
        return True

    def write_rows(self) -> None:
        self.write("".join(self.rows))
        self.rows.clear()

    def finish(self) -> None:
        self.write_rows()
        try:
            self.out.flush()
        except OSError as exc:
            raise ReplayError(f"{self.out_name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None


def _write_results(results: Iterator[AttitudeResult], writer: _RowWriter, on_result, comparison, recorder,
                   progress: ProgressBar | None, stats: LogStats) -> None:
    """Every result to the CSV, the observer, the comparison and the recorder. Stopped part-way (a bad frame with
    --strict, a corrupt block, the truth file): the rows so far are written and the exception carries
    ``rows_written`` and ``stopped_at`` (s)."""
    try:
        for r in results:
            writer.count(r)
            if on_result is not None:
                on_result(r)
            if writer.add(r) and progress is not None:
                progress.update(stats.bytes_read)
            if comparison is not None:
                comparison.add_result(r)
            if recorder is not None:
                recorder.result(r)
    except (ValueError, OSError, LogError, ReplayError) as exc:
        writer.write_rows()
        plain_value_error = isinstance(exc, ValueError) and not isinstance(exc, LogFormatError)
        stopped = ReplayError(str(exc)) if plain_value_error else exc  # the truth file went wrong mid-way
        stopped.rows_written, stopped.stopped_at = writer.steps, writer.last_t  # type: ignore[union-attr]
        raise stopped from None
    writer.finish()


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
    comparison = _truth_comparison(truth, skip_s, config.model)
    recorder = FrameRecorder(frames_path or frames_out, config, pipeline) if frames_out else None
    name = "<stdin>" if log == STDIN else log
    writer = _RowWriter(out, out_name)
    try:
        writer.write(CSV_HEADER + "\n")
        results = _log_results(pipeline, log, stats, ids, strict, channel, recorder, engine)
        _write_results(results, writer, on_result, comparison, recorder, progress, stats)
    finally:
        if recorder is not None:
            recorder.close()
    c = pipeline.decoder.counters
    if writer.steps == 0:
        raise ReplayError(no_step_reason(name, config, stats, c.decode_errors, channel or stats.channel,
                                         pipeline.stats.bad_timestamps, c.received))
    summary = ReplaySummary(name, out_name, writer.steps, stats, c.decode_errors, pipeline.stats.rejected_samples,
                            pipeline.resets, frames_out, recorder.written if recorder else 0, fates=writer.fates,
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
