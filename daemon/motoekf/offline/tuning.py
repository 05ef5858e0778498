"""``motoekf tune``: the paper's two-stage tuning of the EKF (section 4, eq. 16-18, Fig. 6); its command line is
tune_command.py, the default filter's tuning bias_tuning.py.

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

import concurrent.futures as cf
import dataclasses
import math
import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..bus.can_log import LogStats, read_log
from ..bus.frame_keys import message_key
from ..config import DEFAULT_CONFIG, load_config
from ..config.command_files import input_problem
from ..estimation.attitude_bias_ekf_step import A_OPEN_PITCH, A_OPEN_ROLL
from ..estimation.attitude_ekf import STANDARD_GRAVITY, EkfParams
from ..exit_codes import EX_DATAERR, EX_NOINPUT, EX_USAGE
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


# the default filter's inputs, as its bank's run takes them (offline/attitude_bias_ekf_bank.py)
INPUT_KEYS = ("t", "gyro", "accel", "v_wheel", "vdot_wheel", "crown", "measure", "anchor_bias", "open_until",
              "restart")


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
