"""The default filter as it was written with numpy 5x5 matrices (motoekf before the plain-float step).

Kept only as the reference for tests/estimation/test_bias_ekf_step.py: the plain-float step
(attitude_bias_ekf_step.py), which the live filter and the compiled kernels run, must agree with
it to rounding. Do not use it anywhere else.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from motoekf.estimation import attitude_bias_ekf_step as step
from motoekf.estimation.attitude_bias_ekf import BiasEkfParams
from motoekf.estimation.attitude_ekf import REFUSED, STANDARD_GRAVITY, euler_rates, sample_interval

N_STATES = 5
ROLL, PITCH, BIAS_X, BIAS_Y, BIAS_Z = range(N_STATES)


def measurement_model(
    phi: float, theta: float, w: Sequence[float], v: float, vdot: float, grav: float
) -> tuple[tuple[float, float, float], np.ndarray]:
    """Eq. (6) with bias-corrected rates w (rad/s): predicted specific force (m/s^2) and dh/dx (3x5).

    The bias columns follow from w = w_measured - bias: d(psi_dot V cos phi)/d(bias_x) = sin(theta) V,
    d/d(bias_z) = -cos(theta) V.
    """
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    sec2 = 1.0 / (cp * cp)
    wx, wz = w[0], w[2]
    hv = (-st * wx + ct * wz) * v  # cos(phi) psi_dot V
    hv_t = (-ct * wx - st * wz) * v
    cpg = cp * grav
    y = (-cpg * st + ct * vdot + tp * st * hv, sp * grav + hv, cpg * ct + st * vdot - tp * ct * hv)
    dhv_bx, dhv_bz = st * v, -ct * v
    h = np.array([
        [sp * st * grav + sec2 * st * hv, -cpg * ct - st * vdot + tp * (ct * hv + st * hv_t),
         tp * st * dhv_bx, 0.0, tp * st * dhv_bz],
        [cpg, hv_t, dhv_bx, 0.0, dhv_bz],
        [-sp * ct * grav - sec2 * ct * hv, -cpg * st + ct * vdot - tp * (-st * hv + ct * hv_t),
         -tp * ct * dhv_bx, 0.0, -tp * ct * dhv_bz],
    ])
    return y, h


def lever_arm_accel(w: Sequence[float], wdot: Sequence[float], r: Sequence[float]) -> tuple[float, float, float]:
    """Specific force of a point at r (m, body) relative to the reference point: w_dot x r + w x (w x r)."""
    wx, wy, wz = w
    ax, ay, az = wdot
    rx, ry, rz = r
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx  # w x r
    return (
        ay * rz - az * ry + wy * cz - wz * cy,
        az * rx - ax * rz + wz * cx - wx * cz,
        ax * ry - ay * rx + wx * cy - wy * cx,
    )


class ReferenceBiasEKF:
    """Roll, pitch and three gyro biases; filterpy-like plain attributes ``x`` (5,) and ``P`` (5x5).

    ``step(t, gyro, accel, speed, accel_long)`` is what the pipeline calls once per sample,
    with the raw (not bias-corrected) gyro in body axes. ``anchor_bias(b)`` feeds a standstill
    bias estimate, ``open_bias(roll, pitch, until)`` lets the roll/pitch-rate bias move fast
    until host time ``until`` (the innovation monitor's answer to a bias step).
    """

    def __init__(self, params: BiasEkfParams | None = None, gravity: float = STANDARD_GRAVITY) -> None:
        self.params = params or BiasEkfParams()
        self.gravity = float(gravity)
        p = self.params
        self._r = tuple(s * s for s in p.accel_noise)
        self._floor2 = (p.accel_bias_std / self.gravity) ** 2
        self.resets = 0
        self.rejected = 0
        # what the measurement update moved roll and pitch by, where the plain step keeps it (aux)
        self.aux = [0.0] * step.AUX_SIZE
        self.gated = [0, 0, 0]  # samples whose axis was gated, per body axis
        self.x = np.zeros(N_STATES)
        self.P = np.diag([p.initial_roll_std**2, p.initial_pitch_std**2] + [p.initial_bias_std**2] * 3)
        self.reset()

    # --- outputs ------------------------------------------------------------------------
    @property
    def s(self) -> list[float]:
        """The state as the pipeline reads it (x; the covariance part is not mirrored)."""
        return [float(v) for v in self.x]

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
        return math.sqrt(self.P[0, 0] + self._floor2)

    @property
    def pitch_std(self) -> float:
        """Standard deviation of pitch, rad."""
        return math.sqrt(self.P[1, 1] + self._floor2)

    @property
    def bias(self) -> tuple[float, float, float]:
        """Estimated gyro bias (rad/s), body axes."""
        return float(self.x[2]), float(self.x[3]), float(self.x[4])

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
        self._out = (float(self.x[0]), float(self.x[1]))
        self._gated_since = [math.inf, math.inf, math.inf]
        self.gated_now = (False, False, False)
        self.nis = 0.0
        self.start_time: float | None = None  # time of the last initialisation from the measurements
        self._wdot = np.zeros(3)  # the rates' derivative, low-passed (rad/s^2)
        self._open_roll_until = self._open_pitch_until = -math.inf

    def reinitialise(self) -> None:
        """Re-initialise at the next sample (from its measurements); counted in ``resets``."""
        self.resets += 1
        self.reset()

    def anchor_bias(self, bias: Sequence[float]) -> None:
        """A standstill bias estimate (rad/s): a measurement of the three bias states."""
        s2 = self.params.standstill_bias_std**2
        for j in range(3):
            i = BIAS_X + j
            ph = self.P[:, i].copy()
            k = ph / (ph[i] + s2)
            self.x += k * (bias[j] - self.x[i])
            self.P -= np.outer(k, ph)
        self.P = 0.5 * (self.P + self.P.T)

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
        self.x[0], self.x[1] = phi, theta
        self.P[0, :] = self.P[:, 0] = 0.0
        self.P[1, :] = self.P[:, 1] = 0.0
        self.P[0, 0] = p.initial_roll_std**2
        self.P[1, 1] = p.initial_pitch_std**2
        self.start_time = t

    # --- the step ----------------------------------------------------------------------
    def predict(self, w_prev: Sequence[float], w: Sequence[float], ts: float, t: float) -> None:
        """A priori step over ts seconds with the mean of the previous and this sample's raw rates."""
        p = self.params
        x, bx, by, bz = self.x, self.x[2], self.x[3], self.x[4]
        wx = 0.5 * (w_prev[0] + w[0]) - bx
        wy = 0.5 * (w_prev[1] + w[1]) - by
        wz = 0.5 * (w_prev[2] + w[2]) - bz
        phi, theta = x[0], x[1]
        sp, cp = math.sin(phi), math.cos(phi)
        st, ct = math.sin(theta), math.cos(theta)
        tp = sp / cp
        f = np.eye(N_STATES)
        f[0, 1] += (-st * wx + ct * wz) * ts
        f[0, 2] -= ct * ts
        f[0, 4] -= st * ts
        f[1, 0] += (st * wx - ct * wz) / (cp * cp) * ts
        f[1, 1] += tp * (ct * wx + st * wz) * ts
        f[1, 2] -= tp * st * ts
        f[1, 3] -= ts
        f[1, 4] += tp * ct * ts
        lim = p.max_abs_roll
        x[0] = min(lim, max(-lim, phi + (ct * wx + st * wz) * ts))
        lim = p.max_abs_pitch
        x[1] = min(lim, max(-lim, theta + (tp * st * wx + wy - tp * ct * wz) * ts))
        # the gyro's scale-factor and cross-axis errors: E w with E's diagonal ~ scale, off-diagonal ~ cross,
        # as white noise over rate_error_time_s, through eq. (5)'s rows T (d(roll, pitch)/dt = T w)
        w2 = np.array([wx, wy, wz]) ** 2
        cross = np.full((3, 3), p.gyro_cross_axis**2)
        np.fill_diagonal(cross, p.gyro_scale_error**2)
        rate_var = np.diag(cross @ w2) * p.rate_error_time_s
        t_rows = np.array([[ct, 0.0, st], [tp * st, 1.0, -tp * ct]])
        q_att = t_rows @ rate_var @ t_rows.T
        q_ang = p.gyro_noise**2
        q_bx = (p.bias_open_walk if t < self._open_roll_until else p.roll_bias_walk) ** 2 * ts
        q_by = (p.bias_open_walk if t < self._open_pitch_until else p.bias_walk) ** 2 * ts
        self.P = f @ self.P @ f.T
        self.P[0, 0] += (q_ang + q_att[0, 0]) * ts
        self.P[1, 1] += (q_ang + q_att[1, 1]) * ts
        self.P[2, 2] += q_bx
        self.P[3, 3] += q_by
        self.P[4, 4] += p.yaw_bias_walk**2 * ts

    def update(self, t: float, w: Sequence[float], wdot: Sequence[float], accel: Sequence[float],
               v: float, vdot: float, vdot_var: float = 0.0, ts: float = 0.01) -> None:
        """A posteriori step: this sample's specific force (m/s^2), raw rates, V (m/s), dV/dt (m/s^2).

        ``vdot_var`` ((m/s^2)^2): the uncertainty of dV/dt, which enters a_x as cos(theta) dV/dt and a_z
        as sin(theta) dV/dt (eq. 6): added to those axes' R.
        """
        p = self.params
        x = self.x
        phi_prior, theta_prior = float(x[0]), float(x[1])
        ct, st = math.cos(x[1]), math.sin(x[1])
        per_sample = max(1.0, p.model_error_time_s / ts)
        a2 = np.array(accel, float) ** 2
        cross = np.full((3, 3), p.accel_cross_axis**2)
        np.fill_diagonal(cross, p.accel_scale_error**2)
        ra = cross @ a2
        # the lever arm's error for an IMU position known to imu_position_std_m on each axis: d -> M d with
        # M = [w_dot]x + [w]x [w]x, so its variance per axis is std^2 times the squared row sums of M
        wc_ = np.array([w[0] - x[2], w[1] - x[3], w[2] - x[4]])
        m = _skew(np.array(wdot)) + _skew(wc_) @ _skew(wc_)
        ra = ra + p.imu_position_std_m**2 * (m * m).sum(axis=1)
        r_axes = (self._r[0] * per_sample + ra[0] + ct * ct * vdot_var, self._r[1] * per_sample + ra[1],
                  self._r[2] * per_sample + ra[2] + st * st * vdot_var)
        wc = (w[0] - x[2], w[1] - x[3], w[2] - x[4])
        lever = lever_arm_accel(wc, wdot, p.imu_position_m)
        y, h = measurement_model(x[0], x[1], wc, v, vdot, self.gravity)
        e = [accel[i] - lever[i] - y[i] for i in range(3)]
        self._innovation = (e[0], e[1], e[2])
        # gate each axis against its own innovation variance; an axis gated for longer than gate_hold_s
        # is taken again, with the attitude covariance opened: then the model, not the sample, is off
        gated = [False, False, False]
        ph = self.P @ h.T  # 5x3
        s_diag = (h * ph.T).sum(axis=1) + r_axes
        limit2 = p.gate_sigma**2
        opened = False
        for i in range(3):
            if e[i] * e[i] > limit2 * s_diag[i]:
                if self._gated_since[i] == math.inf:
                    self._gated_since[i] = t
                if t - self._gated_since[i] < p.gate_hold_s:
                    gated[i] = True
                    self.gated[i] += 1
                    continue
                opened = True
            self._gated_since[i] = math.inf
        if opened:
            self.P[0, 0] += p.initial_roll_std**2
            self.P[1, 1] += p.initial_pitch_std**2
            ph = self.P @ h.T
        used = [i for i in range(3) if not gated[i]]
        nis = 0.0
        if used:
            # the axes together (the same as one after the other for a diagonal R): K = P H^T S^-1
            if len(used) < 3:
                h, ph, e, r_axes = h[used], ph[:, used], [e[i] for i in used], [r_axes[i] for i in used]
            s_mat = h @ ph + np.diag(r_axes)
            s_inv = _inverse_spd(s_mat)
            ev = np.array(e)
            k = ph @ s_inv
            x += k @ ev
            self.P -= k @ ph.T
            nis = float(ev @ s_inv @ ev)
        self.P = 0.5 * (self.P + self.P.T)
        x[0] = min(p.max_abs_roll, max(-p.max_abs_roll, x[0]))
        x[1] = min(p.max_abs_pitch, max(-p.max_abs_pitch, x[1]))
        self.gated_now = (gated[0], gated[1], gated[2])
        self.nis = nis
        self.aux[step.A_CORR_ROLL], self.aux[step.A_CORR_PITCH] = x[0] - phi_prior, x[1] - theta_prior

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
        self.aux[step.A_CORR_ROLL] = self.aux[step.A_CORR_PITCH] = 0.0
        if ts == 0.0 and self._prev_t is not None:  # a gap: start afresh from the measurements
            self.reinitialise()
        if ts == 0.0:
            if not measure:  # without V the centripetal term is unknown: wait for a sample with a speed
                return True
            wc = (w[0] - self.x[2], w[1] - self.x[3], w[2] - self.x[4])
            self._initialise(t, wc, accel, speed, accel_long, measure)
        else:
            self.predict(self._prev_w, w, ts, t)  # type: ignore[arg-type]
            # the rates' derivative: backward difference, first-order low-pass over wdot_tau_s
            a = ts / (self.params.wdot_tau_s + ts)
            raw = (np.array(w) - np.array(self._prev_w)) / ts
            self._wdot = self._wdot + a * (raw - self._wdot)
            if measure:
                self.update(t, w, tuple(self._wdot), accel, speed, accel_long, accel_long_var, ts)
        self._prev_t = t
        self._prev_w = w
        # the output: roll and pitch predicted over the IMU's delay with this sample's rates
        x = self.x
        rates = euler_rates(x[0], x[1], w[0] - x[2], w[1] - x[3], w[2] - x[4])
        lead = self.params.output_lead_s
        self._out = (float(x[0] + lead * rates[0]), float(x[1] + lead * rates[1]))
        return True

    def euler_rates(self, gyro: Sequence[float]) -> tuple[float, float, float]:
        """Euler rates (rad/s) of the current estimate with the bias-corrected raw gyro."""
        x = self.x
        return euler_rates(x[0], x[1], gyro[0] - x[2], gyro[1] - x[3], gyro[2] - x[4])


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x: the matrix of v x (.)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _inverse_spd(a: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 1x1, 2x2 or 3x3 matrix (cofactors; no LAPACK call)."""
    n = a.shape[0]
    if n == 1:
        return np.array([[1.0 / a[0, 0]]])
    if n == 2:
        (p, q), (_, r) = a.tolist()
        d = 1.0 / (p * r - q * q)
        return np.array([[r * d, -q * d], [-q * d, p * d]])
    (a11, a12, a13), (_, a22, a23), (_, _, a33) = a.tolist()
    c11, c12, c13 = a22 * a33 - a23 * a23, a13 * a23 - a12 * a33, a12 * a23 - a13 * a22
    d = 1.0 / (a11 * c11 + a12 * c12 + a13 * c13)
    c22, c23, c33 = a11 * a33 - a13 * a13, a12 * a13 - a11 * a23, a11 * a22 - a12 * a12
    return np.array([[c11 * d, c12 * d, c13 * d], [c12 * d, c22 * d, c23 * d], [c13 * d, c23 * d, c33 * d]])


def solve_attitude(
    accel: Sequence[float], w: Sequence[float], v: float, vdot: float, grav: float,
    max_abs_roll: float = math.radians(80.0), max_abs_pitch: float = math.radians(45.0), iterations: int = 8,
) -> tuple[float, float]:
    """Roll and pitch (rad) that best explain one sample's specific force with eq. (6) (Gauss-Newton).

    Starts from the steady-turn roll atan(-wz V / g) and the longitudinal pitch
    asin((dV/dt - ax) / g); w are bias-corrected body rates (rad/s).
    """
    phi = math.atan2(-w[2] * v, grav)
    theta = math.asin(max(-0.7, min(0.7, (vdot - accel[0]) / grav)))
    for _ in range(iterations):
        y, h = measurement_model(phi, theta, w, v, vdot, grav)
        j = h[:, :2]
        r = np.array([accel[0] - y[0], accel[1] - y[1], accel[2] - y[2]])
        jtj = j.T @ j
        if not abs(np.linalg.det(jtj)) > 1e-9:
            break
        d = np.linalg.solve(jtj, j.T @ r)
        phi = min(max_abs_roll, max(-max_abs_roll, phi + float(d[0])))
        theta = min(max_abs_pitch, max(-max_abs_pitch, theta + float(d[1])))
        if abs(d[0]) + abs(d[1]) < 1e-7:
            break
    return phi, theta
