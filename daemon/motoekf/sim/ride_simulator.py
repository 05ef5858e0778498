"""Motorcycle ride simulator with ground truth (the project has no bike).

Frames and signs as in the paper (docs/errata.md): inertial X, Y horizontal, Z up; body x forward,
y left, z up; R = Rz(psi) Rx(phi) Ry(theta) body -> inertial (Euler ZXY); roll phi > 0 with
the right side down, pitch theta > 0 nose down; the accelerometer reads the specific force
R^T (a_inertial + [0, 0, g]).

The simulator does NOT replay the estimator's model (paper eq. 4/6). It builds a 3-D trajectory
of the tyre contact point on a road with curvature, grade and bank, a body attitude
R = R_road(psi_path, grade, bank) Rz(sideslip) Rx(lean_rel_road) Ry(pitch_suspension), with the
lean from the steady-turn balance of a tyre of finite width plus a 2nd-order roll lag, and the
position of the IMU on the tank; the accelerations are differentiated numerically from the
IMU position at 1 kHz. They therefore contain what eq. (6) neglects: sideslip (lateral
translation), heave, lever-arm (omega_dot x r, omega x omega x r), tyre-width offset, grade
and bank. Then the sensor chain: optional scale-factor and cross-axis misalignment errors
(a sensor matrix on the true signals), engine vibration, causal 2nd-order 7 Hz Butterworth,
sampling at fs_out (100 Hz by default; 50, 200 ...), noise, constant bias, optional gyro bias
random walk and thermal ramp, optional output quantisation; 48-tooth wheel encoders with
wrapping counters and edge times; two optical telemeters (paper eq. 1). Optionally, faults of a real installation
(ride_faults.py: frozen IMU, bias steps, spikes, lost frames, timestamp jitter, encoder resets,
lost wheels), each marked in the truth CSV's ``fault`` column.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import DEFAULT_DBC
from ..config.command_files import OutputError, OutputFile, check_outputs
from ..config.loader import load_bus_definition
from ..config.source_files import UnreadableFile
from ..exit_codes import EX_CONFIG, EX_USAGE
from .ride_faults import FAULT_NAMES, FaultPlan, apply_faults, parse_faults, plan_faults
from .ride_tracks import TRACKS, Track

SCENARIOS: tuple[str, ...] = ("circuit", "banked", "slalom", "urban", "mountain", "race", "faults")
DEFAULT_DURATION_S = {"circuit": 150.0, "banked": 150.0, "slalom": 60.0, "urban": 180.0, "mountain": 180.0,
                      "race": 120.0, "faults": 240.0}
# the `faults` scenario: the circuit with every fault once (ride_faults.py)
_SCENARIO_TRACK = {"faults": "circuit"}
_SCENARIO_FAULTS = {"faults": tuple(FAULT_NAMES)}
G = 9.80665
FS_SIM = 1000.0  # internal simulation rate, Hz
# the slowest ECU rate simulated, Hz: the estimators re-initialise after a gap of 0.1 s (estimator max_gap_s)
MIN_FS_OUT_HZ = 10.0
FS_OUT = 100.0  # default ECU sampling rate, Hz (SimOptions.fs_out)
_DEC = int(FS_SIM / FS_OUT)
_TWO_PI = 2.0 * math.pi
# per 10 ms cycle: frame order and nominal transport latency (us) after the sample instant; at
# rates above 100 Hz latencies and jitter are scaled by 100 / fs_out, so a cycle's frames stay in
# order within the cycle
FRAME_ORDER = ("WHEEL_FRONT", "WHEEL_REAR", "OPTICAL_TELEMETER", "IMU_GYRO", "IMU_ACCEL")
_LATENCY_US = (200, 400, 600, 800, 1000)
_JITTER_MAX_US = 90
_IMU_ERROR_STREAM = 0x5E50  # np.random.default_rng([seed, this]): the optional IMU errors' draws
# `--imu automotive`: a realistic automotive MEMS IMU error set (SimOptions fields)
IMU_PRESETS: dict[str, dict[str, float]] = {
    "automotive": {"gyro_scale_error": 0.01, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.5,
                   "accel_misalignment_deg": 0.5, "gyro_bias_walk_dps": 0.003, "accel_lsb": 0.01,
                   "gyro_lsb_dps": 0.01},
}


@dataclass
class SimOptions:
    """Simulator options (SI units; distances in m, angles as noted)."""

    noise: bool = True  # gyro/accel noise, bias and engine vibration; telemeter noise
    lowpass: bool = True  # the ECU's causal 7 Hz 2nd-order Butterworth on the six IMU signals
    lowpass_hz: float = 7.0
    tyre_t: float = 0.07  # tyre cross-section radius used for the lean balance, m
    cog_h: float = 0.60  # CoG height above ground when upright, m
    imu_pos: tuple[float, float, float] = (0.20, 0.0, 0.80)  # IMU from the crown point under the CoG, body
    lean_hz: float = 2.0  # roll lag natural frequency, Hz
    lean_zeta: float = 0.75
    sideslip_per_alat: float = 0.003  # rad of sideslip per m/s^2 of lateral acceleration
    pitch_per_accel: float = math.radians(0.4)  # rad of suspension pitch per m/s^2 of longitudinal tyre
    #                                              force / mass (nose down braking, and descending)
    pitch_hz: float = 1.5
    pitch_zeta: float = 0.6
    heave_m: float = 0.008  # amplitude of the largest heave component, m (scaled with speed)
    wheelbase: float = 1.42  # m (front contact path is a little longer in corners)
    front_radius: float = 0.30  # m, upright rolling radius
    rear_radius: float = 0.31
    front_tyre_t: float = 0.06  # m, tyre profile radius for the rolling radius at lean
    rear_tyre_t: float = 0.08
    teeth: int = 48
    encoder_clock_start_us: int = 2**32 - 60_000_000  # encoder clock at t = 0 (wraps 60 s in)
    encoder_clock_ppm: float = 20.0  # encoder clock rate error
    rear_slip_accel: float = 0.006  # rear slip per m/s^2 of acceleration (+3 % at 5 m/s^2)
    rear_slip_brake: float = 0.0012  # rear slip per m/s^2 of braking (negative slip)
    front_slip_brake: float = 0.0012
    front_lock_slip: float = 0.04  # extra front slip at the hardest braking (> 8 m/s^2)
    telemeter_pos: tuple[float, float] = (0.05, 0.30)  # x, height of the telemeters in body, m
    telemeter_l: float = 0.40  # lateral spacing L, m
    telemeter_noise_m: float = 0.002
    gyro_noise_dps: float = 0.3
    gyro_bias_dps: tuple[float, float] = (0.2, 0.5)
    accel_noise: float = 0.15
    accel_bias: tuple[float, float] = (0.05, 0.1)
    vibration_accel: float = 2.0  # m/s^2 engine vibration amplitude at speed (before the low-pass)
    start_still_s: float = 2.0  # standstill at the start, s
    # --- optional sensor errors and rates (the defaults leave a ride exactly as before) ---
    vibration_gyro_dps: float = 0.5  # deg/s engine vibration amplitude on the gyro x axis (before the low-pass)
    engine_idle_hz: float = 20.0  # engine vibration frequency at standstill, Hz
    engine_hz_per_mps: float = 1.5  # engine vibration frequency rise per m/s of speed, Hz
    gyro_scale_error: float = 0.0  # gyro scale-factor error bound (0.01 = 1 %): each axis +-[0.5, 1] x bound
    accel_scale_error: float = 0.0  # accelerometer scale-factor error bound, as gyro_scale_error
    gyro_misalignment_deg: float = 0.0  # gyro cross-axis bound, deg: 6 off-diagonals +-[0.5, 1] x bound
    accel_misalignment_deg: float = 0.0  # accelerometer cross-axis misalignment bound, deg
    gyro_bias_walk_dps: float = 0.0  # gyro bias random walk, deg/s/sqrt(s) per axis (on top of the bias)
    gyro_bias_ramp_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # thermal drift per axis at ramp end, deg/s
    gyro_bias_ramp_s: tuple[float, float] = (0.0, 60.0)  # ramp start and end time, s (0 before, held after)
    accel_lsb: float = 0.0  # accelerometer output quantisation step, m/s^2 (0: none; applied last)
    gyro_lsb_dps: float = 0.0  # gyro output quantisation step, deg/s (0: none; applied last)
    fs_out: float = 100.0  # ECU sampling rate, Hz: 1000 / fs_out must be an integer (50, 100, 200 ...)


@dataclass
class SimulatedRide:
    """A simulated ride sampled at fs_out (100 Hz by default). Angles rad, body axes x fwd / y left / z up."""

    scenario: str
    seed: int
    t: np.ndarray  # s, sample instants (fs_out) from 0.0
    roll: np.ndarray  # rad, true Euler ZXY roll (gravity-referenced)
    pitch: np.ndarray  # rad, true Euler ZXY pitch (nose down > 0)
    yaw: np.ndarray  # rad, true Euler ZXY yaw, wrapped to [-pi, pi)
    roll_road: np.ndarray  # rad, lean relative to the road surface (telemeters)
    speed: np.ndarray  # m/s, true forward speed V of the contact point
    accel: np.ndarray  # m/s^2, dV/dt
    gyro: np.ndarray  # (N, 3) rad/s as measured (filtered, noisy, biased)
    accel_meas: np.ndarray  # (N, 3) m/s^2 specific force as measured
    front_count: np.ndarray  # uint16 cumulative tooth count (wraps)
    front_edge_us: np.ndarray  # uint32 encoder-clock time of the latest tooth edge, us (wraps)
    rear_count: np.ndarray
    rear_edge_us: np.ndarray
    dist_left: np.ndarray  # m, telemeter d1 (left)
    dist_right: np.ndarray  # m, telemeter d2 (right)
    gyro_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # rad/s, ideal, eq. (3)
    accel_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # m/s^2, ideal specific force
    yaw_rate: np.ndarray = field(default_factory=lambda: np.zeros(0))  # rad/s, true psi_dot
    bank: np.ndarray = field(default_factory=lambda: np.zeros(0))  # rad, road bank under the bike
    grade: np.ndarray = field(default_factory=lambda: np.zeros(0))  # dz/ds of the road
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s, the constant part
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2
    gyro_drift: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) rad/s, bias walk + ramp
    #                                                                       (empty: none)
    gyro_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))  # measured = M @ true (scale, misalignment)
    accel_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    front_wheel_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # wheel rate x nominal radius
    rear_wheel_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (what an ABS unit reports)
    options: dict = field(default_factory=dict)
    # faults (ride_faults.py); empty arrays mean none
    fault: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))  # bits active per cycle
    faults: tuple = ()  # the FaultEvents, in time order
    frame_lost: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), bool))  # (N, 5) in FRAME_ORDER
    frame_counter: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), np.int64))  # cycle the counter shows
    frame_delay_us: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), np.int64))  # extra receive delay


# ---------------------------------------------------------------------------------------------
# signal helpers (numpy only)


def _lowpass2_coeffs(fc: float, zeta: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Digital 2nd-order low-pass (bilinear with pre-warp); zeta = 1/sqrt(2) is Butterworth."""
    k = math.tan(math.pi * fc / fs)
    a0 = 1.0 + 2.0 * zeta * k + k * k
    b = np.array([k * k, 2 * k * k, k * k]) / a0
    a = np.array([1.0, 2.0 * (k * k - 1.0) / a0, (1.0 - 2.0 * zeta * k + k * k) / a0])
    return b, a


