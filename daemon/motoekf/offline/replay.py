"""Offline driver: a recorded log through the same pipeline as the live service.

``motoekf replay LOG --out FILE.csv [--truth TRUTH.csv]``: one CSV row per
estimator step; with a truth file, RMSE / max error / ESR of roll and pitch for
the EKF and the frequency-separation baseline, side by side.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from ..attitude_pipeline import AttitudePipeline, AttitudeResult
from ..bus.can_log import Frame, LogFormatError, LogStats, read_log
from ..config import DEFAULT_CONFIG, load_config
from .accuracy import Accuracy, accuracy, load_csv_columns, match_times

CSV_HEADER = (
    "t,roll_deg,pitch_deg,roll_std_deg,pitch_std_deg,speed_mps,accel_mps2,status,baseline_roll_deg,nis,"
    "innov_ax_mps2,innov_ay_mps2,innov_az_mps2"
)
_DEG = 180.0 / math.pi


def run_frames(pipeline: AttitudePipeline, frames: Iterable[Frame]) -> Iterator[AttitudeResult]:
    """Feed frames to the pipeline; yield each estimator result."""
    process = pipeline.process
    for t, arb, data, ext in frames:
        result = process(t, arb, data, ext)
        if result is not None:
            yield result


def format_row(r: AttitudeResult) -> str:
    """One CSV row (degrees, m/s, m/s^2), fixed precision so replays compare byte for byte."""
    e = r.innovation
    return (
        f"{r.t:.6f},{r.roll * _DEG:.6f},{r.pitch * _DEG:.6f},{r.roll_std * _DEG:.6f},"
        f"{r.pitch_std * _DEG:.6f},{r.speed:.4f},{r.accel:.4f},{r.status},"
        f"{r.baseline_roll * _DEG:.6f},{r.nis:.4f},{e[0]:.4f},{e[1]:.4f},{e[2]:.4f}\n"
    )


def write_results(results: Iterable[AttitudeResult], out: TextIO) -> int:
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


def compare_with_truth(
    estimate: dict[str, np.ndarray], truth_path: str | Path, skip_s: float = 0.0
) -> dict[str, Accuracy]:
    """Accuracy of EKF roll/pitch and baseline roll against a truth CSV (joined on t)."""
    truth = load_csv_columns(truth_path, ("t", "roll_deg", "pitch_deg"))
    t = estimate["t"]
    keep = t >= (t[0] + skip_s if t.size else 0.0)
    i_est, i_ref = match_times(t[keep], truth["t"])
    if i_est.size == 0:
        raise ValueError(f"{truth_path}: no truth sample matches the log's times (within 1 ms)")
    sel = {k: v[keep][i_est] for k, v in estimate.items()}
    return {
        "ekf_roll": accuracy(sel["roll_deg"], truth["roll_deg"][i_ref]),
        "ekf_pitch": accuracy(sel["pitch_deg"], truth["pitch_deg"][i_ref]),
        "baseline_roll": accuracy(sel["baseline_roll_deg"], truth["roll_deg"][i_ref]),
    }


def format_accuracy_table(acc: dict[str, Accuracy]) -> str:
    lines = [
        f"{'':24}{'roll RMSE':>10}{'roll max':>10}{'roll ESR':>10}   {'pitch RMSE':>10}{'pitch max':>10}",
        f"{'':24}{'[deg]':>10}{'[deg]':>10}{'[%]':>10}   {'[deg]':>10}{'[deg]':>10}",
    ]
    e, p, b = acc["ekf_roll"], acc["ekf_pitch"], acc["baseline_roll"]
    lines.append(f"{'EKF (this paper)':24}{e.rmse_deg:10.3f}{e.max_abs_deg:10.3f}{e.esr_pct:10.3f}   "
                 f"{p.rmse_deg:10.3f}{p.max_abs_deg:10.3f}")
    lines.append(f"{'frequency separation':24}{b.rmse_deg:10.3f}{b.max_abs_deg:10.3f}{b.esr_pct:10.3f}   "
                 f"{'-':>10}{'-':>10}")
    lines.append(f"({e.n} samples)")
    return "\n".join(lines)


def results_to_columns(results: list[AttitudeResult]) -> dict[str, np.ndarray]:
    return {
        "t": np.array([r.t for r in results]),
        "roll_deg": np.degrees([r.roll for r in results]),
        "pitch_deg": np.degrees([r.pitch for r in results]),
        "baseline_roll_deg": np.degrees([r.baseline_roll for r in results]),
    }


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="recorded log: candump -L .log, or .asc/.blf/... (python-can)")
    parser.add_argument("--out", "-o", help="CSV of estimates (default: LOG with .estimate.csv)")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--truth", help="truth CSV (t, roll_deg, pitch_deg) to compute accuracy against")
    parser.add_argument("--skip", type=float, default=0.0, metavar="SECONDS",
                        help="leave the first SECONDS out of the accuracy (default 0)")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first malformed log line (exit 65) instead of counting and skipping it")


def replay_command(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    log = Path(args.log)
    if not log.is_file():
        print(f"motoekf: {log}: no such log file", file=sys.stderr)
        return 66  # EX_NOINPUT
    out_path = Path(args.out) if args.out else log.with_suffix(".estimate.csv")
    pipeline = AttitudePipeline(config)
    stats = LogStats()
    results: list[AttitudeResult] = []
    try:
        with open(out_path, "w") as out:
            def collect() -> Iterator[AttitudeResult]:
                # the live service's kernel filters pass only the input IDs; so does replay
                for r in run_frames(pipeline, read_log(log, stats, frozenset(config.input_ids), args.strict)):
                    results.append(r)
                    yield r
            n = write_results(collect(), out)
    except LogFormatError as exc:
        print(f"motoekf: malformed line (--strict): {exc}", file=sys.stderr)
        return 65  # EX_DATAERR
    except (OSError, ValueError) as exc:
        print(f"motoekf: {log}: {exc}", file=sys.stderr)
        return 65
    if stats.malformed:
        print(f"motoekf: {log}: skipped {stats.malformed} malformed line(s); first: "
              + "; ".join(stats.first_errors), file=sys.stderr)
        if args.strict:
            return 65
    c = pipeline.decoder.counters
    print(f"{log}: {stats.frames} frames, {n} estimator steps -> {out_path} "
          f"(other IDs {stats.filtered}, decode errors {c.decode_errors}, rejected samples "
          f"{pipeline.stats.rejected_samples}, resets {pipeline.resets})")
    if args.truth:
        try:
            acc = compare_with_truth(results_to_columns(results), args.truth, args.skip)
        except (OSError, ValueError) as exc:
            print(f"motoekf: {exc}", file=sys.stderr)
            return 65
        print(format_accuracy_table(acc))
    return 0
