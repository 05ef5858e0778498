"""motoekf's default attitude filter: the paper's model, plus gyro bias states, lever arm and delay.

Where the paper's two-state EKF (``attitude_ekf.py``, kept exactly as published) cannot get
there, this filter goes further, with the same frames, signs and units (docs/errata.md):

- State x = [roll phi, pitch theta, bias_x, bias_y, bias_z] (rad, rad/s). The gyro biases are
  random walks; roll- and pitch-rate biases are observable through gravity, the yaw-rate bias
  through the centripetal term psi_dot V when the speed varies. The standstill estimate
  (``gyro_bias.py``) anchors all three whenever the vehicle stops (a measurement of the bias).
- Prediction: eq. (9) with the corrected first row of eq. (5), on the bias-corrected gyro,
  integrated with the mean of the previous and this sample's rates (trapezoid, no half-sample
  lag); covariance with the first-order transition I + F Ts.
- Measurement: eq. (6) with the bias-corrected rates, after moving the accelerometer reading
  to the reference point of the model (on the ground below the IMU): the lever-arm terms
  w_dot x r + w x (w x r) that the paper neglects (r = ``imu_position_m``, body axes).
  R reflects the model error of eq. (6), not the sensor noise alone. The three axes are
  processed one by one (exact for a diagonal R), each gated: a single-sample outlier (kerb
  strike, spike, a channel dropping to 0) beyond ``gate_sigma`` innovation sigmas is not used.
  An axis gated for longer than ``gate_hold_s`` is taken again and the state covariance
  opened, since then the model, not the sample, is wrong.
- Output: the IMU's own low-pass delays every input by about ``output_lead_s`` (a 2nd-order
  7 Hz Butterworth has a group delay of sqrt(2)/(2 pi 7 Hz) = 32 ms); the output is predicted
  over that delay, roll + lead * roll_rate. The reported standard deviations add the
  unobservable accelerometer bias (``accel_bias_std`` / g) to the covariance.
- Start, gaps, frozen inputs: the attitude is initialised from the current measurements (a
  Gauss-Newton solve of eq. (6) for roll and pitch), not from zero, and the biases are kept.

Units: rad, rad/s, m/s, m/s^2, s. Body x forward, y left, z up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import attitude_bias_ekf_step as step
from .attitude_bias_ekf_step import BIAS_X, BIAS_Y, BIAS_Z, PITCH, ROLL
from .attitude_ekf import STANDARD_GRAVITY, euler_rates

UNMEASURED_PITCH_RATE_TIME_S = 0.2  # s: correlation time of a bike's pitch rate (suspension pitch ~1.5 Hz, the
#                                     simulator's pitch_hz), for BiasEkfParams.unmeasured_pitch_rate

N_STATES = step.P00  # x's size: the states before their covariance in step.STATE


@dataclass(frozen=True)
class BiasEkfParams:
    """Noise levels and limits of the bias EKF (SI units; angles in rad)."""

    gyro_noise: float = math.radians(0.05)  # roll/pitch random walk, rad/sqrt(s)
    roll_bias_walk: float = math.radians(0.02)  # roll-rate bias random walk, rad/s/sqrt(s)
    bias_walk: float = math.radians(0.003)  # pitch-rate bias random walk, rad/s/sqrt(s)
    bias_open_walk: float = math.radians(0.3)  # roll/pitch-rate bias walk while the monitor opened it
    accel_noise: tuple[float, float, float] = (1.0, 2.0, 1.0)  # m/s^2, error of eq. (6) per body axis
    accel_bias_std: float = 0.1  # m/s^2, accelerometer bias the filter cannot see (std floor = this / g)
    initial_roll_std: float = math.radians(5.0)  # after an initialisation from the measurements
    initial_pitch_std: float = math.radians(5.0)
    initial_bias_std: float = math.radians(1.0)  # rad/s, before the first standstill
    standstill_bias_std: float = math.radians(0.05)  # rad/s, accuracy of a standstill bias estimate
    output_lead_s: float = 0.035  # s, the IMU filter's delay compensated in the output
    imu_position_m: tuple[float, float, float] = (0.0, 0.0, 0.7)  # IMU from the ground point below it, body
    gate_sigma: float = 5.0  # innovation sigmas beyond which one axis of one sample is not used
    gate_hold_s: float = 0.3  # s, an axis gated this long is taken again (and the covariance opened)
    max_gap_s: float = 0.1  # s, a longer interval re-initialises from the measurements
    max_abs_roll: float = math.radians(80.0)
    max_abs_pitch: float = math.radians(45.0)
    # the sensor's systematic errors (imu_spec in the config; 0: none) and how the model's errors are counted
    yaw_bias_walk: float = math.radians(0.003)  # yaw-rate bias random walk, rad/s/sqrt(s)
    gyro_scale_error: float = 0.0  # gyro scale-factor error (1 sigma, fraction)
    gyro_cross_axis: float = 0.0  # gyro cross-axis misalignment (1 sigma, rad)
    accel_scale_error: float = 0.0  # accelerometer scale-factor error (1 sigma, fraction)
    accel_cross_axis: float = 0.0  # accelerometer cross-axis misalignment (1 sigma, rad)
    rate_error_time_s: float = 0.0  # s, how long a rate error acts before the accelerometers see it (0: off)
    wdot_tau_s: float = 0.0  # s, low-pass of the rates' derivative for the lever arm (0: the raw difference)
    model_error_time_s: float = 0.01  # s, correlation time of eq. (6)'s misfit: R per sample grows below it
    imu_position_std_m: float = 0.0  # m, how well imu_position_m is known (per axis): its lever-arm error in R
    # a 5-axis IMU (no pitch-rate gyro): the std (rad/s) of the pitch rate the filter then assumes to be 0,
    # correlated over UNMEASURED_PITCH_RATE_TIME_S, as pitch process noise (0: the pitch rate is measured)
    unmeasured_pitch_rate: float = 0.0

    def __post_init__(self) -> None:
        limits = {
            "gyro_noise": (1e-6, 1.0), "roll_bias_walk": (1e-8, 1.0), "bias_walk": (1e-8, 1.0),
            "bias_open_walk": (1e-8, 1.0), "accel_bias_std": (0.0, 5.0), "initial_roll_std": (1e-4, 1.0),
            "initial_pitch_std": (1e-4, 1.0), "initial_bias_std": (1e-5, 0.5), "standstill_bias_std": (1e-5, 0.5),
            "output_lead_s": (0.0, 0.2), "gate_sigma": (2.0, 100.0), "gate_hold_s": (0.0, 10.0),
            "max_gap_s": (1e-4, 3600.0), "yaw_bias_walk": (1e-8, 1.0), "gyro_scale_error": (0.0, 0.2),
            "gyro_cross_axis": (0.0, 0.2), "accel_scale_error": (0.0, 0.2), "accel_cross_axis": (0.0, 0.2),
            "rate_error_time_s": (0.0, 60.0), "wdot_tau_s": (0.0, 1.0), "model_error_time_s": (0.0, 10.0),
            "imu_position_std_m": (0.0, 3.0), "unmeasured_pitch_rate": (0.0, 2.0),
        }
        for key, (lo, hi) in limits.items():
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{key} must be a number in [{lo:g}, {hi:g}], got {value!r}")
        for key, (lo, hi) in {"accel_noise": (0.01, 50.0), "imu_position_m": (-3.0, 3.0)}.items():
            value = getattr(self, key)
            if not (len(value) == 3 and all(isinstance(v, int | float) and lo <= v <= hi for v in value)):
                raise ValueError(f"{key} must be three numbers in [{lo:g}, {hi:g}], got {value!r}")
        if not 0.0 < self.max_abs_roll < math.pi / 2 or not 0.0 < self.max_abs_pitch < math.pi / 2:
            raise ValueError("max_abs_roll and max_abs_pitch must lie in (0, pi/2)")


def measurement_model(
    phi: float, theta: float, w: Sequence[float], v: float, vdot: float, grav: float
) -> tuple[tuple[float, float, float], np.ndarray]:
    """Eq. (6) with bias-corrected rates w (rad/s): predicted specific force (m/s^2) and dh/dx (3x5).

    ``attitude_bias_ekf_step.measurement`` as a tuple and a numpy matrix (for readers and tests).
    """
    m = step.measurement(phi, theta, w[0], w[2], v, vdot, grav)
    h = np.array([[m[3], m[4], m[5], 0.0, m[6]], [m[7], m[8], m[9], 0.0, m[10]], [m[11], m[12], m[13], 0.0, m[14]]])
    return (m[0], m[1], m[2]), h


def lever_arm_accel(w: Sequence[float], wdot: Sequence[float], r: Sequence[float]) -> tuple[float, float, float]:
    """Specific force of a point at r (m, body) relative to the reference point: w_dot x r + w x (w x r)."""
    return step.lever_arm_accel(w[0], w[1], w[2], wdot[0], wdot[1], wdot[2], r[0], r[1], r[2])


def solve_attitude(
    accel: Sequence[float], w: Sequence[float], v: float, vdot: float, grav: float,
    max_abs_roll: float = math.radians(80.0), max_abs_pitch: float = math.radians(45.0), iterations: int = 8,
) -> tuple[float, float]:
    """Roll and pitch (rad) that best explain one sample's specific force with eq. (6) (Gauss-Newton).

    Starts from the steady-turn roll atan(-wz V / g) and the longitudinal pitch
    asin((dV/dt - ax) / g); w are bias-corrected body rates (rad/s).
    """
    return step.solve_attitude(accel[0], accel[1], accel[2], w[0], w[2], v, vdot, grav, max_abs_roll, max_abs_pitch,
                               iterations)


def parameter_vector(params: BiasEkfParams, gravity: float = STANDARD_GRAVITY) -> list[float]:
    """The constants ``prm`` of ``attitude_bias_ekf_step.filter_step`` (the K_* indices) for these parameters."""
    p = params
    prm = [0.0] * step.PRM_SIZE
    prm[step.K_GRAV] = float(gravity)
    prm[step.K_R0], prm[step.K_R1], prm[step.K_R2] = (float(v * v) for v in p.accel_noise)
    prm[step.K_RX], prm[step.K_RY], prm[step.K_RZ] = (float(v) for v in p.imu_position_m)
    prm[step.K_GATE2], prm[step.K_GATE_HOLD] = p.gate_sigma**2, p.gate_hold_s
    prm[step.K_ROLL_VAR0], prm[step.K_PITCH_VAR0] = p.initial_roll_std**2, p.initial_pitch_std**2
    prm[step.K_MAX_ROLL], prm[step.K_MAX_PITCH], prm[step.K_MAX_GAP] = p.max_abs_roll, p.max_abs_pitch, p.max_gap_s
    prm[step.K_Q_ANG], prm[step.K_Q_BX], prm[step.K_Q_B] = p.gyro_noise**2, p.roll_bias_walk**2, p.bias_walk**2
    prm[step.K_Q_OPEN], prm[step.K_LEAD] = p.bias_open_walk**2, p.output_lead_s
    prm[step.K_ANCHOR_VAR], prm[step.K_FLOOR2] = p.standstill_bias_std**2, (p.accel_bias_std / gravity) ** 2
    prm[step.K_BZ_WALK], prm[step.K_RATE_ERROR_TIME] = p.yaw_bias_walk**2, p.rate_error_time_s
    prm[step.K_R_ACCEL_SCALE], prm[step.K_R_ACCEL_CROSS] = p.accel_scale_error**2, p.accel_cross_axis**2
    prm[step.K_WDOT_TAU], prm[step.K_MODEL_TIME] = p.wdot_tau_s, p.model_error_time_s
    prm[step.K_R_LEVER] = p.imu_position_std_m**2
    prm[step.K_GYRO_SCALE2], prm[step.K_GYRO_CROSS2] = p.gyro_scale_error**2, p.gyro_cross_axis**2
    # a rate of std sigma correlated over T moves the pitch by a random walk of intensity 2 sigma^2 T (rad^2/s)
    prm[step.K_Q_PITCH_UNMEASURED] = 2.0 * p.unmeasured_pitch_rate**2 * UNMEASURED_PITCH_RATE_TIME_S
    return [float(v) for v in prm]


def initial_state(params: BiasEkfParams) -> list[float]:
    """The flat state ``s`` before the first sample: zero attitude and biases, the initial covariance."""
    s = [0.0] * step.STATE_SIZE
    s[step.P00], s[step.P11] = params.initial_roll_std**2, params.initial_pitch_std**2
    s[step.P22] = s[step.P33] = s[step.P44] = params.initial_bias_std**2
    return s


class AttitudeBiasEKF:
    """Roll, pitch and three gyro biases; filterpy-like attributes ``x`` (5,) and ``P`` (5x5).

    ``step(t, gyro, accel, speed, accel_long)`` is what the pipeline calls once per sample,
    with the raw (not bias-corrected) gyro in body axes. ``anchor_bias(b)`` feeds a standstill
    bias estimate, ``open_bias(roll, pitch, until)`` lets the roll/pitch-rate bias move fast
    until host time ``until`` (the innovation monitor's answer to a bias step).

    The step itself is ``attitude_bias_ekf_step.filter_step`` on the flat lists ``s`` (state and
    covariance), ``aux`` (time state, counters, last outputs) and ``prm`` (constants), which the
    offline kernels compile; ``x`` and ``P`` are numpy copies for readers.
    """

    def __init__(self, params: BiasEkfParams | None = None, gravity: float = STANDARD_GRAVITY) -> None:
        self.params = params or BiasEkfParams()
        self.gravity = float(gravity)
        self.prm = parameter_vector(self.params, self.gravity)
        self.s = initial_state(self.params)
        self.aux = [0.0] * step.AUX_SIZE
        self.reset()

    # --- outputs ------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """State [roll, pitch, bias_x, bias_y, bias_z] (rad, rad/s), a copy."""
        return np.array(self.s[:N_STATES])

    @property
    def P(self) -> np.ndarray:  # filterpy's name
        """State covariance (5x5), a copy."""
        p = np.zeros((N_STATES, N_STATES))
        p[np.triu_indices(N_STATES)] = self.s[N_STATES:]
        return p + np.triu(p, 1).T

    roll = step.AUX.slot("out_roll", writable=False)  # roll at the current time (the IMU delay compensated), rad

    pitch = step.AUX.slot("out_pitch", writable=False)  # pitch at the current time (the IMU delay compensated), rad

    @property
    def roll_std(self) -> float:
        """Standard deviation of roll, rad: the covariance plus the unobservable accelerometer bias."""
        return math.sqrt(self.s[step.P00] + self.prm[step.K_FLOOR2])

    @property
    def pitch_std(self) -> float:
        """Standard deviation of pitch, rad."""
        return math.sqrt(self.s[step.P11] + self.prm[step.K_FLOOR2])

    @property
    def bias(self) -> tuple[float, float, float]:
        """Estimated gyro bias (rad/s), body axes."""
        s = self.s
        return s[BIAS_X], s[BIAS_Y], s[BIAS_Z]

    @property
    def innovation(self) -> tuple[float, float, float]:
        """Last innovation (measured - predicted specific force, m/s^2), before any gating."""
        a = self.aux
        return a[step.A_E0], a[step.A_E1], a[step.A_E2]

    nis = step.AUX.slot("nis", writable=False)  # normalised innovation squared of the axes used in the last update

    @property
    def gated_now(self) -> tuple[bool, bool, bool]:
        """Axes (x, y, z) gated in the last update."""
        g = int(self.aux[step.A_GATED_NOW])
        return bool(g & 1), bool(g & 2), bool(g & 4)

    @property
    def gated(self) -> list[int]:
        """Samples whose axis was gated, per body axis."""
        a = self.aux
        return [int(a[step.A_GATED_X]), int(a[step.A_GATED_Y]), int(a[step.A_GATED_Z])]

    resets = step.AUX.slot("resets", writable=False)  # re-initialisations (gaps and requests)

    rejected = step.AUX.slot("rejected", writable=False)  # refused samples (non-finite input, time not advancing)

    @property
    def start_time(self) -> float | None:
        """Time of the last initialisation from the measurements (s), None before one."""
        t = self.aux[step.A_START]
        return None if math.isnan(t) else t

    # --- state handling ----------------------------------------------------------------
    def reset(self) -> None:
        """Forget the attitude and the time (keep the biases and their covariance)."""
        step.reset_aux(self.s, self.aux)

    def reinitialise(self) -> None:
        """Re-initialise at the next sample (from its measurements); counted in ``resets``."""
        self.aux[step.A_RESETS] += 1.0
        self.reset()

    def anchor_bias(self, bias: Sequence[float]) -> None:
        """A standstill bias estimate (rad/s): a measurement of the three bias states."""
        step.anchor_step(self.s, float(bias[0]), float(bias[1]), float(bias[2]), self.prm[step.K_ANCHOR_VAR])

    def open_bias(self, roll: bool, pitch: bool, until: float) -> None:
        """Let the roll- and/or pitch-rate bias follow a step until host time ``until`` (s)."""
        a = self.aux
        if roll:
            a[step.A_OPEN_ROLL] = max(a[step.A_OPEN_ROLL], until)
        if pitch:
            a[step.A_OPEN_PITCH] = max(a[step.A_OPEN_PITCH], until)

    # --- the step ----------------------------------------------------------------------
    def step(
        self,
        t: float,
        gyro: Sequence[float],
        accel: Sequence[float],
        speed: float,
        accel_long: float,
        measure: bool = True,
        accel_long_var: float = 0.0,
    ) -> bool:
        """One sample at time t (s): raw gyro (rad/s), accel (m/s^2), V (m/s), dV/dt (m/s^2), body axes.

        ``accel_long_var``: the variance of dV/dt ((m/s^2)^2), which enters a_x as cos(theta) dV/dt and
        a_z as sin(theta) dV/dt (eq. 6): added to those axes' R.

        Returns False (counted in ``rejected``) for a non-finite input or a time that does not
        advance. The first sample after a (re)start or a gap longer than ``max_gap_s``
        with a speed initialises roll and pitch from its measurements (until then there is no
        estimate: ``start_time`` is None). ``measure=False`` (no valid speed): predict only.
        (``attitude_bias_ekf_step.filter_step``.)
        """
        return step.filter_step(self.s, self.aux, self.prm, t, float(gyro[0]), float(gyro[1]), float(gyro[2]),
                                accel[0], accel[1], accel[2], speed, accel_long, measure, accel_long_var)

    def euler_rates(self, gyro: Sequence[float]) -> tuple[float, float, float]:
        """Euler rates (rad/s) of the current estimate with the bias-corrected raw gyro."""
        s = self.s
        return euler_rates(s[ROLL], s[PITCH], gyro[0] - s[BIAS_X], gyro[1] - s[BIAS_Y], gyro[2] - s[BIAS_Z])