def _impulse(b: np.ndarray, a: np.ndarray, n: int) -> np.ndarray:
    h = np.zeros(n)
    y1 = y2 = 0.0
    for i in range(n):
        x0 = 1.0 if i == 0 else 0.0
        x1 = 1.0 if i == 1 else 0.0
        x2 = 1.0 if i == 2 else 0.0
        y = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[1] * y1 - a[2] * y2
        h[i] = y
        y2, y1 = y1, y
    return h


def _causal_filter(x: np.ndarray, fc: float, zeta: float, fs: float = FS_SIM) -> np.ndarray:
    """Causal 2nd-order IIR along axis 0 via FFT convolution of its (truncated) impulse response.

    The signal is taken as constant at x[0] before t = 0 (filter at steady state).
    """
    b, a = _lowpass2_coeffs(fc, zeta, fs)
    n_taps = int(min(len(x), math.ceil(40.0 / (zeta * _TWO_PI * fc) * fs) + 8))
    h = _impulse(b, a, n_taps)
    x0 = x[:1]
    xx = x - x0
    n = len(x)
    nfft = 1 << int(math.ceil(math.log2(n + n_taps)))
    hf = np.fft.rfft(h, nfft)
    if xx.ndim == 2:
        hf = hf[:, None]
    y = np.fft.irfft(np.fft.rfft(xx, nfft, axis=0) * hf, nfft, axis=0)[:n]
    return y + x0 * h.sum()


def _smooth(x: np.ndarray, width_s: float, fs: float = FS_SIM) -> np.ndarray:
    """Zero-phase triangular smoothing (two centred boxcars of width_s/2), edges held."""
    w = max(1, int(round(width_s * fs / 2)) | 1)
    half = w // 2
    y = x
    for _ in range(2):
        p = np.concatenate([np.full(half + 1, y[0]), y, np.full(half, y[-1])])
        c = np.cumsum(p)
        y = (c[w:] - c[:-w]) / w
    return y


def _rot(axis: str, ang: np.ndarray) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    o, z = np.ones_like(ang), np.zeros_like(ang)
    if axis == "x":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def euler_zxy_rates_to_body(phi: np.ndarray, theta: np.ndarray, dphi: np.ndarray, dtheta: np.ndarray,
                            dpsi: np.ndarray) -> np.ndarray:
    """Paper eq. (3): body angular velocity (N, 3) rad/s from ZXY Euler angles and rates."""
    cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    return np.stack([ct * dphi - st * cp * dpsi, dtheta + sp * dpsi, st * dphi + cp * ct * dpsi], axis=-1)


# ---------------------------------------------------------------------------------------------
# speed profile


def _speed_profile(track: Track, n_laps: int, ds: float, start_still: float):
    """Forward-backward speed over n_laps on an s grid: lateral limit, friction ellipse.

    Returns s grid (m), horizontal speed (m/s) and dwell (s) at each grid node.
    """
    lap = track.length
    n_lap = int(round(lap / ds))
    s_lap = np.arange(n_lap) * (lap / n_lap)
    k_lap = np.interp(s_lap, track.s, track.kappa)
    s = (np.arange(n_lap * n_laps + 1) * (lap / n_lap))
    kap = np.abs(np.concatenate([np.tile(k_lap, n_laps), k_lap[:1]]))
    vmax = np.minimum(track.v_top, np.sqrt(track.a_lat_max / np.maximum(kap, 1e-9)))
    dwell = np.zeros_like(s)
    dwell[0] = start_still
    vmax[0] = 0.0
    for s_stop, d in track.stops:
        idx = int(round(s_stop / lap * n_lap)) + n_lap * np.arange(n_laps)
        vmax[idx] = 0.0
        dwell[idx] = d
    a_lim = 1.0 / (track.a_lat_max * track.a_lat_max)
    v = vmax.tolist()
    kl = kap.tolist()
    step = s[1] - s[0]
    vt2 = track.v_top**2
    acc, brk = track.a_acc_max, track.a_brk_max
    for i in range(len(v) - 1):
        vi = v[i]
        lat = vi * vi * kl[i]
        ell = max(0.2, math.sqrt(max(0.0, 1.0 - lat * lat * a_lim)))
        a = acc * ell * max(0.05, 1.0 - vi * vi / vt2)
        cand = math.sqrt(vi * vi + 2.0 * a * step)
        if cand < v[i + 1]:
            v[i + 1] = cand
    for i in range(len(v) - 2, -1, -1):
        vn = v[i + 1]
        lat = vn * vn * kl[i]
        ell = max(0.2, math.sqrt(max(0.0, 1.0 - lat * lat * a_lim)))
        cand = math.sqrt(vn * vn + 2.0 * brk * ell * step)
        if cand < v[i]:
            v[i] = cand
    return s, np.asarray(v), dwell


