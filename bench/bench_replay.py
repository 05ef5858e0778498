"""Replay throughput and memory on long simulated logs: the batch path vs the streaming path, side by side.

    python bench/bench_replay.py [--minutes 30] [--repeats 3]

Prints, median of K runs (the two paths alternate in each run): seconds, frames/s and x real
time for (a) iterating the log with python-can's can.LogReader (no decoding at all), the full
replay (parse, decode, wheel speed, EKF, baseline, CSV) on (b) the streaming path (read_log +
AttitudePipeline.process, the reference) and (c) the batch path of ``motoekf replay`` (numpy
bulk parse and decode + AttitudePipeline.process_decoded); checks that (b) and (c) wrote the
same CSV and prints the ratios. Then the peak RSS of ``motoekf replay --truth`` on a 5-minute
and a --minutes log, each in its own process (ru_maxrss of the child): flat, replay streams.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline.batch_replay import run_log_batch
from motoekf.offline.replay import run_frames, write_results
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv


def time_python_can(log: Path) -> tuple[float, int]:
    start = time.perf_counter()
    n = 0
    with can.LogReader(str(log)) as reader:
        for _ in reader:
            n += 1
    return time.perf_counter() - start, n


def time_replay(log: Path, config, batch: bool) -> tuple[float, int, str]:
    start = time.perf_counter()
    pipeline = AttitudePipeline(config)
    out = io.StringIO()
    ids = frozenset(config.input_ids)  # as motoekf replay: the live service's kernel filters
    results = run_log_batch(pipeline, log, None, ids) if batch else run_frames(pipeline, read_log(log, None, ids))
    steps = write_results(results, out)
    return time.perf_counter() - start, steps, out.getvalue()


_LAUNCHER = """import os, subprocess, sys
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
_, status, usage = os.wait4(p.pid, 0)
print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)
"""


def peak_rss_mb(argv: list[str]) -> float:
    """Peak resident memory (MB) of a command, started from a small launcher process: a child forked
    straight from this one would count this process's own memory (the simulated ride) in ru_maxrss."""
    out = subprocess.run([sys.executable, "-c", _LAUNCHER, *argv], capture_output=True, text=True, check=True)
    code, kb = map(int, out.stdout.split())
    if code != 0:
        raise SystemExit(f"{' '.join(argv)} exited {code}")
    return kb / 1024.0  # ru_maxrss is in kB on Linux


def make_log(directory: Path, minutes: float) -> tuple[Path, Path, int]:
    log, truth = directory / f"ride{minutes:g}.log", directory / f"ride{minutes:g}.truth.csv"
    ride = simulate("circuit", duration_s=minutes * 60.0, seed=3)
    frames = write_candump(ride, log)
    write_truth_csv(ride, truth)
    return log, truth, frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rss-only", action="store_true", help="only the peak-RSS part")
    args = ap.parse_args()
    config = load_config(DEFAULT_CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        log, truth, frames = make_log(Path(tmp), args.minutes)
        print(f"simulated and wrote {args.minutes:g} min, {frames} frames in {time.perf_counter() - t0:.1f} s")
        if not args.rss_only:
            base, stream, batch = [], [], []
            for k in range(args.repeats):
                base.append(time_python_can(log)[0])
                csv = {}
                for b in ((False, True) if k % 2 == 0 else (True, False)):
                    dt, steps, csv[b] = time_replay(log, config, b)
                    (batch if b else stream).append(dt)
                if csv[True] != csv[False]:
                    raise SystemExit("the batch and the streaming path wrote different CSVs")
                del csv
            real = args.minutes * 60.0
            b, s, f = statistics.median(base), statistics.median(stream), statistics.median(batch)
            print(f"python-can LogReader only : {b:6.2f} s  {frames / b:9.0f} frames/s  {real / b:6.0f}x real time")
            print(f"replay, streaming path    : {s:6.2f} s  {frames / s:9.0f} frames/s  {real / s:6.0f}x real time  "
                  f"({steps} estimator steps)")
            print(f"replay, batch path        : {f:6.2f} s  {frames / f:9.0f} frames/s  {real / f:6.0f}x real time  "
                  "(same CSV)")
            print(f"ratio batch / streaming   : {f / s:.2f}  (median of {args.repeats}; streaming / LogReader "
                  f"{s / b:.2f}, batch / LogReader {f / b:.2f})")
        short, short_truth, _ = make_log(Path(tmp), 5.0)
        for minutes, lg, tr in ((5.0, short, short_truth), (args.minutes, log, truth)):
            argv = [sys.executable, "-m", "motoekf", "replay", str(lg), "--out", os.devnull, "--truth", str(tr)]
            rss = statistics.median(peak_rss_mb(argv) for _ in range(args.repeats))
            print(f"peak RSS, replay --truth of {minutes:4g} min: {rss:6.1f} MB  (median of {args.repeats})")


if __name__ == "__main__":
    main()
