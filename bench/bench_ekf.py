"""EKF step cost: motoekf's closed form vs the same model on filterpy, same inputs, same run.

    python bench/bench_ekf.py [--steps N] [--repeats K]

Prints microseconds per step (median of K runs) for both, their ratio, and the
largest difference between the two filters' states (must be below 1e-9).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from motoekf.estimation.attitude_ekf import STANDARD_GRAVITY, AttitudeEKF, EkfParams
from motoekf.sim.ride_simulator import simulate

try:
    from filterpy_reference import FilterpyAttitudeEKF
except ImportError:  # run from the repository root
    from bench.filterpy_reference import FilterpyAttitudeEKF


def inputs(steps: int):
    ride = simulate("circuit", duration_s=steps / 100.0 + 1.0, seed=5)
    n = min(steps, ride.t.size)
    return ride.t[:n], ride.gyro[:n], ride.accel_meas[:n], ride.speed[:n], ride.accel[:n]


def run_motoekf(params, t, gyro, acc, v, vdot):
    ekf = AttitudeEKF(params)
    out = np.empty((t.size, 2))
    gyro_l, acc_l, v_l, vdot_l, t_l = gyro.tolist(), acc.tolist(), v.tolist(), vdot.tolist(), t.tolist()
    start = time.perf_counter()
    for k in range(t.size):
        ekf.step(t_l[k], gyro_l[k], acc_l[k], v_l[k], vdot_l[k])
        out[k, 0] = ekf.roll
        out[k, 1] = ekf.pitch
    return time.perf_counter() - start, out


def run_filterpy(params, t, gyro, acc, v, vdot):
    ekf = FilterpyAttitudeEKF(params, STANDARD_GRAVITY)
    out = np.empty((t.size, 2))
    u_all = np.column_stack([gyro, np.full(t.size, STANDARD_GRAVITY), vdot, v])
    start = time.perf_counter()
    u_prev = None
    for k in range(t.size):
        ts = t[k] - t[k - 1] if k else 0.0
        ekf.step(ts, u_prev, u_all[k], acc[k])
        u_prev = u_all[k]
        out[k] = ekf.x
    return time.perf_counter() - start, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    data = inputs(args.steps)
    n = data[0].size
    for preset in ("experimental", "simulation"):
        params = EkfParams.preset(preset)
        mine, ref = [], []
        for _ in range(args.repeats):
            dt, out_m = run_motoekf(params, *data)
            mine.append(dt)
            dt, out_f = run_filterpy(params, *data)
            ref.append(dt)
        diff = float(np.max(np.abs(out_m - out_f)))
        m_us = statistics.median(mine) / n * 1e6
        f_us = statistics.median(ref) / n * 1e6
        print(f"preset {preset:12s} steps {n}  motoekf {m_us:7.2f} us/step   filterpy {f_us:7.2f} us/step   "
              f"ratio {f_us / m_us:5.1f}x   max |state diff| {diff:.1e} rad")
        if diff > 1e-9:
            raise SystemExit(f"outputs disagree by {diff} rad (> 1e-9)")


if __name__ == "__main__":
    main()