# ---------------------------------------------------------------------------------------------
# the simulation


def _ride_settings(scenario: str, duration_s: float | None, faults: str | Iterable[str], options: dict
                   ) -> tuple[tuple[str, ...], SimOptions, int, float]:
    """(fault names, options, decimation to fs_out, duration in s) of a ride; ValueError for a bad one."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known scenarios: {', '.join(SCENARIOS)}")
    fault_names = parse_faults([*_SCENARIO_FAULTS.get(scenario, ()), *parse_faults(faults)])
    try:
        opt = SimOptions(**options)
    except TypeError as exc:
        raise ValueError(f"bad simulator option: {exc}") from None
    dec = check_options(opt)
    if fault_names and dec != _DEC:
        raise ValueError(f"faults are simulated at {FS_OUT:g} Hz only (fs_out = {opt.fs_out:g} Hz); "
                         f"ride the faults at fs_out = {FS_OUT:g}")
    duration = DEFAULT_DURATION_S[scenario] if duration_s is None else float(duration_s)
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError("duration_s must be positive")
    too_short = too_short_for_rate(duration, opt.fs_out)
    if too_short:
        raise ValueError(too_short)
    return fault_names, opt, dec, duration


def too_short_for_rate(duration_s: float, fs_out: float) -> str | None:
    """Why a ride of duration_s (s) at fs_out (Hz) is too short to simulate (fewer than two samples), or None."""
    if round(duration_s * fs_out) >= 1:
        return None
    return f"a ride of {duration_s:g} s at {fs_out:g} Hz has fewer than two samples: at least {1.0 / fs_out:g} s"


def simulate(scenario: str = "circuit", duration_s: float | None = None, seed: int = 1,
             faults: str | Iterable[str] = (), **options) -> SimulatedRide:
    """Simulate a ride of duration_s seconds (default per scenario) with seed; see SimOptions.

    faults: names from ride_faults.FAULT_NAMES (a comma list, or 'all'); the `faults`
    scenario has them all. Without faults the ride is exactly the same as before. The optional
    sensor errors of SimOptions draw from their own generator (seed, _IMU_ERROR_STREAM), so with
    them off a ride is bit for bit the same as without them. Faults need fs_out = 100 Hz.
    """
    fault_names, opt, dec, duration = _ride_settings(scenario, duration_s, faults, options)
    rng = np.random.default_rng(seed)
    track = TRACKS[_SCENARIO_TRACK.get(scenario, scenario)]()
    dt = 1.0 / FS_SIM

    # --- speed profile along the tiled track, then time parametrisation ----------------------
    ds = 0.5
    lap_time_vmax = float(np.sum(np.diff(track.s) / np.minimum(
        track.v_top, np.sqrt(track.a_lat_max / np.maximum(np.abs(track.kappa[1:]), 1e-9)))))
    n_laps = int(math.ceil((duration + 5.0) / max(lap_time_vmax, 1.0))) + 1
    s_grid, v_grid, dwell = _speed_profile(track, n_laps, ds, opt.start_still_s)
    dtn = 2.0 * np.diff(s_grid) / (v_grid[1:] + v_grid[:-1])
    t_arr = np.concatenate([[0.0], np.cumsum(dtn)]) + np.concatenate([[0.0], np.cumsum(dwell[:-1])])
    t_dep = t_arr + dwell
    a_seg = (v_grid[1:] ** 2 - v_grid[:-1] ** 2) / (2.0 * np.diff(s_grid))  # constant per interval
    n_out = int(round(duration * opt.fs_out)) + 1
    n = (n_out - 1) * dec + 1
    t = np.arange(n) * dt
    # pad so that the zero-phase smoothing has data on both ends; v(t) exact within intervals
    pad = 1000
    tp = np.arange(-pad, n + pad) * dt
    seg = np.clip(np.searchsorted(t_dep, tp, side="right") - 1, 0, len(dtn) - 1)
    tau = np.clip(tp - t_dep[seg], 0.0, dtn[seg])
    vh = _smooth(v_grid[seg] + a_seg[seg] * tau, 0.4)
    vh[vh < 1e-6] = 0.0
    sh = np.concatenate([[0.0], np.cumsum(0.5 * (vh[1:] + vh[:-1]) * dt)])
    sh = np.maximum((sh - sh[pad])[pad:pad + n], 0.0)
    vh = vh[pad:pad + n]

    # --- road geometry under the bike (time domain, smoothed: the wheel filters the road) ----
    lap = track.length
    s_lap = np.mod(sh, lap)
    kap = _smooth(np.interp(s_lap, track.s, track.kappa), 0.15)
    bank = _smooth(np.interp(s_lap, track.s, track.bank), 0.4)
    grade = _smooth(np.interp(s_lap, track.grade_s, track.grade), 0.4)
    psi_p = np.concatenate([[0.0], np.cumsum(0.5 * (kap[1:] * vh[1:] + kap[:-1] * vh[:-1]) * dt)])
    vc = np.stack([vh * np.cos(psi_p), vh * np.sin(psi_p), vh * grade], axis=1)  # contact velocity
    ac = np.gradient(vc, dt, axis=0)
    speed = np.linalg.norm(vc, axis=1)
    v_dot = np.gradient(speed, dt)

    # --- attitude relative to the road -----------------------------------------------------
    a_lat = kap * vh * vh  # horizontal centripetal acceleration, left > 0
    t_tyre, h = opt.tyre_t, opt.cog_h
    # balance: the specific force lies in the bike's plane; the lean is about the road's (inclined)
    # x axis, so the force is resolved on the road's lateral axis (horizontal) and on its normal
    # before bank: (g + a_z) cos(grade angle) - a_horizontal_forward sin(grade angle), which leaves
    # out the along-road acceleration on a grade (its vertical part is no lift)
    cos_g = 1.0 / np.sqrt(1.0 + grade * grade)
    a_fwd_h = ac[:, 0] * np.cos(psi_p) + ac[:, 1] * np.sin(psi_p)
    f_normal = (G + ac[:, 2] - grade * a_fwd_h) * cos_g
    phi_thin_rel = -np.arctan2(a_lat, f_normal) - bank
    phi_qs = phi_thin_rel + np.arcsin(np.clip(t_tyre * np.sin(phi_thin_rel) / (h - t_tyre), -1, 1))
    phi_rel = _causal_filter(phi_qs, opt.lean_hz, opt.lean_zeta)
    beta = _causal_filter(opt.sideslip_per_alat * a_lat, opt.lean_hz, opt.lean_zeta)
    # speed-scaled road excitation (heave and a little pitch), seeded
    m = np.tanh(speed / 8.0)
    heave = np.zeros(n)
    pitch_road = np.zeros(n)
    for k, (f, amp) in enumerate(((1.1, 1.0), (1.7, 0.6), (2.6, 0.35), (3.9, 0.15))):
        f_k = f * (1.0 + 0.15 * rng.uniform(-1, 1))
        heave += opt.heave_m * amp * np.sin(_TWO_PI * f_k * t + rng.uniform(0, _TWO_PI))
        if k < 2:
            pitch_road += math.radians(0.15) * amp * np.sin(_TWO_PI * 1.3 * f_k * t + rng.uniform(0, _TWO_PI))
    heave *= m
    pitch_road *= m
    # suspension pitch from the load transfer of the longitudinal tyre force m (dV/dt + g sin(grade
    # angle)): a steady climb squats like accelerating, a steady descent dives like braking
    f_long = v_dot + G * grade * cos_g
    theta_s = _causal_filter(-opt.pitch_per_accel * f_long, opt.pitch_hz, opt.pitch_zeta) + pitch_road

    theta_g = -np.arctan(grade)
    r_road = _rot("z", psi_p) @ _rot("y", theta_g) @ _rot("x", bank)
    r_body = r_road @ _rot("z", beta) @ _rot("x", phi_rel) @ _rot("y", theta_s)
    phi = np.arcsin(np.clip(r_body[:, 2, 1], -1, 1))
    theta = np.arctan2(-r_body[:, 2, 0], r_body[:, 2, 2])
    psi = np.unwrap(np.arctan2(-r_body[:, 0, 1], r_body[:, 1, 1]))
    nrm = r_road[:, :, 2]
    zb = r_body[:, :, 2]
    # lean relative to the road as the telemeters see it: atan((n . y_b) / (n . z_b)), eq. (1)
    roll_road = np.arctan2(np.einsum("ni,ni->n", nrm, r_body[:, :, 1]), np.einsum("ni,ni->n", nrm, zb))
    del r_road

    # --- IMU point: contact + t n + (heave - t) z_b + R r_imu; a = a_contact + d2/dt2 offset
    off = t_tyre * nrm + (heave - t_tyre)[:, None] * zb + r_body @ np.asarray(opt.imu_pos, float)
    a_imu = ac + np.gradient(np.gradient(off, dt, axis=0), dt, axis=0)
    f_inertial = a_imu + np.array([0.0, 0.0, G])
    f_body = np.einsum("nji,nj->ni", r_body, f_inertial)  # R^T f
    dphi, dtheta, dpsi = (np.gradient(x, dt) for x in (phi, theta, psi))
    omega = euler_zxy_rates_to_body(phi, theta, dphi, dtheta, dpsi)

    # --- telemeters: distance along -z_b to the road plane (through the contact point) -----
    tx, tz = opt.telemeter_pos
    n_dot_zb = np.einsum("ni,ni->n", nrm, zb)
    base = t_tyre + (heave - t_tyre) * n_dot_zb
    dists = []
    for side in (1.0, -1.0):
        p = r_body @ np.array([tx, side * opt.telemeter_l / 2, tz])
        dists.append((base + np.einsum("ni,ni->n", nrm, p)) / n_dot_zb)
    del r_body

    # --- decimate to fs_out (100 Hz) ---------------------------------------------------------
    idx = np.arange(n_out) * dec
    out_t = idx * dt
    gyro_true, accel_true = omega[idx], f_body[idx]

    # --- IMU sensor chain --------------------------------------------------------------------
    # the sensors' own errors first: measured = (I + diag(scale) + misalignment) @ true
    err_rng = np.random.default_rng([seed, _IMU_ERROR_STREAM])
    gyro_m = _sensor_matrix(err_rng, opt.gyro_scale_error, opt.gyro_misalignment_deg)
    accel_m = _sensor_matrix(err_rng, opt.accel_scale_error, opt.accel_misalignment_deg)
    gyro_1k = omega @ gyro_m.T if np.any(gyro_m != np.eye(3)) else omega
    acc_1k = f_body @ accel_m.T if np.any(accel_m != np.eye(3)) else f_body
    gyro_bias = np.zeros(3)
    accel_bias = np.zeros(3)
    if opt.noise:
        f_eng = opt.engine_idle_hz + opt.engine_hz_per_mps * speed
        ph = np.cumsum(_TWO_PI * f_eng * dt)
        amp = opt.vibration_accel * (0.25 + 0.75 * np.tanh(speed / 20.0))
        vib = np.stack([0.5 * np.sin(ph + 0.3), 0.3 * np.sin(2 * ph + 1.1), np.sin(ph)], axis=1) * amp[:, None]
        acc_1k = acc_1k + vib
        gyro_1k = gyro_1k + math.radians(opt.vibration_gyro_dps) * np.stack(
            [np.sin(ph + 2.0), 0.5 * np.sin(ph), 0.3 * np.sin(2 * ph)], axis=1)
    if opt.lowpass:
        both = _causal_filter(np.concatenate([gyro_1k, acc_1k], axis=1), opt.lowpass_hz, 1 / math.sqrt(2))
        gyro_1k, acc_1k = both[:, :3], both[:, 3:]
    gyro = gyro_1k[idx].copy()
    accel_meas = acc_1k[idx].copy()
    del gyro_1k, acc_1k, omega, f_body
    dist_left, dist_right = dists[0][idx].copy(), dists[1][idx].copy()
    if opt.noise:
        lo, hi = opt.gyro_bias_dps
        gyro_bias = np.radians(rng.uniform(lo, hi, 3) * rng.choice([-1.0, 1.0], 3))
        lo, hi = opt.accel_bias
        accel_bias = rng.uniform(lo, hi, 3) * rng.choice([-1.0, 1.0], 3)
        gyro += gyro_bias + math.radians(opt.gyro_noise_dps) * rng.standard_normal((n_out, 3))
        accel_meas += accel_bias + opt.accel_noise * rng.standard_normal((n_out, 3))
        dist_left += opt.telemeter_noise_m * rng.standard_normal(n_out)
        dist_right += opt.telemeter_noise_m * rng.standard_normal(n_out)
    gyro_drift = _gyro_drift(err_rng, opt, out_t)
    if gyro_drift.size:
        gyro += gyro_drift

    plan = plan_faults(fault_names, seed, speed[idx], phi[idx]) if fault_names else FaultPlan()

    # --- wheel encoders ------------------------------------------------------------------
    acc_pos = np.clip(v_dot, 0.0, None)
    brk = np.clip(-v_dot, 0.0, None)
    lock = np.clip((brk - 8.0) / 1.0, 0.0, 1.0)
    slip_r = opt.rear_slip_accel * acc_pos - opt.rear_slip_brake * brk
    slip_f = -opt.front_slip_brake * brk - opt.front_lock_slip * lock * lock * (3 - 2 * lock)
    v_front = speed * np.sqrt(1.0 + (kap * opt.wheelbase) ** 2)
    wheels = []
    wheel_mps = []  # what a wheel-speed sensor with the nominal radius reads (as ABS units report it)
    start_counts = rng.integers(0, 2**16, 2)
    for wheel, v_w, slip, r0, tt, c0 in (
            ("front", v_front, slip_f, opt.front_radius, opt.front_tyre_t, start_counts[0]),
            ("rear", speed, slip_r, opt.rear_radius, opt.rear_tyre_t, start_counts[1])):
        r_eff = r0 - tt * (1.0 - np.cos(phi_rel))
        w = v_w * (1.0 + slip) / r_eff
        wheel_mps.append(w[idx] * r0)
        ang = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
        count, edge = _encoder(ang, t, idx, opt, int(c0))
        power_up = plan.power_up_s(wheel)
        if power_up is not None:  # the sensor restarts: count from 0, its clock from 0
            j_on = int(round(power_up * FS_SIM))
            pitch = _TWO_PI / opt.teeth
            after = idx >= j_on
            count[after], edge[after] = _encoder(
                ang[j_on:] - math.floor(ang[j_on] / pitch) * pitch, t[j_on:] - t[j_on], idx[after] - j_on,
                replace(opt, encoder_clock_start_us=0), 0)
        wheels.append((count, edge))
    (front_count, front_edge), (rear_count, rear_edge) = wheels

    yaw_out = np.mod(psi[idx] + math.pi, _TWO_PI) - math.pi
    ride = SimulatedRide(
        scenario=scenario, seed=seed, t=out_t, roll=phi[idx], pitch=theta[idx], yaw=yaw_out,
        roll_road=roll_road[idx], speed=speed[idx], accel=v_dot[idx], gyro=gyro, accel_meas=accel_meas,
        front_count=front_count, front_edge_us=front_edge, rear_count=rear_count, rear_edge_us=rear_edge,
        dist_left=dist_left, dist_right=dist_right, gyro_true=gyro_true, accel_true=accel_true,
        yaw_rate=dpsi[idx], bank=bank[idx], grade=grade[idx], gyro_bias=gyro_bias, accel_bias=accel_bias,
        front_wheel_mps=wheel_mps[0], rear_wheel_mps=wheel_mps[1], options=asdict(opt),
        fault=np.zeros(n_out, np.uint32), gyro_drift=gyro_drift, gyro_matrix=gyro_m, accel_matrix=accel_m)
    if plan.events:
        apply_faults(ride, plan)
    if opt.gyro_lsb_dps > 0:  # quantisation of the sensor output, last (after the faults too)
        lsb = math.radians(opt.gyro_lsb_dps)
        ride.gyro = np.round(ride.gyro / lsb) * lsb
    if opt.accel_lsb > 0:
        ride.accel_meas = np.round(ride.accel_meas / opt.accel_lsb) * opt.accel_lsb
    return ride


def check_options(opt: SimOptions) -> int:
    """The decimation 1000 Hz / fs_out of valid options; ValueError saying what is wrong."""
    fs = opt.fs_out
    ok = isinstance(fs, (int, float)) and math.isfinite(fs) and MIN_FS_OUT_HZ <= fs <= FS_SIM
    dec = FS_SIM / fs if ok else 0.0
    if dec < 1 or abs(dec - round(dec)) > 1e-9:
        raise ValueError(f"fs_out must be {MIN_FS_OUT_HZ:g} to {FS_SIM:g} Hz and divide {FS_SIM:g} Hz into an integer "
                         f"decimation (e.g. 50, 100, 200), not {fs!r}")
    for name in ("gyro_scale_error", "accel_scale_error", "gyro_misalignment_deg", "accel_misalignment_deg",
                 "gyro_bias_walk_dps", "accel_lsb", "gyro_lsb_dps"):
        value = getattr(opt, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a number >= 0, not {value!r}")
    if len(opt.gyro_bias_ramp_dps) != 3 or len(opt.gyro_bias_ramp_s) != 2:
        raise ValueError("gyro_bias_ramp_dps takes 3 values (x, y, z) and gyro_bias_ramp_s 2 (start, end)")
    t0, t1 = opt.gyro_bias_ramp_s
    if any(opt.gyro_bias_ramp_dps) and not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ValueError(f"gyro_bias_ramp_s must be (start, end) with end > start, not {opt.gyro_bias_ramp_s!r}")
    return int(round(dec))


def _sensor_matrix(err_rng: np.random.Generator, scale_bound: float, misalignment_deg: float) -> np.ndarray:
    """I + diag(scale) + off-diagonal misalignment (rad), each entry +-[0.5, 1] x its bound.

    The draws are made whatever the bounds (the same unit pattern scaled), so an option set's
    matrix does not depend on which other errors are on.
    """
    mag = err_rng.uniform(0.5, 1.0, (3, 3)) * err_rng.choice([-1.0, 1.0], (3, 3))
    m = np.eye(3)
    if scale_bound:
        m += scale_bound * np.diag(np.diag(mag))
    if misalignment_deg:
        m += math.radians(misalignment_deg) * (mag - np.diag(np.diag(mag)))
    return m


def _gyro_drift(err_rng: np.random.Generator, opt: SimOptions, t: np.ndarray) -> np.ndarray:
    """(N, 3) rad/s gyro bias random walk + thermal ramp at the output samples t; (0, 3) if off."""
    drift = np.zeros((len(t), 3))
    on = False
    if opt.gyro_bias_walk_dps > 0:
        step = math.radians(opt.gyro_bias_walk_dps) * math.sqrt(t[1] - t[0] if len(t) > 1 else 0.0)
        walk = np.cumsum(step * err_rng.standard_normal((len(t), 3)), axis=0)
        drift += walk - walk[0]  # from 0 at t = 0
        on = True
    if any(opt.gyro_bias_ramp_dps):
        t0, t1 = opt.gyro_bias_ramp_s
        frac = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        drift += np.radians(np.asarray(opt.gyro_bias_ramp_dps, float))[None, :] * frac[:, None]
        on = True
    return drift if on else np.zeros((0, 3))


def _encoder(ang: np.ndarray, t: np.ndarray, idx: np.ndarray, opt: SimOptions, c0: int):
    """Tooth count (uint16, wraps) and latest edge time (uint32 us, wraps) at the samples idx."""
    pitch = _TWO_PI / opt.teeth
    n_edges = int(ang[-1] // pitch)
    levels = np.arange(1, n_edges + 1) * pitch
    j = np.searchsorted(ang, levels, side="left")
    j = np.clip(j, 1, len(ang) - 1)
    a0, a1 = ang[j - 1], ang[j]
    frac = np.clip((levels - a0) / np.maximum(a1 - a0, 1e-300), 0.0, 1.0)
    t_edge = t[j - 1] + frac * (t[1] - t[0])
    clock = lambda tt: opt.encoder_clock_start_us + np.floor(tt * 1e6 * (1 + 1e-6 * opt.encoder_clock_ppm))  # noqa: E731
    edge_us = np.concatenate([[opt.encoder_clock_start_us], clock(t_edge)]).astype(np.int64)
    count = np.searchsorted(levels, ang[idx], side="right")
    out_count = ((count + c0) % 2**16).astype(np.uint16)
    out_edge = (edge_us[count] % 2**32).astype(np.uint32)
    return out_count, out_edge


# ---------------------------------------------------------------------------------------------
# output: candump log and truth CSV


def _frame_times_us(ride: SimulatedRide, t0: float, faulted: bool = True) -> np.ndarray:
    """(K, 5) integer log timestamps (us) of the frames of each cycle, in FRAME_ORDER.

    faulted: include the receive delays of the time-jitter fault (ride.frame_delay_us).
    """
    rng = np.random.default_rng([ride.seed, 0x5CA1AB1E])
    k = len(ride.t)
    base = int(round(t0 * 1e6)) + np.round(ride.t * 1e6).astype(np.int64)
    latency, jitter_max = _cycle_latencies(ride)
    jitter = rng.integers(0, jitter_max, size=(k, len(FRAME_ORDER)))
    times = base[:, None] + latency[None, :] + jitter
    if faulted and ride.frame_delay_us.size:
        times = times + ride.frame_delay_us
    return times


def _cycle_latencies(ride: SimulatedRide) -> tuple[np.ndarray, int]:
    """Per-frame nominal latencies (us, FRAME_ORDER) and the jitter bound of the ride's rate: those
    of 100 Hz, scaled by 100 / fs_out above 100 Hz so that a cycle's frames stay in order within it."""
    fs = float(ride.options.get("fs_out", FS_OUT)) if ride.options else FS_OUT
    if fs <= FS_OUT:
        return np.asarray(_LATENCY_US, np.int64), _JITTER_MAX_US
    scale = FS_OUT / fs
    latency = np.round(np.asarray(_LATENCY_US, float) * scale).astype(np.int64)
    return latency, max(1, int(_JITTER_MAX_US * scale))


