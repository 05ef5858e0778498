"""The attitude EKF of Boniolo, Corbetta & Savaresi, in closed form.

State x = [roll phi, pitch theta] (rad). Inputs u = [wx, wy, wz, g, dV/dt, V]
(rad/s, m/s^2, m/s^2, m/s). Outputs y = [ax, ay, az] (specific force, m/s^2).
Body frame x forward, y left, z up; Euler ZXY; roll positive with the right side
down, pitch positive nose down (see docs/paper-notes.md, docs/errata.md).

f is eq. (9) with the corrected first row of eq. (5):
    phi_dot   = cos(theta) wx + sin(theta) wz
    theta_dot = tan(phi) sin(theta) wx + wy - tan(phi) cos(theta) wz
g is eq. (6)/(9). Prediction is Euler forward (eq. 11-12), the transition is the
second-order truncation A = I + Ac Ts + (Ac Ts)^2 / 2 (eq. 14), Q = q diag(1, Kq),
R = r diag(1, Kr, 1) (eq. 18).

The update (eq. 15) is computed in information form, which for a diagonal R is
algebraically the same as the printed gain form:
    P+ = (P-^-1 + C^T R^-1 C)^-1,  x+ = x- + P+ C^T R^-1 e,
and the normalised innovation squared NIS = e^T S^-1 e follows from Woodbury's
identity as sum(e_i^2 / r_i) - b^T P+ b with b = C^T R^-1 e. P+ is the inverse of a
symmetric positive definite 2x2 matrix built symmetrically, so it stays symmetric
positive definite by construction (no Joseph form needed), and the whole step is a
few hundred float operations with no numpy call. The step itself is defined once, in
attitude_ekf_step.py, as plain functions on floats that numba can also compile for the
filter bank (offline/attitude_ekf_bank.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import attitude_ekf_step as step
from .attitude_ekf_step import REFUSED, predict_step, sample_interval, update_step  # noqa: F401  (re-exported)

STANDARD_GRAVITY = 9.80665  # m/s^2

#: Named parameter sets of the paper's Table 4.1 (q in (rad/s)^2, r in (m/s^2)^2).
PRESETS: dict[str, dict[str, float]] = {
    "simulation": {"q": 1e-3, "r": 100.0, "kq": 1.0, "kr": 1.0},
    "experimental": {"q": 1e-6, "r": 375.0, "kq": 1.0, "kr": 1.0},
}


@dataclass(frozen=True)
class EkfParams:
    """Tuning and safety limits of the attitude EKF (SI units, angles in rad)."""

    q: float = PRESETS["experimental"]["q"]
    r: float = PRESETS["experimental"]["r"]
    kq: float = 1.0
    kr: float = 1.0
    initial_roll: float = 0.0
    initial_pitch: float = 0.0
    initial_roll_std: float = math.radians(30.0)
    initial_pitch_std: float = math.radians(10.0)
    max_gap_s: float = 0.1  # a longer interval between samples re-initialises
    max_abs_roll: float = math.radians(80.0)  # keeps tan(phi) and 1/cos(phi) finite
    max_abs_pitch: float = math.radians(45.0)

    @classmethod
    def preset(cls, name: str, **overrides: float) -> EkfParams:
        """Parameters of a Table 4.1 preset ("simulation", "experimental"), with overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown EKF preset {name!r}; known: {', '.join(sorted(PRESETS))}")
        return cls(**{**PRESETS[name], **overrides})

    def __post_init__(self) -> None:
        # bounds wide enough for any sane tuning, narrow enough that P, R^-1 and the 2x2 inverses
        # stay far from float64 underflow/overflow
        limits = {"q": (1e-15, 1e6), "r": (1e-9, 1e12), "kq": (1e-6, 1e6), "kr": (1e-6, 1e6),
                  "initial_roll_std": (1e-6, math.pi), "initial_pitch_std": (1e-6, math.pi),
                  "max_gap_s": (1e-4, 3600.0)}
        for key, (lo, hi) in limits.items():
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{key} must be a number in [{lo:g}, {hi:g}], got {value!r}")
        if not 0.0 < self.max_abs_roll < math.pi / 2:
            raise ValueError("max_abs_roll must lie in (0, pi/2)")
        if not 0.0 < self.max_abs_pitch < math.pi / 2:
            raise ValueError("max_abs_pitch must lie in (0, pi/2)")


# --- the model, eq. (3), (5), (6), (9) -------------------------------------------------


