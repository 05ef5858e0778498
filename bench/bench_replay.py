"""Replay throughput and memory on long simulated logs: the batch path vs the streaming path, side by side.

    python bench/bench_replay.py [--minutes 30] [--repeats 3] [--processes-only] [--against DIR]

Prints, median of K runs (the paths take turns in each run): seconds, frames/s and x real
time for (a) iterating the log with python-can's can.LogReader (no decoding at all), the full
replay (parse, decode, wheel speed, EKF, baseline, CSV) on (b) the streaming path (read_log +
AttitudePipeline.process, the reference), (c) the batch path in Python (numpy bulk parse and
decode + AttitudePipeline.process_decoded) and, with numba (the fast extra), (d) the batch path
with the pipeline's step compiled (``run_log_kernel``, what ``motoekf replay`` takes then; the
kernel compiled or loaded from its cache once before, that time printed apart); checks that
(b), (c) and (d) wrote the same CSV and prints the ratios.

Then whole processes, what a user's ``motoekf replay LOG`` costs from start to end (imports, numba,
the kernel from its cache or compiled, the replay, the CSV): wall and CPU time (user + system, the
child's getrusage) of the default command (no flags) as the first run in a fresh cache (it compiles
the kernel), as a later run (it loads it), and with ``--engine python``; each repeat in a cache of its
own (MOTOEKF_CACHE_DIR), median of K. ``--against DIR``: the same default command of another checkout
(DIR/daemon on PYTHONPATH, e.g. ``git worktree add /tmp/old 9d29fd3``) in the same run.

Then the peak RSS of ``motoekf replay --truth`` on a 5-minute and a --minutes log, each in its own
process (ru_maxrss of the child), on each engine: flat, replay streams (numba and its loaded kernel
add about 130 MB).
"""

from __future__ import annotations

import argparse
import io
import os
import resource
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
from motoekf.offline.batch_replay import replay_kernel_cached, run_log_batch, run_log_kernel
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.offline.replay import run_frames, write_results
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv


def time_python_can(log: Path) -> tuple[float, int]:
    start = time.perf_counter()
    n = 0
    with can.LogReader(str(log)) as reader:
        for _ in reader:
            n += 1
    return time.perf_counter() - start, n


def time_replay(log: Path, config, path: str) -> tuple[float, int, str]:
    start = time.perf_counter()
    pipeline = AttitudePipeline(config)
    out = io.StringIO()
    ids = frozenset(config.input_ids)  # as motoekf replay: the live service's kernel filters
    if path == "streaming":
        results = run_frames(pipeline, read_log(log, None, ids))
    else:
        results = (run_log_batch if path == "batch" else run_log_kernel)(pipeline, log, None, ids)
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


def whole_process(argv: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall s, CPU s = user + system) of a command run as a child process, from start to end."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def whole_process_times(log: Path, root: Path, repeats: int, against: str | None) -> dict[str, list[tuple]]:
    """Whole ``motoekf replay LOG`` processes: the default command first in a fresh cache, then again, then
    ``--engine python`` (and ``--against``'s default command), each repeat in a cache directory of its own."""
    replay = [sys.executable, "-m", "motoekf", "replay", str(log), "--out", os.devnull]
    times: dict[str, list[tuple]] = {"first": [], "later": [], "python": [], "against": []}
    for k in range(repeats):
        env = {**os.environ, "MOTOEKF_CACHE_DIR": str(root / f"cache{k}")}
        times["first"].append(whole_process(replay, env))
        times["later"].append(whole_process(replay, env))
        times["python"].append(whole_process([*replay, "--engine", "python"], env))
        if against:
            path = os.pathsep.join(p for p in (str(Path(against) / "daemon"), env.get("PYTHONPATH", "")) if p)
            for _ in range(2):  # its own first run (it may compile) left out: its later one
                wall_cpu = whole_process(replay, {**env, "PYTHONPATH": path, "MOTOEKF_CACHE_DIR": str(root / "old")})
            times["against"].append(wall_cpu)
    return times


