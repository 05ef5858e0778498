"""motoekf's default attitude filter: the paper's model, plus gyro bias states, lever arm and delay.

Where the paper's two-state EKF (``attitude_ekf.py``, kept exactly as published) cannot get
there, this filter goes further, with the same frames, signs and units (ERRATA.md):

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
from .attitude_ekf import REFUSED, STANDARD_GRAVITY, euler_rates, sample_interval

N_STATES = 5
ROLL, PITCH, BIAS_X, BIAS_Y, BIAS_Z = range(N_STATES)


@dataclass(frozen=True)
class BiasEkfParams:
    """Noise levels and limits of the bias EKF (SI units; angles in rad)."""

    gyro_noise: float = math.radians(0.05)  # roll/pitch random walk, rad/sqrt(s)
    roll_bias_walk: float = math.radians(0.02)  # roll-rate bias random walk, rad/s/sqrt(s)
    bias_walk: float = math.radians(0.003)  # pitch- and yaw-rate bias random walk, rad/s/sqrt(s)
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

    def __post_init__(self) -> None:
        limits = {
            "gyro_noise": (1e-6, 1.0), "roll_bias_walk": (1e-8, 1.0), "bias_walk": (1e-8, 1.0),
            "bias_open_walk": (1e-8, 1.0), "accel_bias_std": (0.0, 5.0), "initial_roll_std": (1e-4, 1.0),
            "initial_pitch_std": (1e-4, 1.0), "initial_bias_std": (1e-5, 0.5), "standstill_bias_std": (1e-5, 0.5),
            "output_lead_s": (0.0, 0.2), "gate_sigma": (2.0, 100.0), "gate_hold_s": (0.0, 10.0),
            "max_gap_s": (1e-4, 3600.0),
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


class AttitudeBiasEKF:
    """Roll, pitch and three gyro biases; filterpy-like attributes ``x`` (5,) and ``P`` (5x5).

    ``step(t, gyro, accel, speed, accel_long)`` is what the pipeline calls once per sample,
    with the raw (not bias-corrected) gyro in body axes. ``anchor_bias(b)`` feeds a standstill
    bias estimate, ``open_bias(roll, pitch, until)`` lets the roll/pitch-rate bias move fast
    until host time ``until`` (the innovation monitor's answer to a bias step).

    The step itself is ``attitude_bias_ekf_step`` (plain functions on the flat state ``s``, which
    the offline kernels compile); ``x`` and ``P`` are numpy copies of it for readers.
    """

    def __init__(self, params: BiasEkfParams | None = None, gravity: float = STANDARD_GRAVITY) -> None:
        self.params = params or BiasEkfParams()
        self.gravity = float(gravity)
        p = self.params
        self._r = tuple(float(v * v) for v in p.accel_noise)
        self._lever = tuple(float(v) for v in p.imu_position_m)
        self._floor2 = (p.accel_bias_std / self.gravity) ** 2
        self._gate2 = p.gate_sigma**2
        self._q_ang = p.gyro_noise**2
        self._q_open = p.bias_open_walk**2
        self._q_bx, self._q_b = p.roll_bias_walk**2, p.bias_walk**2
        self.resets = 0
        self.rejected = 0
        self.gated = [0, 0, 0]  # samples whose axis was gated, per body axis
        self.s = [0.0] * step.STATE_SIZE
        b0 = p.initial_bias_std**2
        self.s[step.P00], self.s[step.P11] = p.initial_roll_std**2, p.initial_pitch_std**2
        self.s[step.P22] = self.s[step.P33] = self.s[step.P44] = b0
        self.reset()

    # --- outputs ------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """State [roll, pitch, bias_x, bias_y, bias_z] (rad, rad/s), a copy."""
        return np.array(self.s[:N_STATES])

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (filterpy's name)
        """State covariance (5x5), a copy."""
        p = np.zeros((N_STATES, N_STATES))
        p[np.triu_indices(N_STATES)] = self.s[N_STATES:]
        return p + np.triu(p, 1).T

    @property
    def roll(self) -> float:
        """Roll at the current time (the IMU delay compensated), rad."""
        return self._out[0]

    @property
    def pitch(self) -> float:
        """Pitch at the current time (the IMU delay compensated), rad."""
        return self._out[1]

    @property
    def roll_std(self) -> float:
        """Standard deviation of roll, rad: the covariance plus the unobservable accelerometer bias."""
        return math.sqrt(self.s[step.P00] + self._floor2)

    @property
    def pitch_std(self) -> float:
        """Standard deviation of pitch, rad."""
        return math.sqrt(self.s[step.P11] + self._floor2)

    @property
    def bias(self) -> tuple[float, float, float]:
        """Estimated gyro bias (rad/s), body axes."""
        s = self.s
        return s[BIAS_X], s[BIAS_Y], s[BIAS_Z]

    @property
    def innovation(self) -> tuple[float, float, float]:
        """Last innovation (measured - predicted specific force, m/s^2), before any gating."""
        return self._innovation

    # --- state handling ----------------------------------------------------------------
    def reset(self) -> None:
        """Forget the attitude and the time (keep the biases and their covariance)."""
        self._prev_t: float | None = None
        self._prev_w: tuple[float, float, float] | None = None
        self._innovation = (0.0, 0.0, 0.0)
        self._out = (self.s[ROLL], self.s[PITCH])
        self._gated_since = [math.inf, math.inf, math.inf]
        self.gated_now = (False, False, False)
        self.nis = 0.0
        self.start_time: float | None = None  # time of the last initialisation from the measurements
        self._open_roll_until = self._open_pitch_until = -math.inf

    def reinitialise(self) -> None:
        """Re-initialise at the next sample (from its measurements); counted in ``resets``."""
        self.resets += 1
        self.reset()

    def anchor_bias(self, bias: Sequence[float]) -> None:
        """A standstill bias estimate (rad/s): a measurement of the three bias states."""
        step.anchor_step(self.s, float(bias[0]), float(bias[1]), float(bias[2]), self.params.standstill_bias_std**2)

    def open_bias(self, roll: bool, pitch: bool, until: float) -> None:
        """Let the roll- and/or pitch-rate bias follow a step until host time ``until`` (s)."""
        if roll:
            self._open_roll_until = max(self._open_roll_until, until)
        if pitch:
            self._open_pitch_until = max(self._open_pitch_until, until)

    def _initialise(self, t: float, w: Sequence[float], accel: Sequence[float], v: float, vdot: float,
                    measure: bool) -> None:
        """Roll and pitch from this sample's measurements (Gauss-Newton on eq. 6), biases kept."""
        p = self.params
        phi, theta = solve_attitude(accel, w, v if measure else 0.0, vdot if measure else 0.0, self.gravity,
                                    p.max_abs_roll, p.max_abs_pitch)
        step.initialise_step(self.s, phi, theta, p.initial_roll_std**2, p.initial_pitch_std**2)
        self.start_time = t

    # --- the step ----------------------------------------------------------------------
    def predict(self, w_prev: Sequence[float], w: Sequence[float], ts: float, t: float) -> None:
        """A priori step over ts seconds with the mean of the previous and this sample's raw rates."""
        p = self.params
        q_bx = (self._q_open if t < self._open_roll_until else self._q_bx) * ts
        q_by = (self._q_open if t < self._open_pitch_until else self._q_b) * ts
        step.predict_step(self.s, 0.5 * (w_prev[0] + w[0]), 0.5 * (w_prev[1] + w[1]), 0.5 * (w_prev[2] + w[2]), ts,
                          self._q_ang * ts, q_bx, q_by, self._q_b * ts, p.max_abs_roll, p.max_abs_pitch)

    def update(self, t: float, w: Sequence[float], wdot: Sequence[float], accel: Sequence[float],
               v: float, vdot: float, vdot_var: float = 0.0) -> None:
        """A posteriori step: this sample's specific force (m/s^2), raw rates, V (m/s), dV/dt (m/s^2).

        ``vdot_var`` ((m/s^2)^2): the uncertainty of dV/dt, which enters a_x as cos(theta) dV/dt and a_z
        as sin(theta) dV/dt (eq. 6): added to those axes' R.
        """
        p = self.params
        r, lever = self._r, self._lever
        e0, e1, e2, nis, gated = step.update_step(
            self.s, self._gated_since, t, w[0], w[1], w[2], wdot[0], wdot[1], wdot[2], accel[0], accel[1], accel[2],
            v, vdot, vdot_var, self.gravity, r[0], r[1], r[2], lever[0], lever[1], lever[2], self._gate2,
            p.gate_hold_s, p.initial_roll_std**2, p.initial_pitch_std**2, p.max_abs_roll, p.max_abs_pitch)
        self._innovation = (e0, e1, e2)
        self.gated_now = (bool(gated & 1), bool(gated & 2), bool(gated & 4))
        if gated:
            for i in range(3):
                if gated >> i & 1:
                    self.gated[i] += 1
        self.nis = nis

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

        ``accel_long_var``: the variance of dV/dt ((m/s^2)^2; see ``update``).

        Returns False (counted in ``rejected``) for a non-finite input or a time that does not
        advance. The first sample after a (re)start or a gap longer than ``max_gap_s``
        with a speed initialises roll and pitch from its measurements (until then there is no
        estimate: ``start_time`` is None). ``measure=False`` (no valid speed): predict only.
        """
        w = (float(gyro[0]), float(gyro[1]), float(gyro[2]))
        total = w[0] + w[1] + w[2] + accel[0] + accel[1] + accel[2] + t + ((speed + accel_long) if measure else 0.0)
        ts = sample_interval(self._prev_t, t, total, self.params.max_gap_s)
        if ts == REFUSED:
            self.rejected += 1
            return False
        s = self.s
        if ts == 0.0 and self._prev_t is not None:  # a gap: start afresh from the measurements
            self.reinitialise()
        if ts == 0.0:
            if not measure:  # without V the centripetal term is unknown: wait for a sample with a speed
                return True
            wc = (w[0] - s[BIAS_X], w[1] - s[BIAS_Y], w[2] - s[BIAS_Z])
            self._initialise(t, wc, accel, speed, accel_long, measure)
        else:
            pw = self._prev_w
            self.predict(pw, w, ts, t)  # type: ignore[arg-type]
            if measure:
                wdot = ((w[0] - pw[0]) / ts, (w[1] - pw[1]) / ts, (w[2] - pw[2]) / ts)  # type: ignore[index]
                self.update(t, w, wdot, accel, speed, accel_long, accel_long_var)
        self._prev_t = t
        self._prev_w = w
        # the output: roll and pitch predicted over the IMU's delay with this sample's rates
        self._out = step.output_step(s, w[0], w[1], w[2], self.params.output_lead_s)
        return True

    def euler_rates(self, gyro: Sequence[float]) -> tuple[float, float, float]:
        """Euler rates (rad/s) of the current estimate with the bias-corrected raw gyro."""
        s = self.s
        return euler_rates(s[ROLL], s[PITCH], gyro[0] - s[BIAS_X], gyro[1] - s[BIAS_Y], gyro[2] - s[BIAS_Z])
