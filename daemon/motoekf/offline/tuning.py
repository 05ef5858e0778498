"""``motoekf tune``: the paper's two-stage tuning of the EKF (section 4, eq. 16-18, Fig. 6).

Each RUN is a recorded log and a reference roll: ``LOG:TRUTH.csv`` (a simulator truth CSV,
joined on the sample times) or just ``LOG``, in which case the reference is the optical
telemeter roll of eq. (1), phi = atan((d1 - d2) / L), decoded from the same log.

Stage 1: a log grid over q ((rad/s)^2) and r ((m/s^2)^2) with Kq = Kr = 1 (eq. 16).
Stage 2: q, r fixed at the stage-1 optimum, a log grid over Kq and Kr (eq. 18).
Objective: the mean over runs of the roll MSE in deg^2 (``--pitch``: plus the pitch MSE for
runs whose reference has pitch), over the samples the filter accepted, at least ``--skip``
seconds after the run's first sample, where the reference is finite.
IMU delay: the default filter (estimator.extended, its output lead set to 0) runs once through
the pipeline over each log; the lag (0 .. 0.15 s) that best fits its valid roll to the
reference, pooled over the runs (offline/delay_estimation.py), is ``estimator.extended.imu_delay_s``.

The estimator inputs come from the live pipeline's decoder and sample assembler, once per
run; every grid point of a stage is then one member of an ``AttitudeEKFBank`` and all of them
advance together through the samples: compiled with numba (``motoekf[fast]``) on ``--jobs``
threads, else as Python with runs (and slices of the grid) in ``--jobs`` processes.

``--model extended`` tunes motoekf's default filter instead (offline/bias_tuning.py).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..bus.can_log import LogError, LogStats, read_log
from ..bus.frame_keys import message_key
from ..config import DEFAULT_CONFIG, ConfigError, load_config
from ..config.command_files import OutputError, check_outputs, input_problem
from ..estimation.attitude_ekf import STANDARD_GRAVITY, EkfParams
from ..exit_codes import EX_CANTCREAT, EX_CONFIG, EX_DATAERR, EX_NOINPUT, EX_USAGE
from .accuracy import load_csv_columns, match_times
from .attitude_ekf_bank import AttitudeEKFBank
from .batch_replay import decoded_frames
from .delay_estimation import DEFAULT_LAG_STEP_S, DEFAULT_MAX_LAG_S, LagFit, pooled_best_fit_lag
from .jit_compiler import numba_missing_reason, set_kernel_threads
from .progress_bar import ProgressBar

DEFAULT_TELEMETER_LEFT = "OPTICAL_TELEMETER.DistLeft"
DEFAULT_TELEMETER_RIGHT = "OPTICAL_TELEMETER.DistRight"
DEFAULT_TELEMETER_SPACING_M = 0.40
_DEG = 180.0 / math.pi
_LENGTH_UNITS = {"m": 1.0, "": 1.0, "cm": 0.01, "mm": 0.001}


class RunArgumentError(ValueError):
    """A RUN argument that cannot be used (syntax, missing file, no reference)."""

    def __init__(self, message: str, exit_code: int = EX_USAGE) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True)
class RunSpec:
    """One tuning run: a CAN log and optionally a truth CSV (else the telemeter reference)."""

    log: Path
    truth: Path | None = None

    @property
    def name(self) -> str:
        return self.log.name


def parse_run(text: str) -> RunSpec:
    """``LOG`` or ``LOG:TRUTH.csv`` -> RunSpec; RunArgumentError if malformed or a file is missing."""
    if not text:
        raise RunArgumentError("empty RUN argument (expected LOG or LOG:TRUTH.csv)")
    if Path(text).is_file():
        log, truth = text, ""
    elif ":" in text:
        log, _, truth = text.rpartition(":")
        if not log or not truth:
            raise RunArgumentError(f"RUN {text!r}: expected LOG or LOG:TRUTH.csv (empty part around ':')")
    else:
        log, truth = text, ""
    for path, what in ((log, "log file"), (truth, "truth CSV")):
        if path and not Path(path).is_file():
            problem = input_problem(path, what) or f"{path}: not a regular file"
            raise RunArgumentError(f"RUN {text!r}: {problem}", EX_NOINPUT)
    return RunSpec(Path(log), Path(truth) if truth else None)


# --- reference roll -------------------------------------------------------------------------


def telemeter_roll(d1: np.ndarray | float, d2: np.ndarray | float, spacing_m: float = DEFAULT_TELEMETER_SPACING_M
                   ) -> np.ndarray:
    """Roll (rad) from the left/right telemeter distances d1, d2 (m) L apart (m): eq. (1)."""
    if not spacing_m > 0:
        raise ValueError(f"telemeter spacing must be > 0 m, got {spacing_m!r}")
    return np.arctan((np.asarray(d1, dtype=float) - np.asarray(d2, dtype=float)) / spacing_m)


@dataclass
class RunData:
    """The paper filter's inputs over one run (what the pipeline gave it, one row per sample) and its reference."""

    name: str
    t: np.ndarray  # (N,) s, host time of each sample
    gyro: np.ndarray  # (N, 3) rad/s, body axes, minus the pipeline's standstill gyro-bias estimate
    accel: np.ndarray  # (N, 3) m/s^2, specific force, body axes
    speed: np.ndarray  # (N,) m/s
    accel_long: np.ndarray  # (N,) m/s^2
    fed: np.ndarray  # (N,) bool: the pipeline stepped the paper's filter (not: IMU stale, inputs lost or rejected)
    measured: np.ndarray  # (N,) bool: with a measurement update (a believable speed)
    restart: np.ndarray  # (N,) bool: the pipeline restarted (host clock stepped back) since the previous sample
    crown: np.ndarray  # (N,) crown/rolling radius of the speed source (lean correction of V), 0 = none
    ref_roll: np.ndarray  # (N,) rad, NaN where no reference
    ref_pitch: np.ndarray | None  # (N,) rad or None (telemeter reference)
    reference: str  # "truth" or "telemeter"
    # the default filter's inputs from the same pass (bias_tuning.record_bias_ekf_inputs), when asked for
    bias_rows: dict[str, list[Any]] | None = None

    @property
    def n(self) -> int:
        return len(self.t)


def _signal_spec(db: Any, text: str, what: str) -> tuple[int, str, float]:
    msg_name, sep, sig_name = text.partition(".")
    if not sep:
        raise RunArgumentError(f"{what}: expected MESSAGE.SIGNAL, got {text!r}")
    try:
        msg = db.get_message_by_name(msg_name)
        sig = msg.get_signal_by_name(sig_name)
    except KeyError:
        raise RunArgumentError(f"{what}: {text} is not in the DBC") from None
    unit = (sig.unit or "").strip().lower()
    if unit not in _LENGTH_UNITS:
        raise RunArgumentError(f"{what}: unit {sig.unit!r} of {text} is not a length (m, cm, mm)")
    return message_key(msg), sig_name, _LENGTH_UNITS[unit]  # the key decoded_frames gives (extended or not)