def print_whole_processes(times: dict[str, list[tuple]], minutes: float, repeats: int) -> None:
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items() if v}
    names = {"first": "default, first run in a fresh cache", "later": "default, a later run",
             "python": "--engine python", "against": "--against's default, a later run"}
    print(f"whole processes, motoekf replay of the {minutes:g} min log (median of {repeats}):")
    for k, (wall, cpu) in med.items():
        print(f"  {names[k]:38s}: wall {wall:6.2f} s  cpu {cpu:6.2f} s  ({cpu / med['python'][1]:.2f}x python's cpu)")
    print(f"  the first run's extra cpu over a later one (the compile, less a load): "
          f"{med['first'][1] - med['later'][1]:.1f} s")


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
    ap.add_argument("--processes-only", action="store_true", help="only the whole-process times")
    ap.add_argument("--against", metavar="DIR", help="also the default replay of the checkout in DIR, same run")
    args = ap.parse_args()
    config = load_config(DEFAULT_CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        log, truth, frames = make_log(Path(tmp), args.minutes)
        print(f"simulated and wrote {args.minutes:g} min, {frames} frames in {time.perf_counter() - t0:.1f} s")
        if not (args.rss_only or args.processes_only):
            in_process(config, log, frames, Path(tmp), args)
        if not args.rss_only:
            print_whole_processes(whole_process_times(log, Path(tmp), args.repeats, args.against), args.minutes,
                                  args.repeats)
        if args.processes_only:
            return
        peak_rss(log, truth, Path(tmp), args)


def in_process(config, log: Path, frames: int, tmp: Path, args: argparse.Namespace) -> None:
    """The replay paths in this process, side by side (the module docstring's (a) to (d))."""
    paths = ["streaming", "batch"]
    if numba_missing_reason():
        print(f"no compiled kernel: {numba_missing_reason()}")
    else:
        warm = tmp / "warm.log"
        write_candump(simulate("circuit", duration_s=2.0, seed=1), warm)
        cached = replay_kernel_cached()
        t0 = time.perf_counter()
        time_replay(warm, config, "kernel")
        print(f"replay kernel {'loaded from its cache' if cached else 'compiled'} in "
              f"{time.perf_counter() - t0:.1f} s (once per process; a 2 s log replayed with it)")
        paths.append("kernel")
    base: list[float] = []
    times: dict[str, list[float]] = {p: [] for p in paths}
    for k in range(args.repeats):
        base.append(time_python_can(log)[0])
        csv = {}
        for p in paths[k % len(paths):] + paths[:k % len(paths)]:  # each path first in turn
            dt, steps, csv[p] = time_replay(log, config, p)
            times[p].append(dt)
        if len(set(csv.values())) != 1:
            raise SystemExit(f"the paths wrote different CSVs: {[p for p in paths if csv[p] != csv[paths[0]]]}")
        del csv
    real = args.minutes * 60.0
    b = statistics.median(base)
    med = {p: statistics.median(v) for p, v in times.items()}
    print(f"python-can LogReader only : {b:6.2f} s  {frames / b:9.0f} frames/s  {real / b:6.0f}x real time")
    names = {"streaming": "streaming path   ", "batch": "batch path       ", "kernel": "batch path, numba"}
    for p in paths:
        f = med[p]
        print(f"replay, {names[p]} : {f:6.2f} s  {frames / f:9.0f} frames/s  {real / f:6.0f}x real time  "
              + (f"({steps} estimator steps)" if p == "streaming" else "(same CSV)"))
    for p in paths[1:]:
        print(f"ratio {p} / streaming : {med[p] / med['streaming']:.2f}  (median of {args.repeats})")


def peak_rss(log: Path, truth: Path, tmp: Path, args: argparse.Namespace) -> None:
    """Peak RSS of ``motoekf replay --truth`` per engine, on a 5-minute and the --minutes log."""
    short, short_truth, _ = make_log(tmp, 5.0)
    for engine in ("python",) + (() if numba_missing_reason() else ("numba",)):
        for minutes, lg, tr in ((5.0, short, short_truth), (args.minutes, log, truth)):
            argv = [sys.executable, "-m", "motoekf", "replay", str(lg), "--out", os.devnull, "--truth", str(tr),
                    "--engine", engine]
            rss = statistics.median(peak_rss_mb(argv) for _ in range(args.repeats))
            print(f"peak RSS, replay --truth --engine {engine:6s} of {minutes:4g} min: {rss:6.1f} MB  "
                  f"(median of {args.repeats})")


if __name__ == "__main__":
    main()