def euler_rates(phi: float, theta: float, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
    """Euler ZXY rates (phi_dot, theta_dot, psi_dot) from body rates: eq. (5), corrected first row."""
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    return (
        ct * wx + st * wz,
        tp * st * wx + wy - tp * ct * wz,
        (-st * wx + ct * wz) / cp,
    )


def body_rates(
    phi: float, theta: float, phi_dot: float, theta_dot: float, psi_dot: float
) -> tuple[float, float, float]:
    """Body rates (wx, wy, wz) from Euler ZXY rates: eq. (3)."""
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return (
        ct * phi_dot - st * cp * psi_dot,
        theta_dot + sp * psi_dot,
        st * phi_dot + cp * ct * psi_dot,
    )


def state_derivative(x: Sequence[float], u: Sequence[float]) -> np.ndarray:
    """f(x, u) of eq. (9) with the corrected first row: [phi_dot, theta_dot] in rad/s."""
    phi_dot, theta_dot, _ = euler_rates(x[0], x[1], u[0], u[1], u[2])
    return np.array([phi_dot, theta_dot])


def output_model(x: Sequence[float], u: Sequence[float]) -> np.ndarray:
    """g(x, u) of eq. (6)/(9): predicted specific force [ax, ay, az] in m/s^2."""
    phi, theta = x[0], x[1]
    wx, _, wz, grav, vdot, v = u
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    hv = (-st * wx + ct * wz) * v  # = cos(phi) * psi_dot * V
    tp = sp / cp
    return np.array(
        [
            -cp * st * grav + ct * vdot + tp * st * hv,
            sp * grav + hv,
            cp * ct * grav + st * vdot - tp * ct * hv,
        ]
    )


def state_jacobian(x: Sequence[float], u: Sequence[float]) -> np.ndarray:
    """Ac = df/dx (2x2), analytic."""
    phi, theta = x[0], x[1]
    wx, _, wz = u[0], u[1], u[2]
    cp = math.cos(phi)
    tp = math.tan(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return np.array(
        [
            [0.0, -st * wx + ct * wz],
            [(st * wx - ct * wz) / (cp * cp), tp * (ct * wx + st * wz)],
        ]
    )


def output_jacobian(x: Sequence[float], u: Sequence[float]) -> np.ndarray:
    """C = dg/dx (3x2), analytic."""
    phi, theta = x[0], x[1]
    wx, _, wz, grav, vdot, v = u
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    sec2 = 1.0 / (cp * cp)
    hv = (-st * wx + ct * wz) * v
    hv_t = (-ct * wx - st * wz) * v  # d(hv)/dtheta
    return np.array(
        [
            [sp * st * grav + sec2 * st * hv, -cp * ct * grav - st * vdot + tp * (ct * hv + st * hv_t)],
            [cp * grav, hv_t],
            [-sp * ct * grav - sec2 * ct * hv, -cp * st * grav + ct * vdot - tp * (-st * hv + ct * hv_t)],
        ]
    )


# --- the filter ------------------------------------------------------------------------


def parameter_vector(params: EkfParams, gravity: float = STANDARD_GRAVITY) -> list[float]:
    """The constants ``prm`` of ``attitude_ekf_step.filter_step`` (the K_* indices) for these parameters."""
    p = params
    prm = [0.0] * step.PRM_SIZE
    prm[step.K_Q11], prm[step.K_Q22] = p.q, p.q * p.kq
    prm[step.K_IR1], prm[step.K_IR2], prm[step.K_IR3] = 1.0 / p.r, 1.0 / (p.r * p.kr), 1.0 / p.r
    prm[step.K_GRAV] = gravity
    prm[step.K_MAX_ROLL], prm[step.K_MAX_PITCH], prm[step.K_MAX_GAP] = p.max_abs_roll, p.max_abs_pitch, p.max_gap_s
    prm[step.K_PHI0], prm[step.K_THETA0] = p.initial_roll, p.initial_pitch
    prm[step.K_P0_11], prm[step.K_P0_22] = p.initial_roll_std**2, p.initial_pitch_std**2
    return [float(v) for v in prm]


class AttitudeEKF:
    """Roll/pitch EKF with a filterpy-like predict/update split.

    Attributes are plain: ``x`` (roll, pitch in rad), ``P`` (2x2 covariance, rad^2),
    ``y`` (last innovation, m/s^2), ``nis`` (last normalised innovation squared).
    ``step(t, gyro, accel, speed, accel_long)`` is what the pipeline calls once per
    sample: it predicts with the previous sample's inputs over the measured interval,
    then updates with this sample. The step is ``attitude_ekf_step.filter_step`` on the flat
    list ``s`` (S_* indices) with the constants ``prm``, the same function the bank compiles.
    """

    def __init__(self, params: EkfParams | None = None, gravity: float = STANDARD_GRAVITY) -> None:
        self.params = params or EkfParams()
        self.gravity = float(gravity)
        self.prm = parameter_vector(self.params, self.gravity)
        self.s = [0.0] * step.STATE_SIZE
        self.reset()

    # plain attributes as numpy views for users; the hot path keeps floats
    @property
    def x(self) -> np.ndarray:
        return np.array(self.s[step.S_PHI:step.S_THETA + 1])

    @property
    def P(self) -> np.ndarray:  # filterpy's name
        s = self.s
        return np.array([[s[step.S_P11], s[step.S_P12]], [s[step.S_P12], s[step.S_P22]]])

    @property
    def y(self) -> np.ndarray:
        return np.array(self.innovation)

    @property
    def innovation(self) -> tuple[float, float, float]:
        """Last innovation y - g(x-, u) as floats, m/s^2."""
        s = self.s
        return s[step.S_E1], s[step.S_E2], s[step.S_E3]

    nis = step.STATE.slot("nis", writable=False)  # normalised innovation squared of the last update

    roll = step.STATE.slot("phi", writable=False)  # roll estimate, rad

    pitch = step.STATE.slot("theta", writable=False)  # pitch estimate, rad

    @property
    def roll_std(self) -> float:
        """Posterior standard deviation of roll, rad."""
        return math.sqrt(self.s[step.S_P11])

    @property
    def pitch_std(self) -> float:
        """Posterior standard deviation of pitch, rad."""
        return math.sqrt(self.s[step.S_P22])

    resets = step.STATE.slot("resets", writable=False)  # re-initialisations (gaps, requests)

    rejected = step.STATE.slot("rejected", writable=False)  # refused samples (non-finite input, time not advancing)

    @property
    def start_time(self) -> float | None:
        """Time of the first sample since the last (re)start (s), None before one."""
        t = self.s[step.S_START]
        return None if math.isnan(t) else t

    def reset(self, roll: float | None = None, pitch: float | None = None) -> None:
        """Back to the configured initial state and covariance (or the given angles); counters kept."""
        p = self.params
        step.reset_state(self.s, self.prm, p.initial_roll if roll is None else float(roll),
                         p.initial_pitch if pitch is None else float(pitch))

    def set_state(self, x: Sequence[float], P: Sequence[Sequence[float]]) -> None:  # P: filterpy's name
        """Set state and covariance directly (tests, benchmarks)."""
        s = self.s
        s[step.S_PHI], s[step.S_THETA] = float(x[0]), float(x[1])
        s[step.S_P11], s[step.S_P12], s[step.S_P22] = float(P[0][0]), 0.5 * (float(P[0][1]) + float(P[1][0])), float(
            P[1][1])

    def predict(self, wx: float, wy: float, wz: float, ts: float) -> None:
        """A priori step over ts seconds with the body rates of the previous sample (eq. 12, 14, 15)."""
        s, prm = self.s, self.prm
        phi, theta, p11, p12, p22 = s[step.S_PHI], s[step.S_THETA], s[step.S_P11], s[step.S_P12], s[step.S_P22]
        s[step.S_PHI], s[step.S_THETA], s[step.S_P11], s[step.S_P12], s[step.S_P22] = predict_step(
            phi, theta, p11, p12, p22, wx, wy, wz, ts, prm[step.K_Q11], prm[step.K_Q22],
            prm[step.K_MAX_ROLL], prm[step.K_MAX_PITCH])

    def update(
        self, ax: float, ay: float, az: float, wx: float, wz: float, vdot: float, v: float
    ) -> None:
        """A posteriori step with the measured specific force and this sample's inputs (eq. 12, 13, 15)."""
        s, prm = self.s, self.prm
        (phi, theta, p11, p12, p22, e1, e2, e3, nis, restarted) = update_step(
            s[step.S_PHI], s[step.S_THETA], s[step.S_P11], s[step.S_P12], s[step.S_P22], ax, ay, az, wx, wz, vdot, v,
            prm[step.K_GRAV], prm[step.K_IR1], prm[step.K_IR2], prm[step.K_IR3], prm[step.K_P0_11], prm[step.K_P0_22],
            prm[step.K_MAX_ROLL], prm[step.K_MAX_PITCH])
        if restarted:
            self.reinitialise()
        s[step.S_PHI], s[step.S_THETA], s[step.S_P11], s[step.S_P12], s[step.S_P22] = phi, theta, p11, p12, p22
        s[step.S_E1], s[step.S_E2], s[step.S_E3], s[step.S_NIS] = e1, e2, e3, nis

    def step(
        self,
        t: float,
        gyro: Sequence[float],
        accel: Sequence[float],
        speed: float,
        accel_long: float,
        measure: bool = True,
    ) -> bool:
        """One sample at time t (s): gyro (rad/s), accel (m/s^2), V (m/s), dV/dt (m/s^2), body axes.

        Predicts with the previous sample's gyro over the actual interval, then updates
        (``measure=False``: predicts only, for a sample without a valid speed; V and
        dV/dt are then ignored).
        Returns False (and counts it in ``rejected``) when the sample is refused: a
        non-finite input, or a time that does not advance. An interval longer than
        ``params.max_gap_s`` re-initialises the filter (counted in ``resets``) instead of
        integrating blindly across the gap. (``attitude_ekf_step.filter_step``.)
        """
        return step.filter_step(self.s, self.prm, t, gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2],
                                speed, accel_long, measure)

    def reinitialise(self) -> None:
        """Re-initialise after a gap or on request; counted in ``resets``."""
        step.reinitialise_state(self.s, self.prm)
