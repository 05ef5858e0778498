"""``motoekf tune --model extended``: the noise levels of motoekf's default filter on recorded runs.

The same two-stage search as the paper's tuning (offline/tuning.py), for the default filter
(estimation/attitude_bias_ekf.py):

Stage 1: a log grid over the roll/pitch random walk ``gyro_noise`` (deg/sqrt(s)) and a scale k of
the accelerometer model error (R = k^2 diag(accel_noise^2)), the analogues of q and r.
Stage 2: at the stage-1 optimum, a log grid over the roll-rate bias walk and the pitch-rate
bias walk (deg/s/sqrt(s)); the yaw-rate one stays configured (it is unobservable on straights).
Then the pick and the configured values are replayed through the whole pipeline (``check_pick``):
roll RMSE, valid share, errors within 3 sigma and seconds valid while wrong, for each.
Objective: the mean over runs of the roll MSE in deg^2 (``--pitch``: + pitch MSE) over the samples
the filter accepted, ``--skip`` seconds after the run's first sample, where the reference is finite
(the reference of offline/tuning.py: a truth CSV or the optical telemeters).

Each run goes once through the whole pipeline (E2E checks, input checks, the innovation monitor:
``AttitudePipeline.bias_ekf_inputs`` records the filter's inputs); every grid point is then one
member of an ``AttitudeBiasEKFBank``. The members take the monitor's bias windows of that run
(estimation/attitude_bias_ekf_bank.py); the configured parameters reproduce the pipeline exactly.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..estimation.attitude_bias_ekf import BiasEkfParams
from ..estimation.attitude_bias_ekf_bank import A_OPEN_PITCH, A_OPEN_ROLL, AttitudeBiasEKFBank
from ..estimation.jit_compiler import numba_missing_reason, set_kernel_threads
from .accuracy import match_times
from .progress_bar import ProgressBar
from .tuning import RunData, StageResult, _yaml_float

_DEG = 180.0 / math.pi
INPUT_KEYS = ("t", "gyro", "accel", "v_wheel", "vdot_wheel", "crown", "measure", "anchor_bias", "open_until",
              "restart")


@dataclass
class BiasRunData:
    """The default filter's inputs over one run (its steps only) and the run's reference at those steps."""

    name: str
    inputs: dict[str, np.ndarray]  # AttitudeBiasEKFBank.run's arguments, by name (INPUT_KEYS)
    roll: np.ndarray  # (N,) rad, the pipeline's own output at each step (configured parameters)
    ref_roll: np.ndarray  # (N,) rad, NaN where no reference
    ref_pitch: np.ndarray | None

    @property
    def t(self) -> np.ndarray:
        return self.inputs["t"]

    @property
    def n(self) -> int:
        return len(self.inputs["t"])


def record_bias_ekf_inputs(pipeline: Any) -> dict[str, list[Any]]:
    """Attach a recorder to ``pipeline.bias_ekf_inputs``; returns the lists it fills, one row per step of
    the default filter: the bank's ``run`` inputs (INPUT_KEYS) and the filter's output roll and pitch."""
    rows: dict[str, list[Any]] = {k: [] for k in (*INPUT_KEYS, "roll", "pitch")}
    nan3 = (math.nan, math.nan, math.nan)
    bekf = pipeline.bias_ekf
    aux = bekf.aux
    stats = pipeline.stats
    clock_steps = [stats.clock_steps]

    def record(t: float, raw: Sequence[float], accel: Sequence[float], v_wheel: float, vdot_wheel: float,
               ratio: float, measure: bool, anchor: Sequence[float] | None) -> None:
        for key, value in (("t", t), ("gyro", tuple(raw)), ("accel", tuple(accel)), ("v_wheel", v_wheel),
                           ("vdot_wheel", vdot_wheel), ("crown", ratio), ("measure", measure),
                           ("anchor_bias", nan3 if anchor is None else tuple(anchor)),
                           ("open_until", (aux[A_OPEN_ROLL], aux[A_OPEN_PITCH])), ("roll", bekf.roll),
                           ("pitch", bekf.pitch), ("restart", stats.clock_steps != clock_steps[0])):
            rows[key].append(value)
        clock_steps[0] = stats.clock_steps

    pipeline.bias_ekf_inputs = record
    return rows


def extract_bias_run(run: RunData) -> BiasRunData:
    """The default filter's inputs over a run (``tuning.extract_run(..., record_bias=True)`` recorded them in the
    same pipeline pass), with the run's reference at its steps."""
    rows = run.bias_rows
    if rows is None:
        raise ValueError(f"{run.name}: the run was read without the default filter's inputs (record_bias)")
    if not rows["t"]:
        raise ValueError(f"{run.name}: the default filter took no sample")
    inputs = {k: np.array(rows[k], dtype=bool if k in ("measure", "restart") else float) for k in INPUT_KEYS}
    t = inputs["t"]
    i, j = match_times(t, run.t)
    ref_roll = np.full(t.size, math.nan)
    ref_roll[i] = run.ref_roll[j]
    ref_pitch = None
    if run.ref_pitch is not None:
        ref_pitch = np.full(t.size, math.nan)
        ref_pitch[i] = run.ref_pitch[j]
    return BiasRunData(run.name, inputs, np.array(rows["roll"]), ref_roll, ref_pitch)


