"""Why is the output not valid? Each not-valid sample of bench_validity's rides, by the test that holds it.

    python bench/bench_not_valid.py [--set fresh] [--cases LIST] [--scenarios race] [--seeds 201,202]
                                    [--duration 60] [--jobs 2] [--base-config YAML]

A diagnostic, not a test. The rides are bench_validity's (its cases, seeds and configs), replayed with the
Python engine. The monitors' update functions are wrapped where the pipeline's step calls them
(``attitude_pipeline_step.monitor_update`` and ``corrections_update``), so that every alarm is tagged with the
test that raised it: the innovation monitor's fast limit per axis (``innov_x/y/z``), its lateral drift test
(``drift_y``), the correction monitor's roll or pitch sum (``cor_roll``, ``cor_pitch``). A degraded sample is
then put down to the holds it is in (``M:`` the innovation monitor's, ``C:`` the correction monitor's), the std
gate (``std``) and a five-axis IMU's dV/dt transient (``pitch_unsure``). The step's arithmetic is unchanged: the
wrappers call the very functions and only read the state after them.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import io
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import bench_validity as bv  # bench/ is on sys.path
import motoekf.attitude_pipeline_step as step
from bench_accuracy import parse_names
from motoekf.estimation import correction_monitor as cm
from motoekf.estimation import innovation_monitor as im
from motoekf.estimation.attitude_result import CONVERGING, DEGRADED, IMU_STALE, INPUT_REJECTED, SPEED_STALE, VALID
from motoekf.offline.replay import replay_log
from motoekf.sim.ride_simulator import SCENARIOS

_CAUSE = {"monitor": "", "corrections": ""}  # the test behind each monitor's latest alarm
_MONITOR_UPDATE, _CORRECTIONS_UPDATE = step.monitor_update, step.corrections_update


def _monitor_update(s, prm, t, e0, e1, e2, gated_x, gated_y, gated_z, *rest) -> None:
    before = s[im.S_DEGRADED_UNTIL]
    _MONITOR_UPDATE(s, prm, t, e0, e1, e2, gated_x, gated_y, gated_z, *rest)
    if s[im.S_DEGRADED_UNTIL] != before:
        limits = (prm[im.K_LIMIT_X] + s[im.S_LONG] + s[im.S_SENSOR], prm[im.K_LIMIT_Y] + s[im.S_SLIP]
                  + s[im.S_SENSOR + 1], prm[im.K_LIMIT_Z] + s[im.S_SENSOR + 2])
        tests = [f"innov_{axis}" for i, (axis, gated) in enumerate(zip("xyz", (gated_x, gated_y, gated_z),
                                                                       strict=True))
                 if not gated and abs(s[im.S_FAST + i]) > limits[i]]
        if abs(s[im.S_SLOW + 1] - s[im.S_BASE]) > prm[im.K_DEGRADE_LIMIT] + s[im.S_SLIP_SLOW]:
            tests.append("drift_y")
        _CAUSE["monitor"] = "+".join(tests)


def _corrections_update(s, prm, t, d_roll, d_pitch, since_start, var_roll, var_pitch, *rest) -> None:
    before = s[cm.S_DEGRADED_UNTIL]
    _CORRECTIONS_UPDATE(s, prm, t, d_roll, d_pitch, since_start, var_roll, var_pitch, *rest)
    if s[cm.S_DEGRADED_UNTIL] != before:
        limit_roll, limit_pitch = cm.corrections_limits(s, prm, var_roll, var_pitch)
        tests = (["cor_roll"] if abs(s[cm.S_SUM_ROLL]) > limit_roll else []) + (
            ["cor_pitch"] if abs(s[cm.S_SUM_PITCH]) > limit_pitch else [])
        _CAUSE["corrections"] = "+".join(tests)


step.monitor_update, step.corrections_update = _monitor_update, _corrections_update  # in every worker too


def cause_of(status: int, st, t: float, roll_std: float, pitch_std: float, max_valid_std: float) -> str:
    """What holds one result (status bits, the pipeline's state vectors st, t in s, stds and the gate in rad)."""
    if status & VALID:
        return "valid"
    for bit, name in ((CONVERGING, "converging"), (IMU_STALE | SPEED_STALE, "stale"), (INPUT_REJECTED, "rejected")):
        if status & bit:
            return name
    if not status & DEGRADED:
        return "other"
    held = []
    if im.monitor_degraded(st[step.X_MONITOR], t):
        held.append(f"M:{_CAUSE['monitor']}")
    if cm.corrections_degraded(st[step.X_CORRECTIONS], t):
        held.append(f"C:{_CAUSE['corrections']}")
    if max(roll_std, pitch_std) > max_valid_std:
        held.append("std")
    if t < st[step.X_PIPE][step.P_PITCH_UNSURE_UNTIL]:
        held.append("pitch_unsure")
    return " ".join(held) or "degraded"


def ride_causes(case: bv.Case, scenario: str, seed: int, duration: float) -> tuple[str, Counter]:
    """Share of the samples (after bench_validity's first SKIP_S) held by each cause on one ride."""
    with tempfile.TemporaryDirectory(prefix="bench_not_valid_") as tmp:
        log, _, config = bv.ride_inputs(case, scenario, seed, duration, tmp, Path(tmp))
        tally: Counter = Counter()

        def observer(pipeline):
            first: list[float] = []

            def see(r) -> None:
                if not first:
                    first.append(r.t)
                if r.t - first[0] >= bv.SKIP_S:
                    tally[cause_of(r.status, pipeline.state_vectors, r.t, r.roll_std, r.pitch_std,
                                   config.max_valid_std)] += 1
            return see

        replay_log(str(log), config, io.StringIO(), "-", engine="python", observer=observer)
    return f"{case.name} {scenario} {seed}", tally


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", choices=tuple(bv.SETS), default="fresh")
    ap.add_argument("--cases", type=parse_names(bv.CASE_NAMES, "case"), default=None, metavar="LIST")
    ap.add_argument("--scenarios", type=parse_names(SCENARIOS, "scenario"), default=["race"], metavar="LIST")
    ap.add_argument("--seeds", type=bv._seeds, default=None, metavar="LIST")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S")
    ap.add_argument("--jobs", "-j", type=int, default=2, metavar="N")
    ap.add_argument("--base-config", metavar="YAML", help="settings merged into the default config for every case")
    args = ap.parse_args()
    if args.base_config:  # as bench_validity --base-config: read by write_config, in the workers too
        os.environ["MOTOEKF_BENCH_BASE"] = os.path.abspath(args.base_config)
    cases = [c for c in bv.SETS[args.set] if args.cases is None or c.name in args.cases]
    jobs = bv.ride_jobs(cases, args.scenarios, args.seeds)
    with cf.ProcessPoolExecutor(max(1, args.jobs)) as pool:
        for name, tally in pool.map(ride_causes, *zip(*jobs, strict=True), [args.duration] * len(jobs)):
            n = sum(tally.values()) or 1
            print(f"{name}: " + ", ".join(f"{k} {100.0 * v / n:.1f} %" for k, v in tally.most_common()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
