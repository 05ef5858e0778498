"""Benchmark of ``motoekf tune`` (not a test).

1. Filter-steps per second: ``AttitudeEKFBank`` with M members vs the scalar ``AttitudeEKF``
   in a Python loop, same machine, same run (the first ``--steps`` samples of run 1), median of
   ``--repeats`` (each bank run paired with a scalar run just before it); prints the median ratio,
   for the numba kernel on 1 and on ``--jobs`` threads (with the ``fast`` extra; its first compile
   is timed separately) and for the same kernel run as Python.
2. Wall time of a 20x20 (q, r) grid over four 5-minute simulated runs (sample extraction
   through the live pipeline timed separately), ``--jobs`` processes.
3. The default filter's own bank: ``AttitudeBiasEKFBank`` vs the scalar ``AttitudeBiasEKF.step``
   loop on the inputs the pipeline gave it.
4. ``tune --model extended`` as a user runs it (offline/bias_tuning.py: the whole pipeline per
   candidate, the rule, the edges), default grids, over the four runs with their truth: the
   pipeline bank's member-samples per second, then for the configured values (before), the lowest
   roll RMSE alone (the paper's objective) and the rule's pick (after): roll and pitch RMSE, mean
   NIS against its expectation, % within 3 sigma, valid share, seconds valid while > 5 deg wrong;
   the edges widened, and the wall time. ``--extended-only``: 4 alone.

    python bench/bench_tune.py [--duration 300] [--members 225 400 1600] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF
from motoekf.estimation.attitude_ekf import AttitudeEKF
from motoekf.offline.attitude_bias_ekf_bank import AttitudeBiasEKFBank
from motoekf.offline.attitude_ekf_bank import AttitudeEKFBank
from motoekf.offline.bias_tuning import (
    extract_bias_run,
    format_point,
    format_summary,
    score_members,
    tune_bias_ekf,
    tune_run,
)
from motoekf.offline.jit_compiler import numba_missing_reason, set_kernel_threads
from motoekf.offline.tuning import INPUT_KEYS, Evaluator, RunSpec, estimate_imu_delay, load_runs, log_grid
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv


def scalar_steps_per_s(run, n: int, params) -> float:
    t, g, a = run.t[:n].tolist(), run.gyro[:n].tolist(), run.accel[:n].tolist()
    v, vd = run.speed[:n].tolist(), run.accel_long[:n].tolist()
    meas, fed = run.measured[:n].tolist(), run.fed[:n].tolist()
    f = AttitudeEKF(params)
    t0 = time.perf_counter()
    for i in range(n):
        if fed[i]:
            f.step(t[i], g[i], a[i], v[i], vd[i], meas[i])
    return n / (time.perf_counter() - t0)


def bank_steps_per_s(run, n: int, params, m: int, compiled: bool) -> float:
    side = int(round(m**0.5))
    qq, rr = np.meshgrid(log_grid(1e-8, 1e-1, side), log_grid(1.0, 1e4, m // side), indexing="ij")
    bank = AttitudeEKFBank(qq.ravel(), rr.ravel(), 1.0, 1.0, params=params, compiled=compiled)
    t0 = time.perf_counter()
    bank.run(run.t[:n], run.gyro[:n], run.accel[:n], run.speed[:n], run.accel_long[:n], run.measured[:n], run.fed[:n])
    return bank.size * n / (time.perf_counter() - t0)


def bias_scalar_steps_per_s(run, n: int, params) -> float:
    """AttitudeBiasEKF.step over the first n steps, with the V, dV/dt of the wheels (no lean correction)."""
    x = run.inputs
    t, g, a = x["t"][:n].tolist(), x["gyro"][:n].tolist(), x["accel"][:n].tolist()
    v, vd, meas = x["v_wheel"][:n].tolist(), x["vdot_wheel"][:n].tolist(), x["measure"][:n].tolist()
    f = AttitudeBiasEKF(params)
    t0 = time.perf_counter()
    for i in range(n):
        f.step(t[i], g[i], a[i], v[i], vd[i], meas[i], 0.01)
    return n / (time.perf_counter() - t0)


def bias_bank_steps_per_s(run, n: int, params, m: int, compiled: bool) -> float:
    members = [params] * m
    bank = AttitudeBiasEKFBank(members, compiled=compiled)
    inputs = {k: run.inputs[k][:n] for k in INPUT_KEYS}
    t0 = time.perf_counter()
    bank.run(**inputs)
    return m * n / (time.perf_counter() - t0)


# tune --model extended's default grids (offline/tune_command.py's add_tune_arguments)
DEFAULT_GRIDS = ((0.005, 0.5, 11), (0.25, 4.0, 9), (0.002, 0.2, 9), (0.0003, 0.03, 9))


def extended_tune(args: argparse.Namespace, config, specs, runs) -> None:
    """Section 4: the pipeline bank's speed, then tune --model extended with its default grids and rule."""
    t0 = time.perf_counter()
    tune_runs = [tune_run(r, s.log, config) for r, s in zip(runs, specs, strict=True)]
    print(f"\ntune --model extended: the four logs decoded for the pipeline bank in {time.perf_counter() - t0:.2f} s")
    if not numba_missing_reason():
        set_kernel_threads(1)
        t0 = time.perf_counter()
        score_members(tune_runs[0], config, [config.bias_ekf], 5.0, compiled=True)
        print(f"  pipeline bank kernel: first call (load or compile, one run) {time.perf_counter() - t0:.2f} s")
        for threads in sorted({1, args.jobs}):
            set_kernel_threads(threads)
            m = 40
            t0 = time.perf_counter()
            score_members(tune_runs[0], config, [config.bias_ekf] * m, 5.0, compiled=True)
            dt = time.perf_counter() - t0
            print(f"  pipeline bank M={m}, {threads} thread(s): {m * tune_runs[0].n / dt / 1e3:.1f} k member-samples/s "
                  f"({1e6 * dt / (m * tune_runs[0].n):.2f} us each)")
    t0 = time.perf_counter()
    lead = round(estimate_imu_delay(runs, [s.log for s in specs], DEFAULT_CONFIG, 5.0, args.jobs).lag_s, 3)
    print(f"  IMU delay fit (as tune does, before the grids): {lead:.3f} s in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    base = dataclasses.replace(config.bias_ekf, output_lead_s=lead)
    res = tune_bias_ekf(tune_runs, config, [log_grid(*g) for g in DEFAULT_GRIDS], base, jobs=args.jobs, quiet=True)
    print(f"  default grids, the rule (>= 99 % within 3 sigma, valid >= configured - 2 points), 4 x "
          f"{args.duration:g} s runs, {args.jobs} threads: {res.candidates} parameter sets in "
          f"{time.perf_counter() - t0:.1f} s")
    print("  pick: " + format_point(res.point))
    print("  lowest RMSE alone: " + format_point(res.rmse_alone[0]))
    print("\n".join("  " + line for line in format_summary(res, 2.0, True).splitlines()))
    t0 = time.perf_counter()
    band = tune_bias_ekf(tune_runs, config, [log_grid(*g) for g in DEFAULT_GRIDS], base, nis_band=3.0, jobs=args.jobs,
                         quiet=True, scorer=res.scorer)
    print(f"\n  the same with --nis-band 3 (mean NIS within [1/3, 3] x its expectation), the scores above reused and "
          f"{band.candidates - res.candidates} more in {time.perf_counter() - t0:.1f} s:")
    print("  pick: " + format_point(band.point))
    print("\n".join("  " + line for line in format_summary(band, 2.0, True).splitlines()))


def filter_banks(args: argparse.Namespace, config, runs, t_extract: float) -> None:
    """Sections 1-3: the paper filter's bank against its scalar loop, its (q, r) grid, the default filter's bank."""
    run = runs[0]
    n = min(args.steps, run.n)
    scalar = statistics.median(scalar_steps_per_s(run, n, config.ekf) for _ in range(args.repeats))
    print(f"\nfilter-steps/s on {n} samples of {run.name}, median of {args.repeats}:")
    print(f"  scalar AttitudeEKF loop: {scalar / 1e6:8.3f} M/s ({1e6 / scalar:.2f} us/step)")
    kernels = [("python kernel", False, 1)]
    if not numba_missing_reason():
        t0 = time.perf_counter()
        AttitudeEKFBank([1e-6], [1.0], compiled=True).step(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.8), 1.0, 0.0)
        print(f"  numba: first compile of the bank kernel {time.perf_counter() - t0:.2f} s")
        kernels = [("numba, 1 thread", True, 1), (f"numba, {args.jobs} threads", True, args.jobs)] + kernels
    else:
        print(f"  ({numba_missing_reason()})")
    for label, compiled, threads in kernels:
        set_kernel_threads(threads)
        for m in args.members if compiled else args.members[:1]:
            # the scalar loop right before each bank run: on a shared machine the load changes by the second
            pairs = [(scalar_steps_per_s(run, n, config.ekf), bank_steps_per_s(run, n, config.ekf, m, compiled))
                     for _ in range(args.repeats if compiled else 1)]
            bank = statistics.median(b for _, b in pairs)
            ratio = statistics.median(b / s for s, b in pairs)
            print(f"  bank M={m:5d} {label:18s}: {bank / 1e6:8.3f} M/s ({1e6 * m / bank:.1f} us/time step)  "
                  f"ratio {ratio:6.1f}x")

    q, r = log_grid(1e-8, 1e-1, args.grid), log_grid(1.0, 1e4, args.grid)
    qq, rr = np.meshgrid(q, r, indexing="ij")
    ones = np.ones(qq.size)
    set_kernel_threads(args.jobs)
    t0 = time.perf_counter()
    with Evaluator(runs, config.ekf, config.gravity, 5.0, False, args.jobs, quiet=True) as ev:
        obj, _ = ev.evaluate(qq.ravel(), rr.ravel(), ones, ones, "grid")
    t_grid = time.perf_counter() - t0
    i = int(np.argmin(obj))
    print(f"\n{args.grid}x{args.grid} (q, r) grid over 4 x {args.duration:g} s runs, {args.jobs} processes: "
          f"{t_grid:.2f} s (+ {t_extract:.2f} s sample extraction = {t_grid + t_extract:.2f} s); "
          f"best q={qq.ravel()[i]:.3g} r={rr.ravel()[i]:.3g} objective {obj[i]:.4g} deg^2")

    # --- the default filter (tune --model extended) ---
    t0 = time.perf_counter()
    bias_runs = [extract_bias_run(r) for r in runs]  # recorded in the extraction's pipeline pass
    t_extract_b = t_extract + time.perf_counter() - t0
    print(f"\ndefault filter: its inputs from the same pass through the pipeline: {t_extract_b:.2f} s, "
          f"{sum(r.n for r in bias_runs)} steps")
    brun = bias_runs[0]
    nb = min(args.steps, brun.n)
    kernels = [("python kernel", False, 1)]
    if not numba_missing_reason():
        t0 = time.perf_counter()
        bias_bank_steps_per_s(brun, 2, config.bias_ekf, 1, True)
        print(f"  numba: first compile of the default filter's bank kernel {time.perf_counter() - t0:.2f} s")
        kernels = [("numba, 1 thread", True, 1), (f"numba, {args.jobs} threads", True, args.jobs)] + kernels
    scalar_b = statistics.median(bias_scalar_steps_per_s(brun, nb, config.bias_ekf) for _ in range(args.repeats))
    print(f"  scalar AttitudeBiasEKF loop: {scalar_b / 1e6:8.3f} M/s ({1e6 / scalar_b:.2f} us/step)")
    for label, compiled, threads in kernels:
        set_kernel_threads(threads)
        for m in args.members if compiled else args.members[:1]:
            mb = m if compiled else 4
            pairs = [(bias_scalar_steps_per_s(brun, nb, config.bias_ekf),
                      bias_bank_steps_per_s(brun, nb, config.bias_ekf, mb, compiled))
                     for _ in range(args.repeats if compiled else 1)]
            bank = statistics.median(b for _, b in pairs)
            ratio = statistics.median(b / s for s, b in pairs)
            print(f"  bank M={mb:5d} {label:18s}: {bank / 1e6:8.3f} M/s ({1e6 * mb / bank:.1f} us/time step)  "
                  f"ratio {ratio:6.1f}x")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0, help="length of each simulated run, s")
    ap.add_argument("--steps", type=int, default=6000, help="samples for the steps/s measurement")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--members", type=int, nargs="+", default=[225, 400, 1600])
    ap.add_argument("--grid", type=int, default=20, help="(q, r) grid side")
    ap.add_argument("--jobs", type=int, default=min(4, os.cpu_count() or 1))
    ap.add_argument("--extended-only", action="store_true", help="only tune --model extended (section 4)")
    args = ap.parse_args()
    config = load_config(DEFAULT_CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        specs = []
        t0 = time.perf_counter()
        for seed, scenario in enumerate(("circuit", "banked", "slalom", "urban"), 1):
            ride = simulate(scenario, args.duration, seed)
            log, truth = Path(tmp) / f"{scenario}.log", Path(tmp) / f"{scenario}.truth.csv"
            write_candump(ride, log)
            write_truth_csv(ride, truth)
            specs.append(RunSpec(log, truth))
        print(f"simulated 4 x {args.duration:g} s runs in {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        runs = load_runs(specs, DEFAULT_CONFIG, args.jobs, record_bias=True)  # both filters' inputs, one pass
        t_extract = time.perf_counter() - t0
        print(f"sample extraction (through the pipeline, {args.jobs} processes): {t_extract:.2f} s, "
              f"{sum(r.n for r in runs)} samples")

        if not args.extended_only:
            filter_banks(args, config, runs, t_extract)
        extended_tune(args, config, specs, runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