def _write_lines(path: str | Path, cols: list[list[str]], times: np.ndarray, lost: np.ndarray | None) -> int:
    """Write the frame lines cols[j][k] (message j of cycle k) in arrival order; returns the count.

    Without lost frames or receive delays (times non-decreasing in cycle order) that is the
    cycle order; otherwise the frames that were sent, sorted by time (stable).
    """
    k = len(cols[0]) if cols else 0
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        if lost is None and (k == 0 or np.all(np.diff(times.reshape(-1)) >= 0)):
            for start in range(0, k, 20000):
                fh.write("".join(line for row in zip(*(c[start:start + 20000] for c in cols), strict=True)
                                 for line in row))
            return k * len(cols)
        flat = times.reshape(-1)
        sent = np.ones(flat.size, bool) if lost is None else ~lost.reshape(-1)
        order = np.nonzero(sent)[0]
        order = order[np.argsort(flat[order], kind="stable")]
        m = len(cols)
        fh.write("".join(cols[i % m][i // m] for i in order.tolist()))
        return int(order.size)


def _fmt_ts(us: int) -> str:
    return f"{us // 1_000_000}.{us % 1_000_000:06d}"


def _pack(msg, values: dict[str, np.ndarray], k: int) -> list[str]:
    """k frames of a DBC message as hex strings: vectorised for little-endian integer signals in up to
    8 bytes, else (big-endian or float signals, CAN FD lengths) frame by frame through cantools."""
    if msg.length > 8 or any(sig.byte_order != "little_endian" or sig.is_float for sig in msg.signals):
        return _pack_with_cantools(msg, values, k)
    payload = np.zeros(k, dtype=np.uint64)
    for sig in msg.signals:
        v = np.asarray(values[sig.name], dtype=float)
        if sig.minimum is not None or sig.maximum is not None:
            v = np.clip(v, sig.minimum, sig.maximum)
        raw = np.round((v - sig.offset) / sig.scale).astype(np.int64)
        if sig.is_signed:
            raw = np.clip(raw, -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1)
        else:
            raw = np.clip(raw, 0, (1 << sig.length) - 1)
        raw = raw.astype(np.uint64) & np.uint64((1 << sig.length) - 1)
        payload |= raw << np.uint64(sig.start)
    data = payload.astype("<u8").view(np.uint8).reshape(k, 8)[:, : msg.length]
    h = data.tobytes().hex().upper()
    w = 2 * msg.length
    return [h[i * w:(i + 1) * w] for i in range(k)]


def _pack_with_cantools(msg, values: dict[str, np.ndarray], k: int) -> list[str]:
    """k frames of any DBC message through cantools' encoder (values clipped into each signal's range;
    integers rounded as the vectorised path does); hex strings."""
    columns = {}
    for sig in msg.signals:
        v = np.asarray(values[sig.name], dtype=float)
        if sig.minimum is not None or sig.maximum is not None:
            v = np.clip(v, sig.minimum, sig.maximum)
        if not sig.is_float:
            raw = np.round((v - sig.offset) / sig.scale)
            lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else \
                (0, (1 << sig.length) - 1)
            v = np.clip(raw, lo, hi) * sig.scale + sig.offset
        columns[sig.name] = v.tolist()
    names = list(columns)
    return [msg.encode(dict(zip(names, row, strict=True)), scaling=True, strict=False).hex().upper()
            for row in zip(*(columns[n] for n in names), strict=True)] if names else ["00" * msg.length] * k


def _cycle_counter(ride: SimulatedRide, col: int) -> np.ndarray:
    """The cycle number a frame's rolling counter shows (frozen by the imu-frozen fault)."""
    return ride.frame_counter[:, col] if ride.frame_counter.size else np.arange(len(ride.t))


def _signal_values(ride: SimulatedRide) -> dict[str, dict[str, np.ndarray]]:
    ctr = [_cycle_counter(ride, j) % 16 for j in range(len(FRAME_ORDER))]
    gyro = np.degrees(ride.gyro)
    return {
        "WHEEL_FRONT": {"FrontToothCount": ride.front_count, "FrontEdgeTime": ride.front_edge_us,
                        "FrontCounter": ctr[0]},
        "WHEEL_REAR": {"RearToothCount": ride.rear_count, "RearEdgeTime": ride.rear_edge_us,
                       "RearCounter": ctr[1]},
        "OPTICAL_TELEMETER": {"DistLeft": ride.dist_left, "DistRight": ride.dist_right},
        "IMU_GYRO": {"GyroX": gyro[:, 0], "GyroY": gyro[:, 1], "GyroZ": gyro[:, 2], "GyroCounter": ctr[3]},
        "IMU_ACCEL": {"AccelX": ride.accel_meas[:, 0], "AccelY": ride.accel_meas[:, 1],
                      "AccelZ": ride.accel_meas[:, 2], "AccelCounter": ctr[4]},
    }


def write_candump(ride: SimulatedRide, path: str | Path, dbc_path: str | Path = DEFAULT_DBC,
                  channel: str = "can0", t0: float = 1_700_000_000.0) -> int:
    """Write the ride as a `candump -L` log (frames encoded per the DBC); returns the frame count.

    The DBC must define the motoekf input messages (FRAME_ORDER); ValueError saying why
    otherwise (check_simulator_dbc). Lost frames (faults) are left out, delayed ones written where
    they arrive.
    """
    problem = check_simulator_dbc(dbc_path)
    if problem:
        raise ValueError(problem)
    db = load_bus_definition(Path(dbc_path))
    k = len(ride.t)
    values = _signal_values(ride)
    ts = _frame_times_us(ride, t0)
    cols = []
    for j, name in enumerate(FRAME_ORDER):
        msg = db.get_message_by_name(name)
        hexes = _pack(msg, values[name], k)
        prefix = f") {channel} {msg.frame_id:03X}#"
        cols.append([f"({_fmt_ts(int(us))}{prefix}{hx}\n" for us, hx in zip(ts[:, j].tolist(), hexes,
                                                                                  strict=True)])
    return _write_lines(path, cols, ts, ride.frame_lost if ride.frame_lost.size else None)


def _messages_by_frame_id(config) -> dict:
    """The config's input messages by frame ID, found by name (cantools' lookup by ID cannot tell an extended
    ID of 0x7FF or less from a standard one)."""
    names = [ref.message for ref in config.imu.values()]
    for spec in config.wheels.values():
        if spec is not None:
            names += [ref.message for ref in (spec.speed, spec.tooth_count, spec.edge_time) if ref is not None]
    names += [*config.e2e, config.trigger]
    return {m.frame_id: m for m in map(config.db.get_message_by_name, names)}


def ground_speed_ratio(ride: SimulatedRide, wheel: str) -> np.ndarray:
    """The ground speed over what the wheel's rate times its nominal radius gives (1): the rolling radius at
    the lean relative to the road over the upright one (the simulator's tyre of ``<wheel>_tyre_t`` profile)."""
    opt = ride.options
    radius, profile = opt[f"{wheel}_radius"], opt[f"{wheel}_tyre_t"]
    return 1.0 - profile / radius * (1.0 - np.cos(ride.roll_road))


def _wheel_signals(ride: SimulatedRide, config, per_message: dict[int, dict[str, np.ndarray]],
                   sources: dict[int, set[int]]) -> None:
    """Each configured wheel's signals (a speed, or a tooth count and edge time) into ``per_message`` by frame ID,
    its FRAME_ORDER column into ``sources``."""
    for name, spec in config.wheels.items():
        if spec is None:
            continue
        col = FRAME_ORDER.index("WHEEL_FRONT" if name == "front" else "WHEEL_REAR")
        if spec.speed is not None:
            wheel_mps = ride.front_wheel_mps if name == "front" else ride.rear_wheel_mps
            if not spec.lean_corrected:  # a unit that sends the ground speed: its wheel rate x the radius at lean
                wheel_mps = wheel_mps * ground_speed_ratio(ride, name)
            per_message.setdefault(spec.speed.frame_id, {})[spec.speed.signal] = wheel_mps / spec.speed.factor
            sources.setdefault(spec.speed.frame_id, set()).add(col)
            continue
        count, edge = (ride.front_count, ride.front_edge_us) if name == "front" else (
            ride.rear_count, ride.rear_edge_us)
        per_message.setdefault(spec.tooth_count.frame_id, {})[spec.tooth_count.signal] = count
        per_message.setdefault(spec.edge_time.frame_id, {})[spec.edge_time.signal] = edge
        sources.setdefault(spec.tooth_count.frame_id, set()).add(col)
        sources.setdefault(spec.edge_time.frame_id, set()).add(col)


def write_candump_for_config(ride: SimulatedRide, path: str | Path, config, channel: str = "can0",
                             t0: float = 1_700_000_000.0) -> int:
    """Write the ride in the bus layout of any motoekf config (its DBC and input mapping).

    Each input signal gets the ride's value in the DBC's unit (SI / the config's factor),
    in the sensor axes the config's IMU mounting implies; a wheel with a speed signal
    gets that wheel's circumferential speed at the nominal radius (slip and lean included,
    as an ABS unit reports it); signals named ...Counter count cycles; other signals
    are 0 (clipped into range). The trigger message is the last of each cycle and carries
    the time of the truth CSV's row, so write_truth_csv's t still joins. Faults map onto the
    layout by the frames whose signals a message carries (ride_faults.py). Returns the frame count.
    """
    k = len(ride.t)
    times = _frame_times_us(ride, t0, faulted=False)
    i_gyro, i_accel = FRAME_ORDER.index("IMU_GYRO"), FRAME_ORDER.index("IMU_ACCEL")
    t_first, t_trigger = times[:, 0], times[:, i_accel]
    # body = M sensor  =>  sensor = M^T body (M is a rotation)
    m = np.asarray(config.imu_matrix, dtype=float)
    sensor = {"gyro": ride.gyro @ m, "accel": ride.accel_meas @ m}
    per_message: dict[int, dict[str, np.ndarray]] = {}
    sources: dict[int, set[int]] = {}  # FRAME_ORDER columns whose signals each message carries
    for key, ref in config.imu.items():
        kind, axis = key.split("_")
        per_message.setdefault(ref.frame_id, {})[ref.signal] = sensor[kind][:, "xyz".index(axis)] / ref.factor
        sources.setdefault(ref.frame_id, set()).add(i_gyro if kind == "gyro" else i_accel)
    _wheel_signals(ride, config, per_message, sources)
    e2e = {s.frame_id: s for s in config.e2e.values()}  # inputs.e2e: alive counters, OK status, CRC
    message_of = _messages_by_frame_id(config)
    for frame_id, spec in e2e.items():
        values = per_message.setdefault(frame_id, {})
        if spec.counter is not None:  # the alive counter freezes with a frozen IMU
            src = sorted(sources.get(frame_id, ()), reverse=True)
            cycle = _cycle_counter(ride, src[0]) if src else np.arange(k)
            values[spec.counter.signal] = cycle % (1 << spec.counter.bits)
        for name, ok in spec.status:
            sig = message_of[frame_id].get_signal_by_name(name)
            values[name] = np.full(k, min(ok) * sig.scale + sig.offset)  # an OK raw value, as physical
    others = sorted(i for i in per_message if i != config.trigger_id)
    order = [*others, config.trigger_id]
    lost = np.zeros((k, len(order)), bool) if ride.frame_lost.size else None
    cols = []
    all_us = np.zeros((k, len(order)), np.int64)
    for j, frame_id in enumerate(order):
        msg = message_of[frame_id]
        values = per_message.get(frame_id, {})
        src = sorted(sources.get(frame_id, ()), reverse=True)  # IMU columns first
        cycle = _cycle_counter(ride, src[0]) if src else np.arange(k)
        full = {}
        for sig in msg.signals:
            if sig.name in values:
                full[sig.name] = values[sig.name]
            elif sig.name.lower().endswith("counter"):
                full[sig.name] = cycle % (1 << sig.length)
            else:
                full[sig.name] = np.zeros(k)
        hexes = _pack(msg, full, k)
        if frame_id in e2e and e2e[frame_id].crc is not None:
            from ..bus.e2e import MessageE2e  # the receiver's own CRC definition

            seal = MessageE2e(e2e[frame_id], msg).seal
            hexes = [seal(bytes.fromhex(hx)).hex().upper() for hx in hexes]
        us = t_trigger if frame_id == config.trigger_id else t_first + (t_trigger - t_first) * j // len(order)
        if src and ride.frame_delay_us.size:  # the trigger keeps IMU_ACCEL's time: the truth's t
            us = us + ride.frame_delay_us[:, i_accel if frame_id == config.trigger_id else src[0]]
        if lost is not None and src:
            lost[:, j] = ride.frame_lost[:, src].any(axis=1)
        all_us[:, j] = us
        prefix = f") {channel} {msg.frame_id:03X}#" if not msg.is_extended_frame else f") {channel} {msg.frame_id:08X}#"
        cols.append([f"({_fmt_ts(int(u))}{prefix}{hx}\n" for u, hx in zip(us.tolist(), hexes, strict=True)])
    return _write_lines(path, cols, all_us, lost)


TRUTH_COLUMNS = ("t", "roll_deg", "pitch_deg", "yaw_deg", "roll_road_deg", "speed_mps", "accel_mps2",
                 "bank_deg", "grade_pct", "fault")


def write_truth_csv(ride: SimulatedRide, path: str | Path, t0: float = 1_700_000_000.0) -> None:
    """Truth per cycle (TRUTH_COLUMNS); t is exactly the log timestamp string of that cycle's
    IMU_ACCEL frame (its nominal time when the fault imu-gap lost it). Rows in time order: with
    the time-jitter fault, a cycle whose IMU_ACCEL arrived late moves down a row or two.

    roll/pitch/yaw: Euler ZXY of the body, gravity-referenced (pitch includes the grade);
    roll_road: lean relative to the road surface (telemeters); bank_deg: the road's
    cross-slope under the bike (roll convention, right side lower > 0); grade_pct: 100 dz/ds;
    fault: bit field of the faults active on that cycle (ride_faults.Fault), 0 for none.
    """
    ts = _frame_times_us(ride, t0)[:, FRAME_ORDER.index("IMU_ACCEL")]
    k = len(ride.t)
    bank = ride.bank if ride.bank.size else np.zeros(k)
    grade = ride.grade if ride.grade.size else np.zeros(k)
    fault = ride.fault if ride.fault.size else np.zeros(k, np.uint32)
    cols = np.column_stack([np.degrees(ride.roll), np.degrees(ride.pitch), np.degrees(ride.yaw),
                            np.degrees(ride.roll_road), ride.speed, ride.accel, np.degrees(bank), 100.0 * grade])
    if np.any(np.diff(ts) < 0):
        order = np.argsort(ts, kind="stable")
        ts, cols, fault = ts[order], cols[order], fault[order]
    lines = [",".join(TRUTH_COLUMNS) + "\n"]
    for us, row, bits in zip(ts.tolist(), cols.tolist(), fault.tolist(), strict=True):
        lines.append(f"{_fmt_ts(us)},{row[0]:.5f},{row[1]:.5f},{row[2]:.5f},{row[3]:.5f},"
                     f"{row[4]:.5f},{row[5]:.5f},{row[6]:.5f},{row[7]:.5f},{bits}\n")
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write("".join(lines))


# ---------------------------------------------------------------------------------------------
# CLI

# --duration: from a few output samples (the 1 kHz ride needs 3 for its gradients) to an hour
# (measured: 600 s peak RSS 715 MB, so an hour is ~4.3 GB)
MIN_DURATION_S, MAX_DURATION_S = 0.01, 3600.0


def add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `motoekf simulate`."""
    parser.add_argument("--scenario", choices=SCENARIOS, default="circuit", help="ride scenario")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="ride duration in s (default per scenario; the track loops)")
    parser.add_argument("--seed", type=int, default=1, metavar="N", help="random seed (default 1)")
    add_faults_argument(parser)
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE", dest="option",
                        help="set a simulator option (SimOptions field, SI units; repeatable), e.g. "
                             "gyro_scale_error=0.01 or imu_pos=0.3,0,0.9; applied after --imu and --rate")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help=f"ECU sampling rate, Hz (option fs_out; default {FS_OUT:g}; 1000/HZ an integer)")
    parser.add_argument("--imu", choices=sorted(IMU_PRESETS), default=None,
                        help="an IMU error preset (automotive: 1 %% scale, 0.5 deg misalignment, "
                             "0.003 deg/s/sqrt(s) bias walk, 0.01 m/s^2 / 0.01 deg/s LSB)")
    parser.add_argument("--out", default="ride.log", metavar="LOG", help="candump -L log to write")
    parser.add_argument("--truth", default=None, metavar="CSV",
                        help="truth CSV to write (default: LOG with .truth.csv)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC), metavar="PATH", help="DBC file")
    parser.add_argument("--config", default=None, metavar="YAML",
                        help="write the log in this config's bus layout (its DBC and inputs) instead")


def add_faults_argument(parser: argparse.ArgumentParser) -> None:
    """--faults LIST (simulate and demo)."""
    parser.add_argument("--faults", default="", metavar="LIST",
                        help=f"inject faults, a comma list or 'all' ({', '.join(FAULT_NAMES)}); "
                             "each is marked in the truth CSV's fault column")


def check_ride_arguments(args: argparse.Namespace) -> str | None:
    """A one-line usage error for --duration / --faults / --option / --rate / --imu, or None."""
    if args.duration is not None and not (MIN_DURATION_S <= args.duration <= MAX_DURATION_S):
        return (f"--duration must be {MIN_DURATION_S:g} to {MAX_DURATION_S:g} s (the simulator holds the ride "
                f"at 1 kHz in memory, ~1.2 MB per second), not {args.duration:g}")
    seed = getattr(args, "seed", 0)
    if not 0 <= seed < 2**32:
        return f"--seed must be 0 to {2**32 - 1} (numpy's seed range), not {seed}"
    try:
        names = parse_faults(args.faults)
    except ValueError as exc:
        return f"--faults: {exc}"
    try:
        options = ride_options(args)
        dec = check_options(SimOptions(**options))
    except ValueError as exc:
        return f"{exc}"
    scenario = getattr(args, "scenario", None)
    too_short = too_short_for_rate(args.duration, FS_SIM / dec) if args.duration is not None else None
    if too_short:
        return f"--duration: {too_short}"
    if dec != _DEC and (names or scenario in _SCENARIO_FAULTS):
        return f"faults are simulated at {FS_OUT:g} Hz only: leave out --faults (and the faults scenario) " \
               f"at {options.get('fs_out'):g} Hz"
    return None


def parse_option(text: str) -> tuple[str, object]:
    """`NAME=VALUE` for a SimOptions field: (name, value of the field's type); ValueError (one line,
    listing the valid names) otherwise. Numbers as int/float, booleans as true/false/1/0/yes/no,
    tuples as comma lists of numbers of the field's length."""
    import dataclasses

    defaults = {f.name: f.default for f in dataclasses.fields(SimOptions)}
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or name not in defaults:
        what = f"unknown option {name!r}" if sep else f"{text!r} is not NAME=VALUE"
        return _option_error(f"{what}; valid names: {', '.join(defaults)}")
    default = defaults[name]
    try:
        if isinstance(default, bool):
            words = {"true": True, "1": True, "yes": True, "on": True,
                     "false": False, "0": False, "no": False, "off": False}
            if raw.lower() not in words:
                raise ValueError
            value: object = words[raw.lower()]
        elif isinstance(default, int):
            value = int(raw)
        elif isinstance(default, float):
            value = float(raw)
            if not math.isfinite(value):
                raise ValueError
        else:  # a tuple of numbers
            items = [float(x) for x in raw.split(",")]
            if len(items) != len(default) or not all(math.isfinite(x) for x in items):
                raise ValueError
            value = tuple(items)
    except ValueError:
        kind = ("true/false" if isinstance(default, bool) else "an integer" if isinstance(default, int)
                else "a number" if isinstance(default, float) else f"{len(default)} comma-separated numbers")
        return _option_error(f"{name} takes {kind}, not {raw!r}")
    return name, value


def _option_error(message: str):
    raise ValueError(f"--option: {message}")


def ride_options(args: argparse.Namespace) -> dict[str, object]:
    """SimOptions keywords from --imu (preset), then --rate (fs_out), then each --option; ValueError."""
    options: dict[str, object] = {}
    imu = getattr(args, "imu", None)
    if imu is not None:
        if imu not in IMU_PRESETS:
            raise ValueError(f"--imu: unknown preset {imu!r}; known: {', '.join(IMU_PRESETS)}")
        options.update(IMU_PRESETS[imu])
    rate = getattr(args, "rate", None)
    if rate is not None:
        options["fs_out"] = float(rate)
        try:
            check_options(SimOptions(fs_out=float(rate)))
        except ValueError as exc:
            raise ValueError(f"--rate: {exc}") from None
    for text in getattr(args, "option", None) or ():
        name, value = parse_option(text)
        options[name] = value
    try:
        check_options(SimOptions(**options))
    except ValueError as exc:
        raise ValueError(f"--option: {exc}") from None
    return options


def check_simulator_dbc(dbc_path: str | Path) -> str | None:
    """Why write_candump cannot use this DBC (one line naming the file), or None.

    Read like a config's DBC (config.loader.load_bus_definition): a regular file of at most 16 MiB,
    so a FIFO or /dev/zero is refused at once instead of blocking or reading forever.
    """
    import os

    if not os.path.lexists(dbc_path):
        return f"{dbc_path}: file not found"
    try:
        db = load_bus_definition(Path(dbc_path))
    except UnreadableFile as exc:
        return f"{dbc_path}: {' '.join(str(exc).split())}"
    missing = [name for name in FRAME_ORDER if name not in {m.name for m in db.messages}]
    if missing:
        return (f"{dbc_path}: no message {', '.join(missing)}: the log is written in the motoekf bus layout "
                "(dbc/motoekf.dbc); for another bus use --config FILE")
    return None


def describe_faults(ride: SimulatedRide) -> list[str]:
    """One line per injected fault: name, bit, cycles and time, what it does."""
    return [f"  fault {ev.name} (bit {ev.bit}): {ev.start_s:.2f}-{ev.stop_s:.2f} s, {ev.detail}"
            for ev in ride.faults]


@contextlib.contextmanager
def _naming_output(path: Path):
    """An OSError while writing ``path`` as an OutputError naming it."""
    try:
        yield
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None


def _simulate_into(args: argparse.Namespace, config, out: Path, truth: Path) -> tuple[int, SimulatedRide]:
    """Simulate and write the log and the truth CSV, both whole or neither (config.command_files);
    OutputError if an output is an input or the other output, OSError if one cannot be written."""
    inputs = [("--config", args.config)] + [("the config's DBC", str(p)) for p in config.dbc_paths] if config \
        else [("--dbc", args.dbc)]
    check_outputs(inputs, [("--out", str(out)), ("--truth", str(truth))])
    log_file, truth_file = OutputFile(out), OutputFile(truth)
    ride = simulate(args.scenario, args.duration, args.seed, faults=args.faults, **ride_options(args))
    try:
        with _naming_output(out):
            if config is not None:
                frames = write_candump_for_config(ride, log_file.path, config)
            else:
                frames = write_candump(ride, log_file.path, args.dbc)
        with _naming_output(truth):
            write_truth_csv(ride, truth_file.path)
        log_file.commit()
        truth_file.commit()
    finally:
        log_file.abandon()
        truth_file.abandon()
    return frames, ride


def simulate_command(args: argparse.Namespace) -> int:
    """Run `motoekf simulate`: simulate, write log and truth, print a one-line summary."""
    import sys

    t_start = time.perf_counter()
    problem = check_ride_arguments(args)
    if problem is None and (not args.out or args.truth == ""):
        problem = "--out and --truth need a file name, not an empty one"
    if problem:
        print(f"motoekf: {problem}", file=sys.stderr)
        return EX_USAGE
    config = None
    if args.config:
        from ..config import load_config

        config = load_config(args.config)  # a bad config: ConfigError, exit 78 in cli.main
    else:
        problem = check_simulator_dbc(args.dbc)
        if problem:
            print(f"motoekf: --dbc {problem}", file=sys.stderr)
            return EX_CONFIG
    out = Path(args.out)
    truth = Path(args.truth) if args.truth else out.with_suffix(".truth.csv")
    try:
        frames, ride = _simulate_into(args, config, out, truth)
    except OutputError as exc:
        print(f"motoekf simulate: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"{args.scenario}: {frames} frames, {ride.t[-1]:.2f} s, max |roll| "
          f"{np.degrees(np.abs(ride.roll)).max():.1f} deg, max speed {ride.speed.max():.1f} m/s -> {out}, "
          f"{truth} ({time.perf_counter() - t_start:.1f} s)")
    for line in describe_faults(ride):
        print(line)
    return 0
