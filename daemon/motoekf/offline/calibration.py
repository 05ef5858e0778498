"""``motoekf calibrate LOG [--config C] [--no-position]``: the IMU's mounting misalignment and position from a ride.

The samples come from the replay path (``AttitudePipeline.assemble``: decoding, E2E checks,
assembly), in body axes as the config maps them, its own ``imu_misalignment_deg`` already
applied; what is estimated is the rotation still left, and the printed snippet is the
config's misalignment composed with it (the total, to replace the configured value).

- Roll and pitch: at rest the accelerometer reads +g along the body's up axis, so the
  direction of the specific force at standstill is the misalignment (Euler ZXY, as the
  config: roll = asin(f_y/|f|), pitch = atan2(-f_x, f_z)). Assumed: the bike stands upright
  on level ground *on average* over the stops. A bike at rest leans on the rider's foot or
  stands on a slope, one way at one stop and another at the next, so each standstill
  stretch (wheels stopped, the middle of it, the gyro quiet) gives one estimate and the
  result is their median; its standard error is 1.25 s/sqrt(n) over n >= 3 stretches (with
  fewer, only the sensor noise within them is known: an underestimate, said so).
- Yaw: on a straight line the specific force lies in the body x-z plane whatever the
  longitudinal acceleration; a yaw misalignment puts -sin(yaw) of its x part into y. With
  roll and pitch corrected first, u_y = a - tan(yaw) u_x is fitted by least squares over
  the straight-line samples (moving, yaw and roll rate low after the standstill gyro bias)
  while accelerating or braking and in between; the offset a takes up an accelerometer y
  bias and a mean lean. Its standard error is the least-squares one with the sample count
  reduced for the residuals' lag-1 autocorrelation (the 7 Hz sensor filter, slow wander).

- Position (``vehicle.imu_position_m``: body x forward, y left, z up, m, from the rear tyre's
  contact point, the model's reference point with no lateral velocity): the specific force at
  the IMU is a = h(phi, theta, w, V, dV/dt) + M(w, w_dot) r, eq. (6) at the reference point plus
  the lever arm, M = [w_dot]x + [w]x [w]x, linear in r (the filter's ``measurement`` and
  ``lever_arm_accel``, attitude_bias_ekf_step.py). The log is replayed as ``motoekf replay``
  does, with the misalignment found above, and the replay's RTS smoother (offline/smoother.py)
  runs over the default filter's forward pass. At every measurement step of the settled filter
  above POSITION_MIN_SPEED, e = a - h (r = 0) is taken at the smoothed attitude, with the rates
  less the smoothed bias states and the V and dV/dt the filter was given; w_dot is a centred
  difference of those rates. Two things eq. (6) leaves out are modelled beside the lever arm,
  since both look like one (measured on the simulator's rides): the contact's travel round the
  rear tyre's crown (``vehicle.rear.crown_radius_m``) at lean, known (``tyre_terms``; without it
  z came out 0.06 m low with the simulator's 0.07 m crown), and the tyres' sideslip beta = k
  a_lat, a_lat = -g tan(roll), with k fitted (``sideslip_regressor``; without it x came out
  0.6-0.9 m short on the simulator's race and circuit rides, which have 0.003 rad per m/s^2).
  e, M and the sideslip term s are averaged over POSITION_BLOCK_S blocks (a linear filter keeps
  e = c + M r + k s exact and takes the differentiator's noise out of M, which would bias r
  towards 0) and e_i = c_i + M_i r + k s_i is fitted by weighted least squares over the three
  axes, the offsets c taking up the accelerometer biases.

  The filter took up part of the misfit of its configured r (and of the sideslip) into its
  attitude, so the log is replayed with the fitted r, the filter given the specific force less
  the fitted sideslip's and the tyre's, and refitted, until r moves by less than POSITION_TOL_M
  (at most POSITION_MAX_REPLAYS replays; after three, Aitken's extrapolation to the fixed
  point). Standard errors as the yaw's: least squares with the sample count reduced for the
  residuals' lag-1 autocorrelation (per axis). y stays 0 unless it is well determined (its
  error at most Y_MAX_SE_M, |y| at least Y_MIN_M and Y_SIGMAS of it): a bike's IMU is usually
  on its centre line, and x and z are then fitted with y = 0.

- Wheel radii (``vehicle.front/rear.radius_m``), with the position when both wheels are encoders: V and dV/dt
  scale with the rolling radius, so their relative error is one more column of the same fit
  (``speed_scale_regressor``) and each replay runs with the radii scaled so far. Suggested only beyond
  RADIUS_SCALE_KEPT (the fit reads 1.1-1.3 % low on the simulator's rides of known radii); the position is the
  one fitted with the scaled radii either way (within 1 cm of the one without, on those rides).

Refuses (exit 65, one line) a log without a usable standstill or without straight-line
acceleration and braking, and (the position) one with too little rotation to tell it: a
standard error above POSITION_MAX_SE_M on x or z (``--no-position`` leaves the position out).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..attitude_pipeline import INPUT_REJECTED, STANDSTILL, AttitudePipeline, AttitudeResult
from ..bus.can_log import LogError, LogFormatError, LogStats, read_log
from ..config import DEFAULT_CONFIG, Config, load_config, misalignment_angles, misalignment_matrix
from ..config.command_files import input_problem
from ..estimation.attitude_bias_ekf_step import A_START, lever_arm_accel, measurement
from ..exit_codes import EX_DATAERR, EX_NOINPUT
from .batch_replay import batch_readable, run_log_batch
from .smoother import ForwardRecorder, backward_pass

TRIM_S = 0.5  # left out at both ends of a standstill (the stop's pitch rebound, pulling away)
MIN_STILL_S = 1.0  # of a standstill stretch after trimming
QUIET_GYRO_DPS = 1.0  # per-axis standard deviation of the gyro in a usable standstill
STRAIGHT_MIN_SPEED = 5.0  # m/s
STRAIGHT_LATERAL = 0.1  # m/s^2: |V * yaw rate| below this on a straight (0.6 deg of lean)
STRAIGHT_ROLL_RATE_DPS = 2.0
STRAIGHT_SMOOTH_S = 0.5  # rates averaged over this (centred) before the thresholds
STRAIGHT_TRIM_S = 0.5  # left out at both ends of a straight stretch
MIN_ACCEL = 1.0  # m/s^2: |u_x| above this counts as acceleration or braking
MIN_ACCEL_SAMPLES = 100  # of each sign (1 s at 100 Hz)
# the IMU position
POSITION_MIN_SPEED = 5.0  # m/s: the samples fitted
POSITION_BLOCK_S = 0.2  # s: e and M averaged over blocks this long before the fit
POSITION_MAX_SE_M = 0.15  # a larger standard error on x or z: too little rotation to tell (refused)
POSITION_TOL_M = 0.01  # replays stop once the fit moves r by less than this on every axis
POSITION_MAX_REPLAYS = 5
POSITION_MAX_RATIO = 0.9  # Aitken's extrapolation where successive steps shrink by less than this
SPEED_SCALE_TOL = 0.002  # ... and the speed scale by less than this
SPEED_SCALE_EPS = 1e-3  # relative step of the speed-scale regressor's central difference
# the radii are suggested only beyond this relative difference: on the simulator's rides with known radii the fit
# reads 1.1-1.3 % low (40 s race, seed 3; 120 s circuit, seed 1), and a radius 1.1 % short cost a race lap's
# valid share 78 -> 62 %, so a smaller difference is not worth a change (a tape measure is better)
RADIUS_SCALE_KEPT = 0.03
Y_MAX_SE_M = 0.05  # y is kept (not 0) only with a standard error at most this ...
Y_SIGMAS = 4.0  # ... |y| at least this many of it (the error is a little optimistic: 40 s rides, seeds 1-5) ...
Y_MIN_M = 0.05  # ... and at least this: a smaller offset moves the lever arm by < 0.05 m/s^2 per rad/s^2


class CalibrationError(ValueError):
    """The log cannot give a calibration (the reason is one line)."""


@dataclass(frozen=True)
class Calibration:
    """Misalignment in rad (Euler ZXY, roll pitch yaw): the correction to the config's and the total."""

    correction: tuple[float, float, float]
    total: tuple[float, float, float]
    std_error: tuple[float, float, float]  # of each angle
    stretches: int  # standstill stretches used
    still_s: float
    straight_samples: int
    accel_samples: int  # |u_x| > MIN_ACCEL among them
    noise_only: bool  # fewer than 3 stretches: the roll/pitch errors know only the sensor noise


