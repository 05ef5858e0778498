"""``replay --smooth``: a replay whose rows also carry the default filter smoothed over the whole log (the forward
pass is replay.py's, byte for byte; the backward pass is smoother.py's)."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from ..estimation import attitude_bias_ekf_step as step
from ..exit_codes import EX_IOERR, EX_USAGE
from .replay import CSV_HEADER, ReplayError, TruthComparison, replay_log
from .smoother import SMOOTH_HEADER, ForwardRecorder, RecordSpill, smooth, smoothed_lines


def _comparison(truth: str, skip_s: float, model: str):
    """A TruthComparison for the smoothed columns that also counts every sample within 3 smoothed sigma."""
    class SmoothedComparison(TruthComparison):
        def __init__(self) -> None:
            super().__init__(truth, skip_s, model=model)
            self.all_n = self.all_within = 0

        def add_smoothed(self, row: np.ndarray) -> None:
            t, status, roll, pitch, roll_std = (float(v) for v in row[:5])
            self.add(t, roll, pitch, math.nan, math.nan, math.nan, int(status), roll_std)
            ref = self.matcher.match(t) if self._start is not None and t >= self._start + self.skip_s else None
            if ref is not None and math.isfinite(roll):
                self.all_n += 1
                self.all_within += abs(roll - ref[self._roll_i]) <= 3.0 * roll_std

        def result(self):
            out = super().result()
            out["all_within_3sigma_pct"] = 100.0 * self.all_within / max(self.all_n, 1)
            return out

    return SmoothedComparison()


def format_smoothed_rows(acc: dict) -> str:
    """The accuracy table's row of the smoothed estimate (under format_accuracy_table's columns) and its honesty."""
    r, p = acc["output_roll"], acc["output_pitch"]
    return (f"{'EKF smoothed (--smooth)':26}{r.rmse_deg:10.3f}{r.max_abs_deg:10.3f}{r.esr_pct:10.3f}   "
            f"{p.rmse_deg:10.3f}{p.max_abs_deg:10.3f}\n"
            f"smoothed: within 3 smoothed sigma {acc['within_3sigma_pct']:.1f} % of the valid samples "
            f"({acc['all_within_3sigma_pct']:.1f} % of all {r.n}), max |roll error| while valid "
            f"{acc['max_valid_error_deg']:.2f} deg, valid while |roll error| > 5 deg {acc['valid_wrong_s']:.2f} s")


def _write_merged(forward: Path, smoothed: RecordSpill, out, out_name: str, comparison) -> None:
    """The forward CSV with the smoothed columns to ``out``; every smoothed row to the comparison (or None)."""
    buf: list[str] = [CSV_HEADER + SMOOTH_HEADER + "\n"]
    try:
        for line, row in smoothed_lines(forward, smoothed):
            buf.append(line)
            if comparison is not None:
                comparison.add_smoothed(row)
            if len(buf) >= 4096:
                out.write("".join(buf))
                buf.clear()
        out.write("".join(buf))
        out.flush()
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise ReplayError(f"{out_name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None


def replay_smoothed(log: str, config, out, out_name: str, truth: str | None = None, skip_s: float = 0.0,
                    strict: bool = False, channel: str | None = None, frames_out: str | None = None,
                    engine: str = "auto", frames_path: str | None = None, progress=None):
    """``replay_log`` with the smoothed columns: the forward CSV goes to a temporary file (the plain replay's rows,
    byte for byte), the forward pass is spilled and smoothed backwards, then both go to ``out`` row by row.
    Stepped in Python (the recorder looks at the filter between steps); ``--engine numba``: ReplayError 64. A
    replay that stops part-way writes its forward rows so far to ``out`` (no smoothed columns) and re-raises.
    The summary's ``gyro_track`` holds (t, gx, gy, gz) of every step the filter was given (s, rad/s; 32 bytes a
    step, in memory: the report's lap finder reads it instead of the log a second time)."""
    if engine == "numba":
        raise ReplayError("--smooth steps the filter in Python (it records each step): leave out --engine numba",
                          EX_USAGE)
    with tempfile.TemporaryDirectory(prefix="motoekf_smooth_") as tmp:  # every spill in it, gone at the end
        recorder = ForwardRecorder(tmp)

        def observe(pipeline):
            recorder.attach(pipeline)
            return recorder.result

        forward = Path(tmp) / "forward.csv"
        try:
            with open(forward, "w", encoding="utf-8", newline="\n") as f:
                try:
                    summary = replay_log(log, config, f, out_name, truth, skip_s, strict, channel, frames_out,
                                         "python", frames_path, observer=observe, progress=progress)
                except Exception:
                    f.flush()
                    with open(forward, encoding="utf-8", newline="\n") as rows:
                        out.writelines(rows)
                    raise
            spill = recorder.finish()
            prm = recorder.prm
            smoothed = smooth(spill, prm[step.K_LEAD], prm[step.K_FLOOR2], tmp)
            spill.close()
            comparison = _comparison(truth, skip_s, config.model) if truth is not None else None
            _write_merged(forward, smoothed, out, out_name, comparison)
            smoothed.close()
        finally:
            recorder.spill.file.close()
    if comparison is not None:
        try:
            summary.smoothed = comparison.result()
        except ValueError as exc:  # the forward pass matched the truth (replay_log checked): nothing smoothed there
            summary.stats.notes.append(f"no smoothed accuracy: {exc}")
    summary.smoothed_counts = recorder.counts
    summary.gyro_track = np.frombuffer(recorder.gyro_track, dtype=float).reshape(-1, 4)
    return summary
