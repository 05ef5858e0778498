"""Gyro bias steps on every axis, of several sizes and at several times: is any estimate valid while wrong?

A report, not a test (the unit tests check a +2 deg/s roll- and pitch-rate step at one time).
For each (seed, step time, axis, step size) a simulated ride is replayed through the pipeline
with the step added to the IMU_GYRO frames, and compared with its truth: the largest |roll| and
|pitch| error while flagged valid, the seconds flagged valid while either is more than 5 deg
off, and the valid share.

    python bench/bench_bias_steps.py [--scenario circuit] [--seeds 11 3] [--times 25 40 55]
        [--axes GyroX GyroY GyroZ] [--steps 2 -2 3 5 -5] [--duration 90] [--jobs 2] [--config YAML]
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from motoekf.attitude_pipeline import VALID, AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline.accuracy import load_csv_columns, match_times
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

_CONFIG = load_config(os.environ.get("MOTOEKF_BENCH_CONFIG", DEFAULT_CONFIG))  # --config sets it for the workers


def _ride(folder: Path, scenario: str, seed: int, duration: float) -> tuple[Path, Path]:
    log, truth = folder / f"{scenario}-{seed}.log", folder / f"{scenario}-{seed}.truth.csv"
    if not log.exists():
        ride = simulate(scenario, duration_s=duration, seed=seed)
        write_candump(ride, log, _CONFIG.dbc_path)
        write_truth_csv(ride, truth)
    return log, truth


def _with_step(frames: list, t0: float, axis: str, dps: float) -> list:
    gyro = _CONFIG.db.get_message_by_name("IMU_GYRO")
    first = frames[0][0]
    out = []
    for t, arb, data, ext in frames:
        if arb == gyro.frame_id and t - first > t0:
            values = gyro.decode(data)
            values[axis] += dps
            data = gyro.encode(values)
        out.append((t, arb, data, ext))
    return out


def one_case(args: tuple) -> tuple:
    folder, scenario, seed, duration, t0, axis, dps = args
    log, truth = _ride(Path(folder), scenario, seed, duration)
    frames = _with_step(list(read_log(log)), t0, axis, dps)
    pipeline = AttitudePipeline(_CONFIG)
    res = [r for f in frames if (r := pipeline.process(*f)) is not None]
    t = np.array([r.t for r in res])
    tr = load_csv_columns(truth, ("t", "roll_deg", "pitch_deg"))
    i, j = match_times(t, tr["t"])
    keep = t[i] - t[0] > 5.0
    i, j = i[keep], j[keep]
    roll = np.abs(np.degrees([res[k].roll for k in i]) - tr["roll_deg"][j])
    pitch = np.abs(np.degrees([res[k].pitch for k in i]) - tr["pitch_deg"][j])
    valid = np.array([res[k].status & VALID > 0 for k in i])
    wrong = valid & (np.maximum(roll, pitch) > 5.0)
    dt = float(np.median(np.diff(t)))
    return (seed, t0, axis, dps, float(roll[valid].max(initial=0.0)), float(pitch[valid].max(initial=0.0)),
            dt * int(wrong.sum()), float(valid.mean()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="circuit")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 3])
    ap.add_argument("--times", type=float, nargs="+", default=[25.0, 40.0, 55.0], help="step times, s into the ride")
    ap.add_argument("--axes", nargs="+", default=["GyroX", "GyroY", "GyroZ"])
    ap.add_argument("--steps", type=float, nargs="+", default=[2.0, -2.0, 3.0, 5.0, -5.0], help="deg/s")
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--config", help="a motoekf config to replay with (default: the packaged default)")
    args = ap.parse_args()
    if args.config:  # the workers read the config at import (fork or spawn alike)
        os.environ["MOTOEKF_BENCH_CONFIG"] = os.path.abspath(args.config)
        global _CONFIG
        _CONFIG = load_config(args.config)
    with tempfile.TemporaryDirectory() as folder:
        for seed in args.seeds:
            _ride(Path(folder), args.scenario, seed, args.duration)
        grid = [(folder, args.scenario, s, args.duration, t0, ax, d)
                for s, t0, ax, d in itertools.product(args.seeds, args.times, args.axes, args.steps)]
        with mp.Pool(max(1, args.jobs)) as pool:
            rows = pool.map(one_case, grid)
    print(f"{args.scenario}, {args.duration:g} s rides; bias step added to IMU_GYRO from the step time on")
    print("| seed | step at [s] | axis | step [deg/s] | max roll err valid [deg] | max pitch err valid [deg] "
          "| s valid > 5 deg | valid % |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed, t0, axis, dps, r, p, s, v in rows:
        print(f"| {seed} | {t0:g} | {axis} | {dps:+g} | {r:.2f} | {p:.2f} | {s:.2f} | {100 * v:.1f} |")
    for axis in args.axes:
        sel = [row for row in rows if row[2] == axis]
        print(f"{axis}: {sum(row[6] > 0 for row in sel)} of {len(sel)} cases valid while > 5 deg off, "
              f"{sum(row[6] for row in sel):.2f} s in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