def bias_run_mse(run: BiasRunData, params: Sequence[BiasEkfParams], gravity: float, skip_s: float = 5.0,
                 use_pitch: bool = False, lean_rate_term: bool = True,
                 progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Objective of one run for each parameter set (M,): roll MSE in deg^2 (+ pitch MSE with use_pitch)."""
    bank = AttitudeBiasEKFBank(params, gravity, lean_rate_term=lean_rate_term)
    m = bank.size
    t_from = run.t[0] + skip_s
    refs = [run.ref_roll] + ([run.ref_pitch] if use_pitch and run.ref_pitch is not None else [])
    sse = np.zeros((len(refs), m))
    counts = [0] * len(refs)

    def on_chunk(start: int, stop: int, out: np.ndarray, accepted: np.ndarray) -> None:
        ok = accepted & (run.t[start:stop] >= t_from)
        for k, ref in enumerate(refs):
            use = ok & np.isfinite(ref[start:stop])
            if use.any():
                err = (out[use, k, :] - ref[start:stop][use, None]) * _DEG
                sse[k] += (err * err).sum(axis=0)
                counts[k] += int(use.sum())
        if progress is not None:
            progress((stop - start) * m)

    bank.run(**run.inputs, on_chunk=on_chunk)
    if counts[0] == 0:
        raise ValueError(f"{run.name}: no sample with a reference after the first {skip_s:g} s")
    return sum(sse[k] / counts[k] for k in range(len(refs)) if counts[k])


@dataclass
class BiasTuneResult:
    stage1: StageResult  # (gyro_noise deg/sqrt(s), accel_scale)
    stage2: StageResult  # (roll_bias_walk, bias_walk) deg/s/sqrt(s)
    params: BiasEkfParams  # the configured parameters with the best values
    gyro_noise_dps: float
    accel_scale: float
    roll_bias_walk_dps: float
    bias_walk_dps: float
    objective: float  # deg^2
    configured_objective: float  # deg^2, the configured parameters
    run_names: list[str]


def _evaluate(runs: Sequence[BiasRunData], params: list[BiasEkfParams], gravity: float, skip_s: float,
              use_pitch: bool, lean_rate_term: bool, label: str, stream: TextIO | None, quiet: bool
              ) -> tuple[np.ndarray, np.ndarray]:
    total = len(params) * sum(r.n for r in runs)
    bar = None if quiet else ProgressBar(label, total, stream)
    done = [0]

    def progress(n: int) -> None:
        done[0] += n
        if bar is not None:
            bar.update(done[0])

    per_run = np.array([bias_run_mse(r, params, gravity, skip_s, use_pitch, lean_rate_term, progress) for r in runs])
    if bar is not None:
        bar.close()
    return per_run.mean(axis=0), per_run


def tune_bias_ekf(runs: Sequence[BiasRunData], base: BiasEkfParams, gyro_noise_dps: np.ndarray,
                  accel_scale: np.ndarray, roll_bias_walk_dps: np.ndarray, bias_walk_dps: np.ndarray,
                  gravity: float, skip_s: float = 5.0, use_pitch: bool = False, lean_rate_term: bool = True,
                  jobs: int = 1, stream: TextIO | None = None, quiet: bool = False) -> BiasTuneResult:
    """Stage 1 over (gyro_noise, accel_scale), then stage 2 over the bias walks at the stage-1 optimum."""
    set_kernel_threads(jobs)
    rad = math.radians
    common = (gravity, skip_s, use_pitch, lean_rate_term)
    obj0, _ = _evaluate(runs, [base], *common, "configured       ", stream, True)
    grid1 = [(a, b) for a in gyro_noise_dps for b in accel_scale]
    params1 = [dataclasses.replace(base, gyro_noise=rad(a), accel_noise=tuple(b * v for v in base.accel_noise))
               for a, b in grid1]
    obj1, per1 = _evaluate(runs, params1, *common, "stage 1 (noise)  ", stream, quiet)
    shape1 = (len(gyro_noise_dps), len(accel_scale))
    s1 = StageResult(("gyro_noise", "accel_scale"), np.asarray(gyro_noise_dps), np.asarray(accel_scale),
                     obj1.reshape(shape1), per1.reshape((len(runs), *shape1)))
    g_best, k_best, _ = s1.best
    best1 = dataclasses.replace(base, gyro_noise=rad(g_best), accel_noise=tuple(k_best * v for v in base.accel_noise))
    grid2 = [(a, b) for a in roll_bias_walk_dps for b in bias_walk_dps]
    params2 = [dataclasses.replace(best1, roll_bias_walk=rad(a), bias_walk=rad(b)) for a, b in grid2]
    obj2, per2 = _evaluate(runs, params2, *common, "stage 2 (biases) ", stream, quiet)
    shape2 = (len(roll_bias_walk_dps), len(bias_walk_dps))
    s2 = StageResult(("roll_bias_walk", "bias_walk"), np.asarray(roll_bias_walk_dps), np.asarray(bias_walk_dps),
                     obj2.reshape(shape2), per2.reshape((len(runs), *shape2)))
    rb_best, b_best, best = s2.best
    params = dataclasses.replace(best1, roll_bias_walk=rad(rb_best), bias_walk=rad(b_best))
    return BiasTuneResult(s1, s2, params, g_best, k_best, rb_best, b_best, best, float(obj0[0]),
                          [r.name for r in runs])


def format_bias_snippet(result: BiasTuneResult, skip_s: float, imu_delay_s: float | None = None) -> str:
    """Ready-to-paste ``estimator.extended`` block (the keys of config/motoekf.yaml)."""
    def num(v: float) -> str:
        return _yaml_float(float(f"{v:.6g}"))

    accel = ", ".join(num(v) for v in result.params.accel_noise)
    text = (
        f"# motoekf tune --model extended: {len(result.run_names)} run(s) ({', '.join(result.run_names)}), "
        f"skip {skip_s:g} s, objective {result.objective:.6g} deg^2 (RMSE {math.sqrt(result.objective):.4g} deg; "
        f"configured {math.sqrt(result.configured_objective):.4g} deg)\n"
        "estimator:\n"
        "  extended:\n"
        f"    gyro_noise_dps_per_rt_s: {num(result.gyro_noise_dps)}  # roll/pitch random walk\n"
        f"    model_error_mps2: [{accel}]  # eq. (6) model error x, y, z\n"
        f"    roll_bias_walk_dps_per_rt_s: {num(result.roll_bias_walk_dps)}\n"
        f"    bias_walk_dps_per_rt_s: {num(result.bias_walk_dps)}  # pitch-rate bias\n"
    )
    if imu_delay_s is not None:
        text += f"    imu_delay_s: {imu_delay_s:.3f}  # s, best-fit lag of the default filter\n"
    return text


def write_bias_results_csv(result: BiasTuneResult, path: Path) -> None:
    """Every grid point of both stages: stage, the four values, objective_deg2, one column per run."""
    names = result.run_names
    lines = ["stage,gyro_noise_dps_per_rt_s,accel_scale,roll_bias_walk_dps_per_rt_s,bias_walk_dps_per_rt_s,"
             "objective_deg2," + ",".join(f"mse_{i}_{n}" for i, n in enumerate(names))]
    s1, s2 = result.stage1, result.stage2
    for i, a in enumerate(s1.a):
        for j, b in enumerate(s1.b):
            per = ",".join(f"{v:.9g}" for v in s1.per_run[:, i, j])
            lines.append(f"1,{a:.9g},{b:.9g},,,{s1.values[i, j]:.9g},{per}")
    for i, a in enumerate(s2.a):
        for j, b in enumerate(s2.b):
            per = ",".join(f"{v:.9g}" for v in s2.per_run[:, i, j])
            lines.append(f"2,{result.gyro_noise_dps:.9g},{result.accel_scale:.9g},{a:.9g},{b:.9g},"
                         f"{s2.values[i, j]:.9g},{per}")
    path.write_text("\n".join(lines) + "\n")


def compiler_note() -> str:
    """'' with numba, else the note tune prints (the bank runs as Python)."""
    why = numba_missing_reason()
    return f"note: the filter bank runs as plain Python, one member after the other (much slower): {why}" if why else ""


@dataclass(frozen=True)
class PickCheck:
    """What a set of parameters gives through the whole pipeline (monitors and Valid included) on the runs."""

    label: str
    roll_rmse_deg: float  # over every sample with a reference, skip_s after each run's start
    valid_pct: float  # share of those samples flagged valid
    within_3sigma_pct: float  # share of the valid ones with |roll error| <= 3 RollStd
    valid_wrong_s: float  # seconds flagged valid while |roll error| > 5 deg


def check_pick(specs: Sequence[Any], runs: Sequence[RunData], config: Any, label: str, params: BiasEkfParams,
               skip_s: float) -> PickCheck:
    """Replay every run's log through a pipeline whose default filter has ``params`` (the rest of ``config``
    as it is) and score what a user gets: accuracy, honesty of the std and availability.

    The runs' references line up with the pipeline's results one to one (``tuning.extract_run`` built them
    from the same pass over the same frames)."""
    from ..attitude_pipeline import VALID, AttitudePipeline
    from .tuning import pipeline_results

    sq = n = valid = within = 0
    wrong_s = 0.0
    for spec, run in zip(specs, runs, strict=True):
        pipeline = AttitudePipeline(dataclasses.replace(config, bias_ekf=params))
        keep = frozenset(pipeline.decoder.frame_ids) if pipeline.e2e is not None else frozenset()
        k, prev_t = 0, math.nan
        for _, _, _, r in pipeline_results(pipeline, spec.log, None, keep):
            if r is None:
                continue
            if k >= run.n:
                break
            ref, i = run.ref_roll[k], k
            k += 1
            dt = min(max(r.t - prev_t, 0.0), 0.1) if prev_t == prev_t else 0.0
            prev_t = r.t
            if not (math.isfinite(ref) and run.t[i] >= run.t[0] + skip_s):
                continue
            err = abs(r.roll - ref) * _DEG
            sq += err * err
            n += 1
            if r.status & VALID:
                valid += 1
                within += err <= 3.0 * r.roll_std * _DEG
                wrong_s += dt if err > 5.0 else 0.0
    if n == 0:
        raise ValueError("no sample with a reference to check the pick on")
    return PickCheck(label, math.sqrt(sq / n), 100.0 * valid / n, 100.0 * within / max(valid, 1), wrong_s)


def pick_params(result: BiasTuneResult, base: BiasEkfParams) -> BiasEkfParams:
    """The parameters of a tuning result (the configured ones with its four values)."""
    return dataclasses.replace(base, gyro_noise=math.radians(result.gyro_noise_dps),
                               accel_noise=tuple(result.accel_scale * a for a in base.accel_noise),
                               roll_bias_walk=math.radians(result.roll_bias_walk_dps),
                               bias_walk=math.radians(result.bias_walk_dps))


def format_pick_checks(checks: Sequence[PickCheck]) -> str:
    """The table of check_pick's results, and a warning when the pick trades availability or honesty."""
    lines = ["through the whole pipeline (monitors and Valid included):",
             f"  {'':12s} {'roll RMSE':>10s} {'valid':>8s} {'in 3 sigma':>11s} {'valid, err>5':>13s}"]
    for c in checks:
        lines.append(f"  {c.label:12s} {c.roll_rmse_deg:9.3f}° {c.valid_pct:7.1f}% {c.within_3sigma_pct:10.1f}% "
                     f"{c.valid_wrong_s:11.2f} s")
    if len(checks) == 2:
        configured, pick = checks
        if pick.valid_pct < configured.valid_pct - 5.0 or pick.within_3sigma_pct < 95.0 or (
                pick.valid_wrong_s > configured.valid_wrong_s):
            lines.append("  note: the pick is more accurate but less available or less honest than the configured "
                         "values (valid share, errors within 3 sigma, valid while wrong): weigh it before using it")
    return "\n".join(lines)