def body_samples(config: Config, log: str | Path, stats: LogStats | None = None,
                 channel: str | None = None) -> dict[str, np.ndarray]:
    """Usable samples of a log through the replay path: t, gyro (rad/s), accel (m/s^2), speed, still.

    ``channel``: the interface to read in a log of several (as replay's --channel)."""
    pipeline = AttitudePipeline(config)
    assemble = pipeline.assemble
    rows = []
    for t, arb, data, ext in read_log(log, stats, frozenset(config.input_ids), channel=channel):
        got = assemble(t, arb, data, ext)
        if got is None:
            continue
        s, lost = got
        if lost or s.imu_stale:
            continue
        rows.append((s.t, *s.gyro, *s.accel, s.speed.speed_mps, s.speed.accel_mps2,
                     float(s.speed.standstill and not s.speed_stale), float(s.speed_stale)))
    a = np.array(rows, dtype=float).reshape(-1, 11)
    ok = np.isfinite(a[:, :7]).all(axis=1)
    a = a[ok]
    return {"t": a[:, 0], "gyro": a[:, 1:4], "accel": a[:, 4:7], "speed": a[:, 7], "dvdt": a[:, 8],
            "still": a[:, 9] > 0, "speed_stale": a[:, 10] > 0}


def _stretches(mask: np.ndarray, t: np.ndarray, max_gap_s: float = 0.05) -> list[np.ndarray]:
    """Index arrays of the contiguous runs of mask (a time gap also ends a run)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero((np.diff(idx) > 1) | (np.diff(t[idx]) > max_gap_s)) + 1
    return np.split(idx, breaks)


def _moving_average(x: np.ndarray, t: np.ndarray, width_s: float) -> np.ndarray:
    """Centred moving average over about width_s (by sample count at the median sample interval)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    n = max(1, int(round(width_s / dt)) | 1)
    if x.size < n:
        return x.copy()
    c = np.cumsum(np.concatenate([np.full(n // 2 + 1, x[0]), x, np.full(n // 2, x[-1])]))
    return (c[n:] - c[:-n]) / n


def _effective_n(residuals: np.ndarray) -> float:
    """Sample count reduced for lag-1 autocorrelation: n (1 - rho) / (1 + rho)."""
    r = residuals - residuals.mean()
    n = r.size
    denom = float(r @ r)
    rho = float(r[1:] @ r[:-1]) / denom if denom > 0 and n > 2 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    return max(2.0, n * (1.0 - rho) / (1.0 + rho))


def estimate(samples: dict[str, np.ndarray], configured: tuple[float, float, float] = (0.0, 0.0, 0.0)
             ) -> Calibration:
    """The misalignment left in body-frame samples (see the module text); raises CalibrationError."""
    t, gyro, acc = samples["t"], samples["gyro"], samples["accel"]
    quiet_rad = math.radians(QUIET_GYRO_DPS)
    per_stretch, within, used_s, bias_parts = [], [], 0.0, []
    for run in _stretches(samples["still"], t):
        keep = run[(t[run] >= t[run[0]] + TRIM_S) & (t[run] <= t[run[-1]] - TRIM_S)]
        if keep.size < 2 or t[keep[-1]] - t[keep[0]] < MIN_STILL_S:
            continue
        if (gyro[keep].std(axis=0) > quiet_rad).any():
            continue  # the bike is being moved (rider, stand): not at rest
        f = acc[keep]
        roll_k = np.arcsin(np.clip(f[:, 1] / np.linalg.norm(f, axis=1), -1.0, 1.0))
        pitch_k = np.arctan2(-f[:, 0], f[:, 2])
        per_stretch.append((float(np.mean(roll_k)), float(np.mean(pitch_k))))
        within.append((roll_k, pitch_k))
        used_s += float(t[keep[-1]] - t[keep[0]])
        bias_parts.append(gyro[keep])
    if not per_stretch:
        raise CalibrationError("no usable standstill (wheels stopped for at least "
                               f"{MIN_STILL_S + 2 * TRIM_S:g} s with a quiet gyro): roll and pitch need one")
    ps = np.array(per_stretch)
    roll, pitch = (float(v) for v in np.median(ps, axis=0))
    n = len(per_stretch)
    noise_only = n < 3
    if noise_only:
        r_all = np.concatenate([w[0] for w in within])
        p_all = np.concatenate([w[1] for w in within])
        se_roll = float(r_all.std() / math.sqrt(_effective_n(r_all)))
        se_pitch = float(p_all.std() / math.sqrt(_effective_n(p_all)))
    else:
        se_roll, se_pitch = (float(v) for v in 1.2533 * ps.std(axis=0, ddof=1) / math.sqrt(n))
    bias = np.concatenate(bias_parts).mean(axis=0)

    # straight line: roll and pitch corrected first (u = Rx Ry v), then u_y = a - tan(yaw) u_x
    u = acc @ (misalignment_matrix(roll, pitch, 0.0)).T
    w = gyro - bias
    v = samples["speed"]
    moving = ~samples["still"] & ~samples["speed_stale"] & (v > STRAIGHT_MIN_SPEED)
    wz = _moving_average(w[:, 2], t, STRAIGHT_SMOOTH_S)  # the yaw rate without the gyro's noise
    wx = _moving_average(w[:, 0], t, STRAIGHT_SMOOTH_S)
    level = moving & (np.abs(v * wz) < STRAIGHT_LATERAL) & (np.abs(wx) < math.radians(STRAIGHT_ROLL_RATE_DPS))
    straight = np.zeros_like(level)
    for run in _stretches(level, t):  # the middle of straight stretches: no turn-in or turn-out
        straight[run[(t[run] >= t[run[0]] + STRAIGHT_TRIM_S) & (t[run] <= t[run[-1]] - STRAIGHT_TRIM_S)]] = True
    ux, uy = u[straight, 0], u[straight, 1]
    n_acc, n_brk = int((ux > MIN_ACCEL).sum()), int((ux < -MIN_ACCEL).sum())
    if n_acc < MIN_ACCEL_SAMPLES or n_brk < MIN_ACCEL_SAMPLES:
        raise CalibrationError(
            f"no straight-line acceleration and braking (samples over {MIN_ACCEL:g} m/s^2 on a straight: "
            f"{n_acc} accelerating, {n_brk} braking; {MIN_ACCEL_SAMPLES} of each needed): yaw needs them")
    x = np.column_stack([np.ones_like(ux), ux])
    coef, *_ = np.linalg.lstsq(x, uy, rcond=None)
    slope = float(coef[1])
    resid = uy - x @ coef
    sxx = float(((ux - ux.mean()) ** 2).sum())
    m = resid.size
    # least-squares standard error, widened by sqrt(n / n_eff) for correlated residuals
    se_slope = math.sqrt(float(resid @ resid) / (m - 2) / sxx * m / _effective_n(resid)) if sxx > 0 else math.inf
    yaw = -math.atan(slope)
    se_yaw = se_slope / (1.0 + slope * slope)

    correction = (roll, pitch, yaw)
    total = misalignment_angles(misalignment_matrix(*correction) @ misalignment_matrix(*configured))
    return Calibration(correction, total, (se_roll, se_pitch, se_yaw), n, used_s, int(straight.sum()),
                       n_acc + n_brk, noise_only)


def format_snippet(cal: Calibration, configured: tuple[float, float, float]) -> str:
    """A ready ``imu_misalignment_deg`` config snippet (the total) with standard errors and the correction."""
    d = math.degrees
    lines = ["imu_misalignment_deg:  # from motoekf calibrate: the total (replaces the configured value)"]
    for name, total, corr, conf, se in zip(("roll", "pitch", "yaw"), cal.total, cal.correction, configured,
                                           cal.std_error, strict=True):
        lines.append(f"  {name}: {d(total):.2f}".ljust(18) + f"# +- {d(se):.2f} (standard error); configured "
                     f"{d(conf):.2f}, correction {d(corr):+.2f}")
    return "\n".join(lines)


@dataclass(frozen=True)
class PositionFit:
    """One fit of the IMU position over one replay: r and its standard errors (m, body x fwd, y left, z up)."""

    r: tuple[float, float, float]  # y 0 unless y_kept
    std_error: tuple[float, float, float]  # x and z of the fit given; y's of the three-axis fit
    y_free: float  # m, y as the three-axis fit gives it
    y_kept: bool  # y well determined (Y_MAX_SE_M, Y_SIGMAS): r[1] is y_free, else 0
    sideslip: float  # rad per m/s^2 of lateral acceleration, fitted with r (``sideslip_regressor``)
    sideslip_se: float
    samples: int  # moving samples of a settled filter fitted
    blocks: int  # POSITION_BLOCK_S blocks of them
    speed_scale: float = 0.0  # relative error of the V and dV/dt the filter was given: true = given (1 + this)
    speed_scale_se: float = math.inf  # inf: not fitted (a wheel speed from a signal, not an encoder)


@dataclass(frozen=True)
class Position:
    """The IMU position from a ride: the last fit and the positions replayed with (m, body)."""

    fit: PositionFit
    configured: tuple[float, float, float]
    replayed: tuple[tuple[float, float, float], ...]  # r of each replay, the configured one first
    change_m: float  # |fit - r| of the last replay, largest axis: below POSITION_TOL_M once converged
    radius_scale: float = 1.0  # the encoder wheels' radii over the configured ones that the ride gives
    radius_scale_se: float = math.inf  # its standard error (inf: not fitted)
    radii: dict = dataclasses.field(default_factory=dict)  # by wheel: configured (radius_m, teeth, crown_radius_m)

    @property
    def r(self) -> tuple[float, float, float]:
        return self.fit.r


def with_calibration(config: Config, correction: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     imu_position: tuple[float, float, float] | None = None, radius_scale: float = 1.0) -> Config:
    """config with the misalignment correction (rad, Euler ZXY, as ``Calibration.correction``) composed
    into its IMU mapping, if given ``vehicle.imu_position_m`` set to imu_position (m, body), and the encoder
    wheels' radii times radius_scale (a wheel speed from a signal is left as it is)."""
    m = misalignment_matrix(*correction)
    matrix = m @ np.asarray(config.imu_matrix, dtype=float)
    total = misalignment_angles(m @ misalignment_matrix(*config.imu_misalignment))
    bias_ekf = config.bias_ekf if imu_position is None else dataclasses.replace(
        config.bias_ekf, imu_position_m=tuple(float(v) for v in imu_position))
    wheels = {name: dataclasses.replace(w, radius_m=w.radius_m * radius_scale) if _encoder(w) else w
              for name, w in config.wheels.items()}
    return dataclasses.replace(config, imu_matrix=tuple(tuple(float(v) for v in row) for row in matrix),
                               imu_misalignment=total, bias_ekf=bias_ekf, wheels=wheels)


def _encoder(wheel) -> bool:
    """Whether a configured wheel (or None) is an encoder, whose radius turns its rate into a speed."""
    return wheel is not None and wheel.speed is None


def _replay_results(pipeline: AttitudePipeline, log: str | Path, channel: str | None,
                    accel_less: tuple[np.ndarray, np.ndarray] | None = None) -> Iterator[AttitudeResult]:
    """The log through the pipeline as ``motoekf replay`` runs it (the batch path, stepped in Python); with
    accel_less = (t, d): each sample at a time of t (s) is stepped with its specific force less that row of
    d (m/s^2, body), through ``assemble`` and ``step``."""
    ids = frozenset(pipeline.config.input_ids)
    if accel_less is None and batch_readable(log):
        yield from run_log_batch(pipeline, log, LogStats(), ids, channel=channel)
        return
    assemble, step = pipeline.assemble, pipeline.step
    times, less = accel_less if accel_less is not None else (np.zeros(0), np.zeros((0, 3)))
    where = dict(zip(times.tolist(), less.tolist(), strict=True))
    for t, arb, data, ext in read_log(log, LogStats(), ids, channel=channel):
        got = assemble(t, arb, data, ext)
        if got is None:
            continue
        sample, lost = got
        d = where.get(sample.t)
        if d is not None:
            a = sample.accel
            sample = sample._replace(accel=(a[0] - d[0], a[1] - d[1], a[2] - d[2]))
        yield step(sample, lost)


def filter_samples(config: Config, log: str | Path, channel: str | None = None,
                   accel_less: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The default filter's inputs and smoothed state at each of its steps, replaying the log with ``config``.

    t (s); w: the raw rates less the bias states (rad/s, body); accel: the log's specific force (m/s^2, body;
    the filter was given it less ``accel_less``, see ``_replay_results``); v, vdot: the V (m/s) and dV/dt
    (m/s^2) the filter was given (lean-corrected); roll, pitch (rad) and the biases: the forward pass
    smoothed by the replay's RTS smoother (offline/smoother.py); use: a measurement step of a filter
    started at least ``settle_s`` before, not at standstill, not rejected.
    """
    pipeline = AttitudePipeline(config)
    aux = pipeline.bias_ekf.aux
    settle = config.settle_s
    with tempfile.TemporaryDirectory(prefix="motoekf_calibrate_") as tmp:
        recorder = ForwardRecorder(tmp)
        recorder.attach(pipeline)
        on_step = pipeline.bias_ekf_inputs
        fed: list[tuple[float, ...]] = []

        def record(t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor) -> None:
            on_step(t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor)
            settled = bool(measure) and t - aux[A_START] >= settle  # False before a start (NaN)
            fed.append((t, raw[0], raw[1], raw[2], *accel, float(settled)))

        pipeline.bias_ekf_inputs = record  # called after each step the filter was given
        rows, where = [], []
        for i, r in enumerate(_replay_results(pipeline, log, channel, accel_less)):
            recorder.result(r)
            if len(fed) > len(rows):  # this result's step was given to the filter
                ok = fed[-1][-1] and not r.status & (INPUT_REJECTED | STANDSTILL)
                rows.append((*fed[-1][:-1], r.speed, r.accel, float(ok)))
                where.append(i)
        spill = recorder.finish()
        smoothed = np.full((spill.rows, 5), math.nan)

        def keep(lo: int, xs: np.ndarray, _ps: np.ndarray) -> None:
            smoothed[lo:lo + xs.shape[0]] = xs

        backward_pass(spill, keep)
        spill.close()
    # t, raw gyro, accel, V, dV/dt, use, smoothed roll, pitch and biases
    a = np.column_stack([np.array(rows, dtype=float).reshape(-1, 10), smoothed[np.array(where, dtype=int)]])
    a = a[np.isfinite(a).all(axis=1)]
    if accel_less is not None:  # the specific force as the log has it
        back = dict(zip(accel_less[0].tolist(), accel_less[1].tolist(), strict=True))
        a[:, 4:7] += np.array([back.get(t, (0.0, 0.0, 0.0)) for t in a[:, 0].tolist()]).reshape(-1, 3)
    return {"t": a[:, 0], "w": a[:, 1:4] - a[:, 12:15], "accel": a[:, 4:7], "v": a[:, 7], "vdot": a[:, 8],
            "use": a[:, 9] > 0, "roll": a[:, 10], "pitch": a[:, 11]}


def time_derivative(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """dx/dt (per s) by centred differences of x (n or n x k) within the runs of t without gaps."""
    out = np.zeros_like(x)
    for run in _stretches(np.ones(t.size, dtype=bool), t, max_gap_s=0.1):
        if run.size > 1:
            out[run] = np.gradient(x[run], t[run], axis=0)
    return out


def lever_arm_regressors(w: np.ndarray, wdot: np.ndarray) -> np.ndarray:
    """M(w, w_dot) (n x 3 x 3, 1/s^2): specific force (m/s^2) at r = M r; column j is the step's
    ``lever_arm_accel`` at the unit vector e_j (it is linear in r). w (rad/s), w_dot (rad/s^2), body."""
    cols = [np.column_stack(lever_arm_accel(*w.T, *wdot.T, *unit)) for unit in np.eye(3)]
    return np.stack(cols, axis=2)


def predicted_force(fs: dict[str, np.ndarray], gravity: float, speed_scale: float = 1.0) -> np.ndarray:
    """Eq. (6) (the step's ``measurement``, m/s^2, n x 3, body) at the filter's attitude and rates, with V and
    dV/dt times speed_scale, without the lever arm (r = 0)."""
    h = [measurement(p, q, wx, wz, v * speed_scale, vd * speed_scale, gravity)[:3] for p, q, wx, wz, v, vd in zip(
        fs["roll"].tolist(), fs["pitch"].tolist(), fs["w"][:, 0].tolist(), fs["w"][:, 2].tolist(),
        fs["v"].tolist(), fs["vdot"].tolist(), strict=True)]
    return np.array(h, dtype=float).reshape(-1, 3)


def model_residuals(fs: dict[str, np.ndarray], gravity: float) -> np.ndarray:
    """a - h (m/s^2, n x 3, body): the specific force less eq. (6) (``predicted_force``)."""
    return fs["accel"] - predicted_force(fs, gravity)


def tyre_terms(fs: dict[str, np.ndarray], wdot: np.ndarray, crown: float) -> np.ndarray:
    """The specific force (m/s^2, n x 3, body) the rear contact's travel round the tyre adds: the contact is a
    crown radius (m) from the tyre's crown centre along the road normal n_b = (-sin theta cos phi, sin phi,
    cos theta cos phi) (body; level road), so it sits d = crown (n_b - e_z) from the upright contact point and
    the IMU at r + d from it sees M (r + d) + d_ddot + 2 w x d_dot besides eq. (6); this is all but M r."""
    phi, theta = fs["roll"], fs["pitch"]
    d = crown * np.column_stack([-np.sin(theta) * np.cos(phi), np.sin(phi), np.cos(theta) * np.cos(phi) - 1.0])
    d_dot = time_derivative(d, fs["t"])
    w = fs["w"]
    return (np.column_stack(lever_arm_accel(*w.T, *wdot.T, *d.T)) + time_derivative(d_dot, fs["t"])
            + 2.0 * np.cross(w, d_dot))


def sideslip_regressor(fs: dict[str, np.ndarray], gravity: float) -> np.ndarray:
    """Specific force (m/s^2, n x 3, body) per rad/(m/s^2) of tyre sideslip beta = k a_lat, a_lat = -g tan(phi)
    the lateral force of the balanced lean: the contact moves at V (1, -beta) in the frame yawing at
    Omega (eq. (6)'s psi_dot, rad/s), which adds (Omega V beta, -d(V beta)/dt) to eq. (6), resolved on
    the rolled body axes (y cos phi, z -sin phi)."""
    phi, theta, w, v = fs["roll"], fs["pitch"], fs["w"], fs["v"]
    omega = (-np.sin(theta) * w[:, 0] + np.cos(theta) * w[:, 2]) / np.cos(phi)
    a_lat = -gravity * np.tan(phi)
    q_dot = time_derivative(v * a_lat, fs["t"])
    return np.column_stack([omega * v * a_lat, -q_dot * np.cos(phi), q_dot * np.sin(phi)])


def speed_scale_regressor(fs: dict[str, np.ndarray], gravity: float) -> np.ndarray:
    """Specific force (m/s^2, n x 3, body) per unit relative error of V and dV/dt (both scale with a wheel's
    radius): ``predicted_force`` at V (1 +- eps), dV/dt (1 +- eps), central difference."""
    up, down = (predicted_force(fs, gravity, 1.0 + sign * SPEED_SCALE_EPS) for sign in (1.0, -1.0))
    return (up - down) / (2.0 * SPEED_SCALE_EPS)


def _blocks(mask: np.ndarray, t: np.ndarray, arrays: list[np.ndarray]) -> list[np.ndarray]:
    """Each array (first axis: samples) averaged over blocks of POSITION_BLOCK_S of consecutive samples of
    mask: blocks x ... each."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    k = max(1, int(round(POSITION_BLOCK_S / dt)))
    out: list[list[np.ndarray]] = [[] for _ in arrays]
    for run in _stretches(mask, t):
        cut = run[:run.size // k * k]
        if cut.size:
            for o, a in zip(out, arrays, strict=True):
                o.append(a[cut].reshape(-1, k, *a.shape[1:]).mean(axis=1))
    return [np.concatenate(o) if o else np.zeros((0, *a.shape[1:])) for o, a in zip(out, arrays, strict=True)]


def _weighted_fit(e: np.ndarray, x_cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e_i = c_i + X_i b over blocks (e: b x 3, x_cols: b x 3 x p), each axis weighted by its residuals'
    inverse std: (b, its standard errors), the sample count reduced per axis by ``_effective_n``."""
    n_blocks, p = x_cols.shape[0], x_cols.shape[2]
    x = np.zeros((n_blocks, 3, p + 3))
    x[:, :, :p] = x_cols
    x[:, [0, 1, 2], [p, p + 1, p + 2]] = 1.0  # the offsets c
    weight = np.ones(3)
    for _ in range(3):  # the last pass's weights from the residuals of the one before
        xw, ew = x * weight[None, :, None], e * weight
        coef, *_ = np.linalg.lstsq(xw.reshape(-1, p + 3), ew.reshape(-1), rcond=None)
        u = ew - xw @ coef
        weight = weight / np.maximum(u.std(axis=0), 1e-9)
    n = u.size
    if n <= 2 * (p + 3):
        return coef[:p], np.full(p, math.inf)
    s2 = float((u * u).sum()) / (n - p - 3)
    n_eff = sum(_effective_n(u[:, i]) for i in range(3))
    xx = xw.reshape(-1, p + 3)
    cov = np.linalg.pinv(xx.T @ xx) * s2 * n / n_eff
    return coef[:p], np.sqrt(np.maximum(np.diag(cov)[:p], 0.0))


def _triple(v) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def fit_position(fs: dict[str, np.ndarray], gravity: float, crown: float = 0.0,
                 speed_scale: bool = False) -> PositionFit:
    """The IMU position (m, body, from the rear contact) and the sideslip from one replay's ``filter_samples``
    (see the module text); gravity (m/s^2); crown: the rear tyre's crown radius (m); speed_scale: the relative
    error of V and dV/dt fitted too (``speed_scale_regressor``)."""
    t = fs["t"]
    use = fs["use"] & (fs["v"] > POSITION_MIN_SPEED)
    wdot = time_derivative(fs["w"], t)
    rows = np.flatnonzero(use)
    e = np.zeros((t.size, 3))
    e[rows] = model_residuals({k: v[rows] for k, v in fs.items()}, gravity)
    cols = [lever_arm_regressors(fs["w"], wdot), sideslip_regressor(fs, gravity)[:, :, None]]
    if speed_scale:
        k = np.zeros((t.size, 3))
        k[rows] = speed_scale_regressor({name: v[rows] for name, v in fs.items()}, gravity)
        cols.append(k[:, :, None])
    e, x = _blocks(use, t, [e - tyre_terms(fs, wdot, crown), np.concatenate(cols, axis=2)])
    if e.shape[0] < 10:
        raise CalibrationError(f"too few moving samples for the IMU position ({rows.size} above "
                               f"{POSITION_MIN_SPEED:g} m/s with a settled filter)")
    b3, se3 = _weighted_fit(e, x)
    y_kept = bool(se3[1] <= Y_MAX_SE_M and abs(b3[1]) >= max(Y_SIGMAS * se3[1], Y_MIN_M))
    if y_kept:
        r, se, rest, rest_se = b3[:3], se3[:3], b3[3:], se3[3:]
    else:
        b2, se2 = _weighted_fit(e, x[:, :, [0, 2, *range(3, x.shape[2])]])
        r, se, rest, rest_se = (b2[0], 0.0, b2[1]), (se2[0], se3[1], se2[1]), b2[2:], se2[2:]
    scale, scale_se = (float(rest[1]), float(rest_se[1])) if speed_scale else (0.0, math.inf)
    return PositionFit(_triple(r), _triple(se), float(b3[1]), y_kept, float(rest[0]), float(rest_se[0]),
                       int(rows.size), int(e.shape[0]), scale, scale_se)


def _check_determined(fit: PositionFit) -> None:
    """CalibrationError (one line) when x or z is not told by the ride (POSITION_MAX_SE_M)."""
    bad = [f"{axis} {fit.std_error[i]:.2f} m" for i, axis in ((0, "x"), (2, "z"))
           if not fit.std_error[i] <= POSITION_MAX_SE_M]
    if bad:
        raise CalibrationError(
            f"too little rotation to tell the IMU position: standard error {' and '.join(bad)} (over "
            f"{POSITION_MAX_SE_M:g} m; corners give it, or --no-position leaves it out)")


def neglected_terms(fs: dict[str, np.ndarray], sideslip: float, gravity: float, crown: float) -> np.ndarray:
    """What eq. (6) and the lever arm leave out (m/s^2, n x 3, body) at one replay's samples: the specific force
    of a tyre sideslip (rad per m/s^2 of lateral acceleration, ``sideslip_regressor``) and of the contact's
    travel round a tyre of crown radius crown (m, ``tyre_terms``)."""
    wdot = time_derivative(fs["w"], fs["t"])
    return sideslip * sideslip_regressor(fs, gravity) + tyre_terms(fs, wdot, crown)


def _next_position(fits: list[np.ndarray]) -> np.ndarray:
    """The parameters (x, y, z in m, sideslip in rad/(m/s^2)) to replay next, from the fits of the replays so far,
    each replayed with the fit before: the last fit, or after three such, Aitken's extrapolation of them to the
    fixed point (the filter takes up part of the misfit, so each replay moves the fit only part of the way,
    about the same part each time); per parameter, where the three shrink steadily."""
    f = fits[-1]
    if len(fits) < 3:
        return f
    d1, d2 = fits[-2] - fits[-3], f - fits[-2]
    denom = d2 - d1
    ratio = np.divide(d2, d1, out=np.zeros_like(d2), where=d1 != 0)
    steady = (ratio > 0.0) & (ratio < POSITION_MAX_RATIO) & (denom != 0)
    return np.where(steady, f - d2 * d2 / np.where(steady, denom, 1.0), f)


def estimate_position(config: Config, log: str | Path, channel: str | None = None) -> Position:
    """The IMU position (m, body, from the rear contact) from a ride, replayed with ``config`` (its
    misalignment already calibrated: ``with_calibration``); raises CalibrationError."""
    if not batch_readable(log):
        raise CalibrationError("the IMU position replays the log several times: give a log file, not standard "
                               "input (or --no-position)")
    configured = tuple(float(v) for v in config.bias_ekf.imu_position_m)
    rear = config.wheels.get("rear")
    crown = rear.crown_radius_m if rear is not None else 0.0
    radii = {name: (w.radius_m, w.teeth, w.crown_radius_m) for name, w in config.wheels.items() if _encoder(w)}
    # the source of V an encoder (the other wheel, its fallback, too: both are scaled alike)
    scaled = bool(radii) and all(_encoder(w) for w in config.wheels.values() if w is not None)
    # p = (r (m), sideslip, radius scale): each replay's filter runs with r and the radii scaled, and is given the
    # specific force less the sideslip's and the tyre's (neglected_terms at the replay before), so that its
    # attitude is not pulled by them
    p, replayed, less, fits = np.array([*configured, 0.0, 1.0]), [], None, []
    for _ in range(POSITION_MAX_REPLAYS):
        r = _triple(p)
        replayed.append(r)
        fs = filter_samples(with_calibration(config, imu_position=r, radius_scale=float(p[4])), log, channel, less)
        fit = fit_position(fs, config.gravity, crown, speed_scale=scaled)
        _check_determined(fit)
        f = np.array([*fit.r, fit.sideslip, p[4] * (1.0 + fit.speed_scale)])
        change = float(np.abs(f[:3] - p[:3]).max())
        scale_se = float(p[4] * fit.speed_scale_se)
        if change < POSITION_TOL_M and abs(f[4] - p[4]) < SPEED_SCALE_TOL:
            break
        fits.append(f)
        p = _next_position(fits)
        if len(fits) == 3:  # extrapolated: the replays after it are a new run
            fits = []
        less = (fs["t"], neglected_terms(fs, float(p[3]), config.gravity, crown))
    return Position(fit, configured, tuple(replayed), change, float(f[4]), scale_se, radii if scaled else {})


def format_position_snippet(pos: Position) -> str:
    """A ready ``vehicle: imu_position_m`` snippet (merge it into the config's vehicle section) with its
    standard errors, what was configured, how y was decided and the sideslip fitted with it."""
    f = pos.fit
    x, y, z = f.r
    sx, sy, sz = f.std_error
    conf = ", ".join(f"{v:.2f}" for v in pos.configured)
    if f.y_kept:
        y_note = f"y {f.y_free:+.3f} +- {sy:.3f} m, well determined: kept"
    else:
        y_note = (f"y left at 0: the ride gives {f.y_free:+.3f} +- {sy:.3f} m, not well determined (a bike's IMU "
                  "is usually on its centre line)")
    converged = "" if pos.change_m < POSITION_TOL_M else f", not converged (last change {pos.change_m:.3f} m)"
    return "\n".join([
        "vehicle:  # from motoekf calibrate: merge into the config's vehicle section",
        f"  imu_position_m: [{x:.3f}, {y:.3f}, {z:.3f}]  # x fwd, y left, z up from the rear tyre's contact point; "
        f"+- {sx:.3f}, {sy:.3f}, {sz:.3f} m (standard error); configured [{conf}]",
        f"  # {y_note}",
        f"  # fitted with it, as a nuisance: tyre sideslip {f.sideslip:.4f} rad per m/s^2 of lateral acceleration; "
        f"{f.samples} moving samples, {len(pos.replayed)} replays" + converged,
        *radius_lines(pos),
    ])


def radius_lines(pos: Position) -> list[str]:
    """The snippet's wheel radii: the configured encoder radii times the scale the ride gives (both alike),
    when it is more than RADIUS_SCALE_KEPT from 1; else a comment that the ride agrees with them."""
    if not pos.radii:
        return ["  # wheel radii: not fitted (a wheel speed comes from a signal, whose scale is its sender's)"]
    k, se = pos.radius_scale, pos.radius_scale_se
    fitted = f"x {k:.4f} +- {se:.4f}"
    if abs(k - 1.0) <= RADIUS_SCALE_KEPT:
        return [f"  # wheel radii: the ride gives {fitted} the configured ones, within {RADIUS_SCALE_KEPT:.0%} "
                "(the fit's own error on rides of known radii): kept"]
    return [f"  {name}: {{teeth: {teeth}, radius_m: {r * k:.4f}, crown_radius_m: {crown:g}}}  # {fitted} the "
            f"configured {r:g} m, the radius that makes eq. (6) fit this ride (both wheels alike; good to "
            f"{RADIUS_SCALE_KEPT:.0%}: measure it)" for name, (r, teeth, crown) in pos.radii.items()]


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="recorded ride with standstills and straight-line acceleration/braking")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--channel", metavar="IF",
                        help="the interface to read in a multi-interface log (candump: can0; .asc/.blf: "
                             "python-can's channel number, from 0, where Vector's tools say CAN 1); "
                             "default: the only one in the log")
    parser.add_argument("--no-position", action="store_true",
                        help="the misalignment alone: leave out the IMU position (vehicle.imu_position_m), which "
                             "needs corners and replays the log a few times")


def calibrate_command(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    log = Path(args.log)
    problem = input_problem(args.log)
    if problem:
        print(f"motoekf: {problem}", file=sys.stderr)
        return EX_NOINPUT
    stats = LogStats()
    try:
        samples = body_samples(config, log, stats, args.channel)
        cal = estimate(samples, config.imu_misalignment)
        pos = None if args.no_position else estimate_position(with_calibration(config, cal.correction), log,
                                                              args.channel)
    except LogError as exc:  # names the log itself
        print(f"motoekf: {exc}", file=sys.stderr)
        return exc.exit_code
    except (CalibrationError, LogFormatError, OSError, ValueError) as exc:
        print(f"motoekf: {log}: {exc}", file=sys.stderr)
        return EX_DATAERR
    print(f"# {log}: {samples['t'].size} samples; {cal.stretches} standstill stretch(es), {cal.still_s:.1f} s"
          + (" (fewer than 3: roll/pitch errors from the sensor noise only)" if cal.noise_only else "")
          + f"; {cal.straight_samples} straight-line samples, {cal.accel_samples} accelerating or braking")
    print("# assumed: upright on level ground on average at the stops; roll and pitch as the config's Euler ZXY")
    print(format_snippet(cal, config.imu_misalignment))
    if pos is not None:
        print(format_position_snippet(pos))
    return 0