def pipeline_results(pipeline: Any, log: str | Path, stats: LogStats | None = None,
                     keep: frozenset[int] = frozenset()) -> Iterator[tuple[float, int, bytes | None, Any]]:
    """Every frame of a log as (t, frame ID, its data if the ID is in ``keep`` else None, the pipeline's
    AttitudeResult or None), the pipeline stepped as ``AttitudePipeline.assemble`` would (frames that decode to
    nothing or carry no usable time are not given to it)."""
    from ..attitude_pipeline import MAX_ABS_TIMESTAMP_S

    process = pipeline.process_decoded
    for t, arb, data, values in decoded_frames(pipeline, log, stats, keep):
        result = None
        if values is not None and -MAX_ABS_TIMESTAMP_S <= t <= MAX_ABS_TIMESTAMP_S:
            result = process(t, arb, values, data or b"")
        yield t, arb, data, result


def _truth_reference(spec: RunSpec, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The truth CSV's roll and pitch (rad; pitch None without a pitch_deg column) at the sample times t (s), joined
    within 1 ms (NaN where no row matches)."""
    assert spec.truth is not None
    try:
        truth = load_csv_columns(spec.truth, ("t", "roll_deg"))
    except (OSError, ValueError) as exc:
        raise RunArgumentError(f"{spec.truth}: {exc}", EX_DATAERR) from None
    i_est, i_ref = match_times(t, truth["t"])
    if i_est.size == 0:
        raise RunArgumentError(f"{spec.truth}: no truth sample matches the times of {spec.log} (within 1 ms)",
                               EX_DATAERR)
    out: list[np.ndarray | None] = []
    for column in ("roll_deg", "pitch_deg"):
        ref = None
        if column in truth:
            ref = np.full(len(t), math.nan)
            ref[i_est] = np.radians(truth[column][i_ref])
        out.append(ref)
    assert out[0] is not None
    return out[0], out[1]


def extract_run(
    spec: RunSpec,
    config_path: str | Path = DEFAULT_CONFIG,
    telemeter_left: str = DEFAULT_TELEMETER_LEFT,
    telemeter_right: str = DEFAULT_TELEMETER_RIGHT,
    telemeter_spacing_m: float = DEFAULT_TELEMETER_SPACING_M,
    record_bias: bool = False,
) -> RunData:
    """One log through the pipeline (``AttitudePipeline.paper_ekf_inputs`` records what its paper filter got,
    after the E2E and input checks) and the run's reference roll at each sample; ``record_bias``: the
    default filter's inputs too, from the same pass (``bias_rows``, for ``bias_tuning.extract_bias_run``)."""
    from ..attitude_pipeline import AttitudePipeline
    from .bias_tuning import record_bias_ekf_inputs

    config = load_config(config_path)
    pipeline = AttitudePipeline(config)
    bias_rows = record_bias_ekf_inputs(pipeline) if record_bias else None
    fed: list[tuple[float, ...] | None] = [None]

    def record(t: float, gyro: Sequence[float], accel: Sequence[float], v_wheel: float, vdot_wheel: float,
               ratio: float, measure: bool) -> None:
        fed[0] = (t, *gyro, *accel, v_wheel, vdot_wheel, ratio if measure else 0.0, True, measure)

    pipeline.paper_ekf_inputs = record
    want_tel = spec.truth is None
    tel_msgs: dict[int, Any] = {}
    if want_tel:
        db = config.db
        left = _signal_spec(db, telemeter_left, "telemeter left")
        right = _signal_spec(db, telemeter_right, "telemeter right")
        tel_msgs = {fid: db.get_message_by_frame_id(fid) for fid in {left[0], right[0]}}
    keep = frozenset(tel_msgs) | (frozenset(pipeline.decoder.frame_ids) if pipeline.e2e is not None else frozenset())
    d_latest = {"l": math.nan, "r": math.nan}
    rows: list[tuple[float, ...]] = []
    restarts: list[bool] = []
    clock_steps = 0
    tel: list[tuple[float, float]] = []
    stats = LogStats()
    for _, arb, data, result in pipeline_results(pipeline, spec.log, stats, keep):
        if data is not None and arb in tel_msgs:
            try:
                tel_values = tel_msgs[arb].decode(data, decode_choices=False)
            except Exception:  # noqa: BLE001 - a bad telemeter frame just leaves the last value
                tel_values = {}
            if arb == left[0] and left[1] in tel_values:
                d_latest["l"] = float(tel_values[left[1]]) * left[2]
            if arb == right[0] and right[1] in tel_values:
                d_latest["r"] = float(tel_values[right[1]]) * right[2]
        if result is None:
            continue
        row, fed[0] = fed[0], None
        rows.append(row if row is not None else (result.t, *([0.0] * 9), False, False))  # not given to the filter
        restarts.append(pipeline.stats.clock_steps != clock_steps)
        clock_steps = pipeline.stats.clock_steps
        if want_tel:
            tel.append((d_latest["l"], d_latest["r"]))
    if not rows:
        raise RunArgumentError(f"{spec.log}: no estimator sample (no {config.trigger} frames decoded)", EX_DATAERR)
    arr = np.array([r[:10] for r in rows], dtype=float)
    t = arr[:, 0]
    if spec.truth is not None:
        ref_roll, ref_pitch = _truth_reference(spec, t)
        reference = "truth"
    else:
        d = np.array(tel, dtype=float)
        if not np.isfinite(d).all(axis=1).any():
            raise RunArgumentError(
                f"{spec.log}: no truth CSV given (RUN is LOG:TRUTH.csv) and the log has no "
                f"{telemeter_left} / {telemeter_right} frames for the eq. (1) reference", EX_DATAERR)
        ref_roll, ref_pitch = telemeter_roll(d[:, 0], d[:, 1], telemeter_spacing_m), None
        reference = "telemeter"
    return RunData(
        name=spec.name, t=t, gyro=arr[:, 1:4].copy(), accel=arr[:, 4:7].copy(), speed=arr[:, 7].copy(),
        accel_long=arr[:, 8].copy(), crown=arr[:, 9].copy(), fed=np.array([r[10] for r in rows], dtype=bool),
        measured=np.array([r[11] for r in rows], dtype=bool), restart=np.array(restarts, dtype=bool),
        ref_roll=ref_roll, ref_pitch=ref_pitch,
        reference=reference, bias_rows=bias_rows,
    )


# --- objective ------------------------------------------------------------------------------


def objective_mask(run: RunData, accepted: np.ndarray, skip_s: float) -> np.ndarray:
    """Samples that count in the MSE: fed and accepted, >= skip_s after the first sample, reference finite."""
    return accepted & (run.t >= run.t[0] + skip_s) & np.isfinite(run.ref_roll)


def run_mse(
    run: RunData,
    q: np.ndarray,
    r: np.ndarray,
    kq: np.ndarray,
    kr: np.ndarray,
    params: EkfParams,
    gravity: float = STANDARD_GRAVITY,
    skip_s: float = 5.0,
    use_pitch: bool = False,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """Objective of one run for each parameter set (M,): roll MSE in deg^2 (+ pitch MSE with use_pitch).

    All M sets run as one ``AttitudeEKFBank``; squared errors are accumulated chunk by chunk.
    """
    bank = AttitudeEKFBank(q, r, kq, kr, params=params, gravity=gravity)
    m = bank.size
    t_from = run.t[0] + skip_s
    ref_r = run.ref_roll
    pitch = use_pitch and run.ref_pitch is not None
    ref_p = run.ref_pitch if pitch else None
    sse = np.zeros(m)
    sse_p = np.zeros(m)
    counts = [0, 0]

    def on_chunk(start: int, stop: int, states: np.ndarray, accepted: np.ndarray) -> None:
        ok = accepted & (run.t[start:stop] >= t_from)
        ok_r = ok & np.isfinite(ref_r[start:stop])
        if ok_r.any():
            err = (states[ok_r, 0, :] - ref_r[start:stop][ok_r, None]) * _DEG
            sse[:] += (err * err).sum(axis=0)
            counts[0] += int(ok_r.sum())
        if ref_p is not None:
            ok_p = ok & np.isfinite(ref_p[start:stop])
            if ok_p.any():
                err = (states[ok_p, 1, :] - ref_p[start:stop][ok_p, None]) * _DEG
                sse_p[:] += (err * err).sum(axis=0)
                counts[1] += int(ok_p.sum())
        if progress is not None:
            progress((stop - start) * m)

    bank.run(run.t, run.gyro, run.accel, run.speed, run.accel_long, measure=run.measured,
             feed=run.fed, crown=run.crown, on_chunk=on_chunk, restart=run.restart)
    n_r, n_p = counts
    if n_r == 0:
        raise ValueError(f"{run.name}: no sample with a reference after the first {skip_s:g} s")
    out = sse / n_r
    if n_p:
        out = out + sse_p / n_p
    return out


# --- parallel evaluation --------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(runs: list[RunData], counter: Any) -> None:
    _WORKER["runs"] = runs
    _WORKER["counter"] = counter


def _worker_progress(n: int) -> None:
    counter = _WORKER.get("counter")
    if counter is not None:
        with counter.get_lock():
            counter.value += n


def _eval_unit(i_run: int, q: np.ndarray, r: np.ndarray, kq: np.ndarray, kr: np.ndarray, params: EkfParams,
               gravity: float, skip_s: float, use_pitch: bool) -> np.ndarray:
    run = _WORKER["runs"][i_run]
    return run_mse(run, q, r, kq, kr, params, gravity, skip_s, use_pitch, _worker_progress)


def _extract_unit(spec: RunSpec, config_path: str, left: str, right: str, spacing: float,
                  record_bias: bool) -> RunData:
    return extract_run(spec, config_path, left, right, spacing, record_bias)


class Evaluator:
    """Evaluates the objective of a parameter grid over runs, in-process or in a process pool."""

    def __init__(self, runs: list[RunData], params: EkfParams, gravity: float, skip_s: float, use_pitch: bool,
                 jobs: int, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.runs, self.params, self.gravity = runs, params, gravity
        self.skip_s, self.use_pitch, self.jobs = skip_s, use_pitch, max(1, jobs)
        self.stream, self.quiet = stream, quiet
        self._pool: cf.ProcessPoolExecutor | None = None
        self._counter: Any = None
        # with numba the bank runs its members on ``jobs`` threads in this process (no pool: no
        # pickling, one compile); without it, runs and slices of the grid go to ``jobs`` processes
        self.compiled = not numba_missing_reason()
        if self.compiled:
            set_kernel_threads(self.jobs)
        elif self.jobs > 1:
            ctx = mp.get_context()
            self._counter = ctx.Value("q", 0)
            self._pool = cf.ProcessPoolExecutor(self.jobs, mp_context=ctx, initializer=_init_worker,
                                                initargs=(runs, self._counter))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def evaluate(self, q: np.ndarray, r: np.ndarray, kq: np.ndarray, kr: np.ndarray, label: str
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(objective (M,), per-run objective (R, M)) for the parameter sets (q, r, kq, kr), each (M,)."""
        m = len(q)
        total = m * sum(run.n for run in self.runs)
        bar = None if self.quiet else ProgressBar(label, total, self.stream)
        per_run = np.empty((len(self.runs), m))
        if self._pool is None:
            done = [0]

            def progress(n: int) -> None:
                done[0] += n
                if bar is not None:
                    bar.update(done[0])

            for i, run in enumerate(self.runs):
                per_run[i] = run_mse(run, q, r, kq, kr, self.params, self.gravity, self.skip_s, self.use_pitch,
                                     progress)
        else:
            # split the grid so that every process has work even with fewer runs than jobs
            parts = max(1, math.ceil(self.jobs / len(self.runs)))
            slices = [s for s in np.array_split(np.arange(m), parts) if s.size]
            with self._counter.get_lock():
                self._counter.value = 0
            futures = {}
            for i in range(len(self.runs)):
                for sl in slices:
                    fut = self._pool.submit(_eval_unit, i, q[sl], r[sl], kq[sl], kr[sl], self.params, self.gravity,
                                            self.skip_s, self.use_pitch)
                    futures[fut] = (i, sl)
            pending = set(futures)
            while pending:
                _, pending = cf.wait(pending, timeout=0.2)
                if bar is not None:
                    bar.update(self._counter.value)
            for fut, (i, sl) in futures.items():
                per_run[i, sl] = fut.result()
        if bar is not None:
            bar.close()
        return per_run.mean(axis=0), per_run


def load_runs(specs: Sequence[RunSpec], config_path: str | Path, jobs: int, left: str = DEFAULT_TELEMETER_LEFT,
              right: str = DEFAULT_TELEMETER_RIGHT, spacing_m: float = DEFAULT_TELEMETER_SPACING_M,
              record_bias: bool = False) -> list[RunData]:
    """Extract the samples of every run (in ``jobs`` processes when there are several runs)."""
    if jobs <= 1 or len(specs) <= 1:
        return [extract_run(s, config_path, left, right, spacing_m, record_bias) for s in specs]
    with cf.ProcessPoolExecutor(min(jobs, len(specs))) as pool:
        futures = [pool.submit(_extract_unit, s, str(config_path), left, right, spacing_m, record_bias)
                   for s in specs]
        return [f.result() for f in futures]


# --- the two stages -------------------------------------------------------------------------


def log_grid(lo: float, hi: float, n: int) -> np.ndarray:
    """n log-spaced values from lo to hi (both > 0) inclusive."""
    if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"grid bounds must be positive finite numbers, got {lo!r}, {hi!r}")
    if n < 1:
        raise ValueError(f"grid size must be >= 1, got {n}")
    if n == 1:
        return np.array([math.sqrt(lo * hi)])
    return np.logspace(math.log10(lo), math.log10(hi), n)


@dataclass
class StageResult:
    """Objective over a 2-D grid: values[i, j] at (a[i], b[j])."""

    names: tuple[str, str]
    a: np.ndarray
    b: np.ndarray
    values: np.ndarray  # (len(a), len(b)), deg^2
    per_run: np.ndarray  # (R, len(a), len(b))

    @property
    def best_index(self) -> tuple[int, int]:
        flat = int(np.nanargmin(self.values))
        i, j = np.unravel_index(flat, self.values.shape)
        return int(i), int(j)

    @property
    def best(self) -> tuple[float, float, float]:
        i, j = self.best_index
        return float(self.a[i]), float(self.b[j]), float(self.values[i, j])


@dataclass
class TuneResult:
    stage1: StageResult
    stage2: StageResult
    q: float
    r: float
    kq: float
    kr: float
    objective: float  # deg^2
    run_names: list[str]


def tune(runs: list[RunData], q_grid: np.ndarray, r_grid: np.ndarray, kq_grid: np.ndarray, kr_grid: np.ndarray,
         params: EkfParams | None = None, gravity: float = STANDARD_GRAVITY, skip_s: float = 5.0,
         use_pitch: bool = False, jobs: int = 1, stream: TextIO | None = None, quiet: bool = False) -> TuneResult:
    """Stage 1 over (q, r) with Kq = Kr = 1, then stage 2 over (Kq, Kr) at the best (q, r)."""
    params = params or EkfParams()
    with Evaluator(runs, params, gravity, skip_s, use_pitch, jobs, stream, quiet) as ev:
        qq, rr = np.meshgrid(q_grid, r_grid, indexing="ij")
        ones = np.ones(qq.size)
        obj, per = ev.evaluate(qq.ravel(), rr.ravel(), ones, ones, "stage 1 (q, r)  ")
        shape = qq.shape
        s1 = StageResult(("q", "r"), np.asarray(q_grid), np.asarray(r_grid), obj.reshape(shape),
                         per.reshape((len(runs), *shape)))
        q_best, r_best, _ = s1.best
        kk, ll = np.meshgrid(kq_grid, kr_grid, indexing="ij")
        m = kk.size
        obj2, per2 = ev.evaluate(np.full(m, q_best), np.full(m, r_best), kk.ravel(), ll.ravel(),
                                 "stage 2 (Kq, Kr)")
        shape2 = kk.shape
        s2 = StageResult(("Kq", "Kr"), np.asarray(kq_grid), np.asarray(kr_grid), obj2.reshape(shape2),
                         per2.reshape((len(runs), *shape2)))
    kq_best, kr_best, best = s2.best
    return TuneResult(s1, s2, q_best, r_best, kq_best, kr_best, best, [run.name for run in runs])


# --- IMU delay ------------------------------------------------------------------------------


def default_filter_roll(log: str | Path, config_path: str | Path = DEFAULT_CONFIG) -> tuple[np.ndarray, np.ndarray]:
    """(t (s), roll (rad)) of the default filter over a log, through the pipeline, without its IMU-delay lead.

    ``estimator.model`` is taken as ``extended`` and ``estimator.extended.imu_delay_s`` as 0; roll is
    NaN where the sample is not valid (stale, converging, rejected, degraded).
    """
    from ..attitude_pipeline import AttitudePipeline
    from .replay import run_frames

    config = load_config(config_path)
    config = dataclasses.replace(config, model="extended",
                                 bias_ekf=dataclasses.replace(config.bias_ekf, output_lead_s=0.0))
    results = [(r.t, r.roll if r.valid else math.nan)
               for r in run_frames(AttitudePipeline(config), read_log(log, LogStats()))]
    arr = np.array(results, dtype=float).reshape(-1, 2)
    return arr[:, 0].copy(), arr[:, 1].copy()


def estimate_imu_delay(runs: Sequence[RunData], logs: Sequence[str | Path], config_path: str | Path = DEFAULT_CONFIG,
                       skip_s: float = 5.0, jobs: int = 1, max_lag_s: float = DEFAULT_MAX_LAG_S,
                       step_s: float = DEFAULT_LAG_STEP_S) -> LagFit:
    """IMU delay (s): best-fit lag of the default filter (no lead) behind each run's reference roll, pooled.

    One pipeline pass per log (in ``jobs`` processes); the reference counts from ``skip_s`` after the
    run's first sample. ValueError if no valid estimate meets the reference.
    """
    if jobs <= 1 or len(logs) <= 1:
        estimates = [default_filter_roll(log, config_path) for log in logs]
    else:
        with cf.ProcessPoolExecutor(min(jobs, len(logs))) as pool:
            futures = [pool.submit(default_filter_roll, str(log), str(config_path)) for log in logs]
            estimates = [f.result() for f in futures]
    segments = []
    for run, (t, roll) in zip(runs, estimates, strict=True):
        ref = np.where(run.t >= run.t[0] + skip_s, run.ref_roll, math.nan)
        segments.append((t, roll, run.t, ref))
    return pooled_best_fit_lag(segments, max_lag_s, step_s)


def format_imu_delay(fit: LagFit, n_runs: int) -> str:
    """The line ``motoekf tune`` prints for the IMU delay (RMSEs in deg)."""
    return (f"IMU delay: {fit.lag_s:.3f} s (best-fit lag of the default filter against the reference over "
            f"{n_runs} run(s); roll RMSE {fit.rmse_at_0 * _DEG:.2f} -> {fit.rmse_at_lag * _DEG:.2f} deg)")


# --- output ---------------------------------------------------------------------------------


def _yaml_float(v: float) -> str:
    """A float YAML 1.1 (PyYAML) reads as a float: always with a '.' and a signed exponent."""
    text = repr(float(v))
    if "e" in text or "E" in text:
        mant, _, exp = text.lower().partition("e")
        if "." not in mant:
            mant += ".0"
        sign = "-" if exp.startswith("-") else "+"
        return f"{mant}e{sign}{exp.lstrip('+-').zfill(2)}"
    return text if "." in text else text + ".0"


def format_snippet(result: TuneResult, skip_s: float, imu_delay: LagFit | None = None) -> str:
    """Ready-to-paste ``estimator:`` block in the format of config/motoekf.yaml (+ extended.imu_delay_s)."""
    rmse = math.sqrt(result.objective)
    text = (
        f"# motoekf tune: {len(result.run_names)} run(s) ({', '.join(result.run_names)}), skip {skip_s:g} s, "
        f"objective {result.objective:.6g} deg^2 (RMSE {rmse:.4g} deg)\n"
        "estimator:\n"
        f"  q: {_yaml_float(result.q):<26}# (rad/s)^2\n"
        f"  r: {_yaml_float(result.r):<26}# (m/s^2)^2\n"
        f"  kq: {_yaml_float(result.kq):<25}# Q = q diag(1, kq)\n"
        f"  kr: {_yaml_float(result.kr):<25}# R = r diag(1, kr, 1)\n"
    )
    if imu_delay is not None:
        text += ("  extended:\n"
                 f"    imu_delay_s: {imu_delay.lag_s:<14.3f}# s, best-fit lag of the default filter\n")
    return text


def format_top_table(stage: StageResult, top: int = 10) -> str:
    """The ``top`` lowest grid points of a stage, with objective (deg^2) and RMSE (deg)."""
    order = np.argsort(stage.values, axis=None, kind="stable")[:top]
    a_name, b_name = stage.names
    lines = [f"{'rank':>4}  {a_name:>12}  {b_name:>12}  {'objective':>12}  {'RMSE':>8}",
             f"{'':>4}  {'':>12}  {'':>12}  {'[deg^2]':>12}  {'[deg]':>8}"]
    for rank, flat in enumerate(order, 1):
        i, j = np.unravel_index(flat, stage.values.shape)
        v = float(stage.values[i, j])
        lines.append(f"{rank:>4}  {stage.a[i]:>12.4g}  {stage.b[j]:>12.4g}  {v:>12.6g}  {math.sqrt(v):>8.4f}")
    return "\n".join(lines)


def write_results_csv(result: TuneResult, path: Path) -> None:
    """Every grid point of both stages: stage,q,r,kq,kr,objective_deg2 plus one column per run."""
    names = result.run_names
    lines = ["stage,q,r,kq,kr,objective_deg2," + ",".join(f"mse_{i}_{n}" for i, n in enumerate(names))]
    s1, s2 = result.stage1, result.stage2
    for i, q in enumerate(s1.a):
        for j, r in enumerate(s1.b):
            per = ",".join(f"{v:.9g}" for v in s1.per_run[:, i, j])
            lines.append(f"1,{q:.9g},{r:.9g},1,1,{s1.values[i, j]:.9g},{per}")
    for i, kq in enumerate(s2.a):
        for j, kr in enumerate(s2.b):
            per = ",".join(f"{v:.9g}" for v in s2.per_run[:, i, j])
            lines.append(f"2,{result.q:.9g},{result.r:.9g},{kq:.9g},{kr:.9g},{s2.values[i, j]:.9g},{per}")
    path.write_text("\n".join(lines) + "\n")


def write_heatmaps(result: TuneResult, out_dir: Path) -> tuple[list[Path], str]:
    """Fig. 6-like heat maps of the objective over (q, r) and (Kq, Kr); ([], reason) without matplotlib."""
    return write_stage_heatmaps([
        (result.stage1, "tune_q_r.png", "stage 1: Kq = Kr = 1", (result.q, result.r), (" [(rad/s)^2]", " [(m/s^2)^2]")),
        (result.stage2, "tune_kq_kr.png", f"stage 2: q = {result.q:.3g}, r = {result.r:.3g}", (result.kq, result.kr),
         ("", "")),
    ], out_dir)


def write_stage_heatmaps(stages: Sequence[tuple[StageResult, str, str, tuple[float, float], tuple[str, str]]],
                         out_dir: Path) -> tuple[list[Path], str]:
    """One heat map per (stage, file name, title, best point, axis units); ([], reason) without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        return [], f"matplotlib is not installed ({exc}); install the 'plot' extra: pip install motoekf[plot]"
    paths = []
    for stage, fname, title, best, units in stages:
        fig, ax = plt.subplots(figsize=(6.4, 5.0))
        z = np.log10(np.maximum(stage.values, 1e-300))
        mesh = ax.pcolormesh(stage.a, stage.b, z.T, shading="nearest", cmap="viridis")
        ax.set_xscale("log")
        ax.set_yscale("log")
        if min(z.shape) > 1:
            ax.contour(stage.a, stage.b, z.T, levels=10, colors="white", linewidths=0.5, alpha=0.6)
        ax.plot([best[0]], [best[1]], marker="x", color="red", markersize=10, mew=2, label="best")
        ax.set_xlabel(stage.names[0] + units[0])
        ax.set_ylabel(stage.names[1] + units[1])
        ax.set_title(f"mean MSE of the estimation error, {title}")
        fig.colorbar(mesh, ax=ax, label="log10 objective [deg^2]")
        ax.legend(loc="upper right")
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths, ""


# --- command line ---------------------------------------------------------------------------


# points per grid axis: a stage runs N x N filters side by side; 101 x 101 is ~10 000 filters (a few MB of
# state), while 3000 x 3000 asked for 2.7 GB before failing
MAX_GRID_POINTS = 101


def _grid_arg(name: str) -> Callable[[str], tuple[float, float, int]]:
    def parse(text: str) -> tuple[float, float, int]:
        parts = text.split(":")
        try:
            if len(parts) != 3:
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n > MAX_GRID_POINTS:
                raise ValueError
            log_grid(lo, hi, n)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected MIN:MAX:N with 0 < MIN, MAX and "
                                             f"1 <= N <= {MAX_GRID_POINTS}, got {text!r}") from None
        return lo, hi, n

    return parse


def _percent_arg(name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
            if not 0.0 <= value <= 100.0:
                raise ValueError
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number in [0, 100], got {text!r}") from None
        return value

    return parse


def _nis_band_arg(text: str) -> float:
    try:
        value = float(text)
        if not (value == 0.0 or 1.0 < value < math.inf):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nis-band: expected 0 or a number > 1, got {text!r}") from None
    return value


def _count_arg(name: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
            if not 0 <= value <= 20:
                raise ValueError
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a whole number in [0, 20], got {text!r}") from None
        return value

    return parse


TUNE_EPILOG = (
    "--model extended chooses by what a user reads, through the whole pipeline (monitors and Valid included): "
    "among the candidates with at least --min-within-3sigma % of the valid samples within 3 sigma of the "
    "reference and a valid share at least that of the configured values on the same runs less --valid-margin "
    "points (and, with --nis-band F, a mean NIS within [1/F, F] times its expectation), the lowest roll RMSE "
    "(--pitch: roll MSE + pitch MSE); if none meets them, the one that misses them by the fewest points; "
    "objectives within 0.5 % count as equal, and of those the one nearest the configured values is taken. It "
    "prints roll (and pitch) RMSE, mean NIS against its expectation, % within 3 sigma, valid share and the "
    "seconds valid while more than 5 deg wrong for the configured values, the lowest RMSE alone and the pick. "
    "A pick on an edge of its grid widens that grid (its own geometric step) and searches again, at most "
    "--max-widen times. --model paper tunes the paper's q, r, Kq, Kr on the MSE alone (section 4)."
)


def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``motoekf tune`` (and the rule of ``--model extended`` in its help's epilog)."""
    parser.epilog = TUNE_EPILOG
    parser.add_argument("runs", nargs="+", metavar="RUN",
                        help="LOG:TRUTH.csv (reference: the truth CSV's roll_deg, pitch_deg) or LOG "
                             "(reference: the optical telemeters, eq. 1)")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--q-grid", type=_grid_arg("--q-grid"), default=(1e-8, 1e-1, 15), metavar="MIN:MAX:N",
                        help="stage 1 log grid of q, (rad/s)^2 (default 1e-8:1e-1:15)")
    parser.add_argument("--r-grid", type=_grid_arg("--r-grid"), default=(1.0, 1e4, 15), metavar="MIN:MAX:N",
                        help="stage 1 log grid of r, (m/s^2)^2 (default 1:1e4:15)")
    parser.add_argument("--kq-grid", type=_grid_arg("--kq-grid"), default=(0.1, 10.0, 9), metavar="MIN:MAX:N",
                        help="stage 2 log grid of Kq (default 0.1:10:9)")
    parser.add_argument("--kr-grid", type=_grid_arg("--kr-grid"), default=(0.1, 10.0, 9), metavar="MIN:MAX:N",
                        help="stage 2 log grid of Kr (default 0.1:10:9)")
    parser.add_argument("--model", choices=("paper", "extended"), default=None,
                        help="paper: the paper's q, r, Kq, Kr (estimator.q ...); extended: the noise levels of "
                             "motoekf's default filter (estimator.extended.*) (default: the config's "
                             "estimator.model, the filter that drives the outputs)")
    parser.add_argument("--gyro-noise-grid", type=_grid_arg("--gyro-noise-grid"), default=(0.005, 0.5, 11),
                        metavar="MIN:MAX:N", help="extended, stage 1: roll/pitch random walk, deg/sqrt(s) "
                                                  "(default 0.005:0.5:11)")
    parser.add_argument("--accel-scale-grid", type=_grid_arg("--accel-scale-grid"), default=(0.25, 4.0, 9),
                        metavar="MIN:MAX:N", help="extended, stage 1: scale of estimator.extended.model_error_mps2 "
                                                  "(default 0.25:4:9)")
    parser.add_argument("--roll-bias-walk-grid", type=_grid_arg("--roll-bias-walk-grid"), default=(0.002, 0.2, 9),
                        metavar="MIN:MAX:N", help="extended, stage 2: roll-rate bias walk, deg/s/sqrt(s) "
                                                  "(default 0.002:0.2:9)")
    parser.add_argument("--bias-walk-grid", type=_grid_arg("--bias-walk-grid"), default=(0.0003, 0.03, 9),
                        metavar="MIN:MAX:N", help="extended, stage 2: pitch/yaw-rate bias walk, deg/s/sqrt(s) "
                                                  "(default 0.0003:0.03:9)")
    parser.add_argument("--min-within-3sigma", type=_percent_arg("--min-within-3sigma"), default=99.0,
                        metavar="PCT", help="extended: the pick's valid samples within 3 sigma of the reference, "
                                            "at least PCT %% (default %(default)g)")
    parser.add_argument("--valid-margin", type=_percent_arg("--valid-margin"), default=2.0, metavar="POINTS",
                        help="extended: the pick is valid at most POINTS percentage points less often than the "
                             "configured values on the same runs (default %(default)g)")
    parser.add_argument("--nis-band", type=_nis_band_arg, default=0.0, metavar="F",
                        help="extended: also require the mean NIS within [1/F, F] times its expectation (the axes "
                             "the update used; F > 1; default 0: not required)")
    parser.add_argument("--max-widen", type=_count_arg("--max-widen"), default=3, metavar="N",
                        help="extended: a pick on an edge of its grid widens that grid and searches again, at "
                             "most N times (default %(default)s; 0: never)")
    parser.add_argument("--skip", type=float, default=5.0, metavar="SECONDS",
                        help="leave the first SECONDS of each run out of the objective (default 5)")
    parser.add_argument("--pitch", action="store_true",
                        help="objective: roll MSE + pitch MSE (for runs whose truth CSV has pitch_deg)")
    parser.add_argument("--telemeter-left", default=DEFAULT_TELEMETER_LEFT, metavar="MSG.SIG",
                        help="d1 of eq. (1) for runs without truth (default %(default)s)")
    parser.add_argument("--telemeter-right", default=DEFAULT_TELEMETER_RIGHT, metavar="MSG.SIG",
                        help="d2 of eq. (1) (default %(default)s)")
    parser.add_argument("--telemeter-spacing", type=float, default=DEFAULT_TELEMETER_SPACING_M, metavar="METRES",
                        help="L of eq. (1), m (default %(default)s)")
    parser.add_argument("--jobs", "-j", type=int, default=None,
                        help="processes (default min(runs, CPU count))")
    parser.add_argument("--out-dir", "-o", default="motoekf-tune", metavar="DIR",
                        help="where to write tune.yaml, tune_results.csv and the PNGs (default %(default)s)")
    parser.add_argument("--top", type=int, default=10, help="rows of the top-candidates tables (default 10)")
    parser.add_argument("--no-plots", action="store_true", help="do not write the heat-map PNGs")
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def _imu_delay_or_none(runs: list[RunData], specs: Sequence[RunSpec], args: argparse.Namespace, jobs: int
                       ) -> LagFit | None:
    """The IMU delay fit of ``tune``, or None (said on stderr) when no valid estimate meets the reference."""
    try:
        return estimate_imu_delay(runs, [s.log for s in specs], args.config, args.skip, jobs)
    except ValueError as exc:
        print(f"motoekf tune: IMU delay not estimated ({exc}); the snippet leaves imu_delay_s out", file=sys.stderr)
        return None


def _edge_notes(names: Sequence[str], values: Sequence[float], grids: Sequence[np.ndarray],
                delay: LagFit | None) -> None:
    """stderr notes for a best value on the edge of its grid (and the IMU delay on the edge of its own)."""
    for name, value, grid in zip(names, values, grids, strict=True):
        if len(grid) > 1 and value in (grid[0], grid[-1]):
            print(f"note: the best {name} = {value:.4g} lies on the edge of its grid "
                  f"[{grid[0]:.4g}, {grid[-1]:.4g}]; widen the grid to be sure it is the optimum", file=sys.stderr)
    if delay is not None and delay.on_edge:
        print(f"note: the IMU delay {delay.lag_s:.3f} s lies on the edge of its grid [0, {DEFAULT_MAX_LAG_S:g}] s; "
              "the best-fit lag may lie beyond it", file=sys.stderr)


def _write_plots_and_list(args: argparse.Namespace, out_dir: Path,
                          write_plots: Callable[[], tuple[list[Path], str]]) -> None:
    """The heat maps (unless --no-plots) and the ``wrote ...`` line of ``tune``."""
    written = [out_dir / "tune.yaml", out_dir / "tune_results.csv"]
    if args.no_plots:
        print("heat maps: skipped (--no-plots)")
    else:
        pngs, why = write_plots()
        if pngs:
            written += pngs
        else:
            print(f"heat maps: skipped, {why}")
    print("wrote " + ", ".join(str(p) for p in written))


# a run must show the filter something to tune on: this long riding (measured, believable speed above
# MIN_RIDING_SPEED_MPS) against a reference (a corner or two of a circuit; the paper's runs are minutes)
MIN_RIDING_S, MIN_RIDING_SPEED_MPS = 10.0, 3.0


def _run_unusable(run: RunData) -> str | None:
    """Why a run cannot inform the tuning (standing still, no wheel speed, no reference), or None."""
    if run.n < 2:
        return f"{run.name}: no estimator sample"
    dt = float(np.median(np.diff(run.t))) if run.n > 1 else 0.0
    riding = run.measured & (run.speed > MIN_RIDING_SPEED_MPS) & np.isfinite(run.ref_roll)
    riding_s = float(np.count_nonzero(riding)) * dt
    if riding_s < MIN_RIDING_S:
        if not np.any(run.measured):
            return f"{run.name}: no believable wheel speed in any sample"
        if not np.any(np.isfinite(run.ref_roll)):
            return f"{run.name}: no reference roll in any sample"
        return (f"{run.name}: only {riding_s:.1f} s riding above {MIN_RIDING_SPEED_MPS:g} m/s with a reference "
                f"(at least {MIN_RIDING_S:g} s needed)")
    return None


# every file tune writes into --out-dir
TUNE_OUTPUTS = ("tune.yaml", "tune_results.csv", "tune_q_r.png", "tune_kq_kr.png", "tune_noise.png",
                "tune_bias_walk.png")


def _tune_inputs(specs: Sequence[RunSpec], config) -> list[tuple[str, str]]:
    """(what, path) of every file tune reads: the runs' logs and truths, the config and its bus definitions."""
    inputs = [("RUN", str(s.log)) for s in specs] + [("RUN's truth", str(s.truth)) for s in specs if s.truth]
    return inputs + [("--config", str(config.path))] + [("the config's bus definition", str(p))
                                                         for p in config.dbc_paths]


class TuneRefused(Exception):
    """``motoekf tune`` stops before the work: one line on stderr and an exit status."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _check_out_dir(out_dir: Path) -> None:
    """Before the work: a folder that cannot be written is one line now, not a traceback at the end."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".motoekf-tune-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise TuneRefused(f"--out-dir {out_dir}: cannot write there ({exc.strerror or exc})", EX_CANTCREAT) from None


def _tune_setup(args: argparse.Namespace) -> tuple[list[RunSpec], Any, int]:
    """The runs, the config and the number of jobs of ``motoekf tune``, every argument checked (TuneRefused)."""
    try:
        specs = [parse_run(text) for text in args.runs]
    except RunArgumentError as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    if not args.telemeter_spacing > 0:
        raise TuneRefused(f"--telemeter-spacing must be > 0, got {args.telemeter_spacing}", EX_USAGE)
    if args.skip < 0:
        raise TuneRefused(f"--skip must be >= 0, got {args.skip}", EX_USAGE)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        raise TuneRefused(str(exc), EX_CONFIG) from None
    jobs = args.jobs if args.jobs is not None else min(len(specs), os.cpu_count() or 1)
    if jobs < 1:
        raise TuneRefused(f"--jobs must be >= 1, got {jobs}", EX_USAGE)
    out_dir = Path(args.out_dir)
    _check_out_dir(out_dir)
    try:
        check_outputs(_tune_inputs(specs, config), [("--out-dir", str(out_dir / name)) for name in TUNE_OUTPUTS])
    except OutputError as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    return specs, config, jobs


def _read_tune_runs(args: argparse.Namespace, specs: Sequence[RunSpec], jobs: int) -> list[RunData]:
    """Every run through the pipeline, and a note for each that cannot inform the tuning (TuneRefused: none can,
    or a run cannot be read)."""
    try:
        runs = load_runs(specs, args.config, jobs, args.telemeter_left, args.telemeter_right,
                         args.telemeter_spacing)
    except (RunArgumentError, LogError) as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    except (OSError, ValueError) as exc:
        raise TuneRefused(str(exc), EX_DATAERR) from None
    unusable = [why for why in map(_run_unusable, runs) if why]
    if len(unusable) == len(runs):  # a snippet tuned on nothing would read as confidently as a real one
        raise TuneRefused(f"nothing to tune on: {'; '.join(unusable)}", EX_DATAERR)
    for why in unusable:
        print(f"motoekf tune: note: {why}; the other runs decide", file=sys.stderr)
    return runs


def tune_command(args: argparse.Namespace) -> int:
    """Run ``motoekf tune``; returns the exit status (0 ok, 64/66/65 bad RUN, 78 bad config)."""
    err = sys.stderr
    try:
        specs, config, jobs = _tune_setup(args)
        if args.model is None:
            args.model = config.model  # the filter whose frames the user reads
        extended_grids = None
        if args.model == "extended":  # before the work: a grid outside the filter's range is refused now
            extended_grids = _extended_grids(args, config)
            if extended_grids is None:
                return EX_USAGE
        t_start = time.perf_counter()
        runs = _read_tune_runs(args, specs, jobs)
    except TuneRefused as exc:
        print(f"motoekf tune: {exc}", file=err)
        return exc.exit_code
    out_dir = Path(args.out_dir)
    n_samples = sum(run.n for run in runs)
    print(f"{len(runs)} run(s), {n_samples} samples "
          f"({', '.join(f'{r.name}: {r.n} vs {r.reference}' for r in runs)}), "
          f"read in {time.perf_counter() - t_start:.1f} s; {jobs} process(es)", file=err)
    if numba_missing_reason():
        print(f"note: the filter bank runs as plain Python, one member after the other (much slower): "
              f"{numba_missing_reason()}", file=err)
    if extended_grids is not None:
        return _tune_extended(args, specs, runs, config, jobs, t_start, extended_grids)
    grids = [log_grid(*g) for g in (args.q_grid, args.r_grid, args.kq_grid, args.kr_grid)]
    try:
        result = tune(runs, *grids, params=config.ekf, gravity=config.gravity, skip_s=args.skip,
                      use_pitch=args.pitch, jobs=jobs, quiet=args.quiet)
    except ValueError as exc:
        print(f"motoekf tune: {exc}", file=err)
        return EX_DATAERR
    delay = _imu_delay_or_none(runs, specs, args, jobs)
    snippet = format_snippet(result, args.skip, delay)
    (out_dir / "tune.yaml").write_text(snippet)
    write_results_csv(result, out_dir / "tune_results.csv")
    print(f"best: q = {result.q:.4g} (rad/s)^2, r = {result.r:.4g} (m/s^2)^2, Kq = {result.kq:.4g}, "
          f"Kr = {result.kr:.4g}; objective {result.objective:.6g} deg^2 (RMSE {math.sqrt(result.objective):.4f} deg)"
          f" in {time.perf_counter() - t_start:.1f} s")
    if delay is not None:
        print(format_imu_delay(delay, len(runs)))
    print("\nstage 1, Kq = Kr = 1:")
    print(format_top_table(result.stage1, args.top))
    print(f"\nstage 2, q = {result.q:.4g}, r = {result.r:.4g}:")
    print(format_top_table(result.stage2, args.top))
    print(f"\n{snippet}", end="")
    _edge_notes(("q", "r", "Kq", "Kr"), (result.q, result.r, result.kq, result.kr), grids, delay)
    _write_plots_and_list(args, out_dir, lambda: write_heatmaps(result, out_dir))
    return 0


def _extended_grids(args: argparse.Namespace, config: Any) -> list[np.ndarray] | None:
    """``--model extended``'s four grids, or None (said on stderr) when an end is outside the filter's range."""
    grids = [log_grid(*g) for g in (args.gyro_noise_grid, args.accel_scale_grid, args.roll_bias_walk_grid,
                                    args.bias_walk_grid)]
    base, rad = config.bias_ekf, math.radians
    for flag, grid, make in (
        ("--gyro-noise-grid", grids[0], lambda v: dataclasses.replace(base, gyro_noise=rad(v))),
        ("--accel-scale-grid", grids[1], lambda v: dataclasses.replace(base, accel_noise=tuple(v * a for a in
                                                                                               base.accel_noise))),
        ("--roll-bias-walk-grid", grids[2], lambda v: dataclasses.replace(base, roll_bias_walk=rad(v))),
        ("--bias-walk-grid", grids[3], lambda v: dataclasses.replace(base, bias_walk=rad(v))),
    ):
        for value in (grid[0], grid[-1]):
            try:
                make(float(value))
            except ValueError as exc:
                print(f"motoekf tune: {flag}: {value:g} is outside the filter's range ({exc})", file=sys.stderr)
                return None
    return grids


def _tune_extended(args: argparse.Namespace, specs: Sequence[RunSpec], runs: list[RunData], config: Any, jobs: int,
                   t_start: float, grids: list[np.ndarray]) -> int:
    """``motoekf tune --model extended`` after the runs are read (offline/bias_tuning.py: the rule, the search
    and the edges); the candidates run with the IMU delay fitted first, as the snippet writes it."""
    from .bias_tuning import format_bias_snippet, tune_bias_ekf, tune_run, write_bias_results_csv

    err = sys.stderr
    delay = _imu_delay_or_none(runs, specs, args, jobs)
    lead = round(delay.lag_s, 3) if delay is not None else None  # as the snippet writes it
    base = config.bias_ekf if lead is None else dataclasses.replace(config.bias_ekf, output_lead_s=lead)
    try:
        tune_runs = [tune_run(run, spec.log, config) for run, spec in zip(runs, specs, strict=True)]
        result = tune_bias_ekf(tune_runs, config, grids, base, skip_s=args.skip, use_pitch=args.pitch,
                               min_within_3sigma_pct=args.min_within_3sigma, valid_margin_pct=args.valid_margin,
                               nis_band=args.nis_band, max_widen=args.max_widen, jobs=jobs, quiet=args.quiet)
    except (OSError, ValueError, LogError) as exc:
        print(f"motoekf tune: {exc}", file=err)
        return EX_DATAERR
    out_dir = Path(args.out_dir)  # made and tried writable by tune_command
    snippet = format_bias_snippet(result, args.skip, lead)
    (out_dir / "tune.yaml").write_text(snippet)
    write_bias_results_csv(result, out_dir / "tune_results.csv")
    _print_extended(args, result, delay, len(runs), all(r.reference == "truth" for r in runs), t_start)
    print(f"\n{snippet}", end="")
    _edge_notes((), (), (), delay)  # the grids' edges: in the summary (widened)
    s1, s2 = result.stage1, result.stage2
    unit = " [deg/s/sqrt(s)]"
    _write_plots_and_list(args, out_dir, lambda: write_stage_heatmaps([
        (s1.result, "tune_noise.png", "stage 1 (default filter)", s1.picked, (" [deg/sqrt(s)]", "")),
        (s2.result, "tune_bias_walk.png", "stage 2 (default filter)", s2.picked, (unit, unit)),
    ], out_dir))
    return 0


def _print_extended(args: argparse.Namespace, result: Any, delay: LagFit | None, n_runs: int, truth: bool,
                    t_start: float) -> None:
    """What ``tune --model extended`` prints before the snippet: the pick, the delay, the three lines of the
    rule's trade, the stage tables."""
    from .bias_tuning import format_point, format_rule_table, format_summary

    print(f"best: {format_point(result.point)}; objective {result.objective:.6g} deg^2 (roll RMSE "
          f"{result.pick.roll_rmse_deg:.4f} deg; configured {result.configured.roll_rmse_deg:.4f} deg); "
          f"{result.candidates} parameter sets through the whole pipeline in {time.perf_counter() - t_start:.1f} s")
    if delay is not None:
        print(format_imu_delay(delay, n_runs))
    print("\n" + format_summary(result, args.valid_margin, truth))
    s1, s2 = result.stage1, result.stage2
    print("\nstage 1 (gyro_noise deg/sqrt(s), accel_scale), in the rule's order:")
    print(format_rule_table(s1, result.targets, args.top))
    g, k = s2.points[0][0][:2]
    print(f"\nstage 2 (bias walks, deg/s/sqrt(s)) at gyro_noise {g:.4g}, accel_scale {k:.4g}:")
    print(format_rule_table(s2, result.targets, args.top))
