"""A bank of M attitude EKFs with different (q, r, Kq, Kr), advanced together with numpy.

Every member sees the same inputs; only the tuning differs. The formulas, and the order
of the floating-point operations, are those of the scalar ``AttitudeEKF`` (attitude_ekf.py):
Euler-forward prediction with the previous sample's gyro, second-order transition
A = I + Ac Ts + (Ac Ts)^2 / 2, information-form update, roll/pitch clamping, re-initialisation
after a gap > ``max_gap_s``, predict-only samples (``measure=False``) and rejection of
non-finite samples or non-advancing times. The results equal a scalar filter per member to
rounding (a few ulp). A few rewrites are exact in IEEE arithmetic (``-a + b == b - a``,
``(-a) * b == a * (-b)``) and save numpy calls.

Shapes: ``q, r, kq, kr`` (M,); state ``x`` (M, 2) = [roll, pitch] in rad; covariance as three
arrays ``p11, p12, p22`` (M,) in rad^2. Each ``step`` is a fixed number of numpy operations on
arrays of length M whatever M is; the control flow (gap, rejection) is shared by all members.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from .attitude_ekf import STANDARD_GRAVITY, EkfParams

ChunkCallback = Callable[[int, int, np.ndarray, np.ndarray], None]


def _member_array(name: str, value: float | Sequence[float] | np.ndarray, m: int | None) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if m is not None and arr.size == 1 and m != 1:
        arr = np.full(m, float(arr[0]))
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr) & (arr > 0.0)):
        raise ValueError(f"{name} must be positive finite numbers")
    return arr


class AttitudeEKFBank:
    """M roll/pitch EKFs (one per parameter set) stepped together.

    ``q`` in (rad/s)^2 and ``r`` in (m/s^2)^2, ``kq``, ``kr`` dimensionless (paper eq. 18);
    scalars broadcast to the length of the others. ``params`` gives the initial state,
    the initial standard deviations, ``max_gap_s`` and the roll/pitch limits (its own q, r,
    kq, kr are ignored).
    """

    def __init__(
        self,
        q: float | Sequence[float] | np.ndarray,
        r: float | Sequence[float] | np.ndarray,
        kq: float | Sequence[float] | np.ndarray = 1.0,
        kr: float | Sequence[float] | np.ndarray = 1.0,
        params: EkfParams | None = None,
        gravity: float = STANDARD_GRAVITY,
        lean_rate_term: bool = True,
    ) -> None:
        self.lean_rate_term = lean_rate_term  # the pipeline's dV/dt lean-rate term (config estimator.lean_rate_term)
        sizes = {np.size(v) for v in (q, r, kq, kr)} - {1}
        if len(sizes) > 1:
            raise ValueError(f"q, r, kq, kr must have one common length (or be scalars), got sizes {sorted(sizes)}")
        m = sizes.pop() if sizes else 1
        self.q = _member_array("q", q, m)
        self.r = _member_array("r", r, m)
        self.kq = _member_array("kq", kq, m)
        self.kr = _member_array("kr", kr, m)
        self.size = m
        self.params = params or EkfParams()
        self.gravity = float(gravity)
        # the same products as AttitudeEKF.__init__
        self._q11 = self.q.copy()
        self._q22 = self.q * self.kq
        self._ir1 = 1.0 / self.r
        self._ir2 = 1.0 / (self.r * self.kr)
        self._ir3 = 1.0 / self.r
        p = self.params
        self._lim = np.array([[p.max_abs_roll], [p.max_abs_pitch]])
        self._nlim = -self._lim
        self.resets = 0
        self.rejected = 0
        self._x = np.empty((2, m))  # rows: roll, pitch (contiguous); x is its (M, 2) transpose
        self._dx = np.empty((2, m))
        self.reset()

    # --- views ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.size

    @property
    def x(self) -> np.ndarray:
        """States (M, 2): [roll, pitch] in rad (a view; copy it to keep it)."""
        return self._x.T

    @property
    def roll(self) -> np.ndarray:
        """Roll estimates (M,), rad."""
        return self._x[0]

    @property
    def pitch(self) -> np.ndarray:
        """Pitch estimates (M,), rad."""
        return self._x[1]

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of the last update (M,), as AttitudeEKF.nis."""
        if self._last is None:
            return np.zeros(self.size)
        e1, e2, e3, w1, w2, w3, b1, b2, d1, d2 = self._last
        return e1 * w1 + e2 * w2 + e3 * w3 - (b1 * d1 + b2 * d2)

    # --- state ---------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the configured initial state and covariance for every member."""
        p = self.params
        m = self.size
        self._x[0].fill(p.initial_roll)
        self._x[1].fill(p.initial_pitch)
        self.p11 = np.full(m, p.initial_roll_std**2)
        self.p12 = np.zeros(m)
        self.p22 = np.full(m, p.initial_pitch_std**2)
        self._last: tuple[np.ndarray, ...] | None = None
        self._prev_t: float | None = None
        self._prev_u: tuple[float, float, float] | None = None
        self.start_time: float | None = None

    def reinitialise(self) -> None:
        """Re-initialise after a gap or on request; counted in ``resets``."""
        self.resets += 1
        self.reset()

    # --- the filter ----------------------------------------------------------------------

    def predict(self, wx: float, wy: float, wz: float, ts: float) -> None:
        """A priori step over ts seconds with the previous sample's body rates (rad/s)."""
        x = self._x
        s = np.sin(x)
        c = np.cos(x)
        sp, st = s
        cp, ct = c
        tp = sp / cp
        h = ct * wz - st * wx  # = -st*wx + ct*wz
        u = ct * wx + st * wz
        a21 = h / (cp * cp)  # Ac[1,0] is -a21
        a22 = tp * u
        dx = self._dx
        np.multiply(u, ts, out=dx[0])
        np.add(x[0], dx[0], out=dx[0])
        th = tp * st * wx
        th += wy
        th -= tp * ct * wz
        th *= ts
        np.add(x[1], th, out=dx[1])
        np.clip(dx, self._nlim, self._lim, out=x)
        m12 = h * ts
        m21 = a21 * -ts
        m22 = a22 * ts
        hm12 = 0.5 * m12
        b = hm12 * m21
        a11 = 1.0 + b
        a12 = m12 + hm12 * m22
        hm22 = 0.5 * m22
        a21_ = m21 + hm22 * m21
        a22_ = 1.0 + m22
        a22_ += b
        a22_ += hm22 * m22
        p11, p12, p22 = self.p11, self.p12, self.p22
        t11 = a11 * p11 + a12 * p12
        t12 = a11 * p12 + a12 * p22
        t21 = a21_ * p11 + a22_ * p12
        t22 = a21_ * p12 + a22_ * p22
        n11 = t11 * a11
        n11 += t12 * a12
        n11 += self._q11
        n12 = t11 * a21_
        n12 += t12 * a22_
        n22 = t21 * a21_
        n22 += t22 * a22_
        n22 += self._q22
        self.p11, self.p12, self.p22 = n11, n12, n22

    def update(self, ax: float, ay: float, az: float, wx: float, wz: float, vdot: float | np.ndarray,
               v: float | np.ndarray) -> None:
        """A posteriori step with the measured specific force (m/s^2) and this sample's inputs (V, dV/dt
        scalars or per-member arrays (M,))."""
        x = self._x
        grav = self.gravity
        s = np.sin(x)
        c = np.cos(x)
        sp, st = s
        cp, ct = c
        tp = sp / cp
        sec2 = 1.0 / (cp * cp)
        hv = ct * wz - st * wx
        hv *= v
        hv_t = ct * wx + st * wz
        hv_t *= -v  # = (-ct*wx - st*wz) * v
        cpg = cp * grav
        k1 = ct * vdot - cpg * st  # = -cpg*st + ct*vdot
        k3 = cpg * ct + st * vdot
        tps_hv = tp * st * hv
        tpc_hv = tp * ct * hv
        e1 = ax - (k1 + tps_hv)
        e2 = ay - (sp * grav + hv)
        e3 = az - (k3 - tpc_hv)
        c11 = sp * st * grav + sec2 * st * hv
        c12 = tp * (ct * hv + st * hv_t) - k3  # = -cpg*ct - st*vdot + tp*(...)
        c21 = cpg
        c22 = hv_t
        c31 = -(sp * ct * grav + sec2 * ct * hv)  # = -sp*ct*grav - sec2*ct*hv
        c32 = k1 - tp * (ct * hv_t - st * hv)  # = k1 - tp*(-st*hv + ct*hv_t)
        ir1, ir2, ir3 = self._ir1, self._ir2, self._ir3
        p11, p12, p22 = self.p11, self.p12, self.p22
        idet = 1.0 / (p11 * p22 - p12 * p12)
        i11 = p22 * idet + c11 * c11 * ir1 + c21 * c21 * ir2 + c31 * c31 * ir3
        i12 = c11 * c12 * ir1 - p12 * idet + c21 * c22 * ir2 + c31 * c32 * ir3
        i22 = p11 * idet + c12 * c12 * ir1 + c22 * c22 * ir2 + c32 * c32 * ir3
        jdet = 1.0 / (i11 * i22 - i12 * i12)
        n11 = i22 * jdet
        n12 = i12 * -jdet
        n22 = i11 * jdet
        w1 = e1 * ir1
        w2 = e2 * ir2
        w3 = e3 * ir3
        b1 = c11 * w1 + c21 * w2 + c31 * w3
        b2 = c12 * w1 + c22 * w2 + c32 * w3
        dx = self._dx
        d1 = n11 * b1
        d1 += n12 * b2
        d2 = n12 * b1
        d2 += n22 * b2
        np.add(x[0], d1, out=dx[0])
        np.add(x[1], d2, out=dx[1])
        np.clip(dx, self._nlim, self._lim, out=x)
        self.p11, self.p12, self.p22 = n11, n12, n22
        self._last = (e1, e2, e3, w1, w2, w3, b1, b2, d1, d2)

    def step(
        self,
        t: float,
        gyro: Sequence[float],
        accel: Sequence[float],
        speed: float,
        accel_long: float,
        measure: bool = True,
        crown_ratio: float = 0.0,
    ) -> bool:
        """One sample for every member, exactly as ``AttitudeEKF.step`` (t in s, SI inputs, body axes).

        ``crown_ratio`` (tyre crown radius / rolling radius, 0 = off) applies the live pipeline's
        lean correction of the wheel speed per member before the step, with that member's roll:
        V, dV/dt times k = 1 - crown_ratio (1 - cos(roll)) (only when measuring).
        Returns False (counted in ``rejected``) for a refused sample: non-finite input or a
        time that does not advance. A gap > ``params.max_gap_s`` re-initialises all members.
        """
        wx, wy, wz = float(gyro[0]), float(gyro[1]), float(gyro[2])
        ax, ay, az = float(accel[0]), float(accel[1]), float(accel[2])
        total = wx + wy + wz + ax + ay + az + t + ((speed + accel_long) if measure else 0.0)
        if not math.isfinite(total):
            self.rejected += 1
            return False
        vdot_lean = None
        if measure and crown_ratio:
            k0 = 1.0 - crown_ratio * (1.0 - np.cos(self._x[0]))  # roll before the prediction, as the pipeline
            if self.lean_rate_term:  # + V_wheel dk/dt, dk/dt = -ratio sin(roll) roll_rate (eq. 5), as the pipeline
                phi, theta = self._x[0], self._x[1]
                vdot_lean = accel_long * k0 - speed * crown_ratio * np.sin(phi) * (np.cos(theta) * wx
                                                                                  + np.sin(theta) * wz)
        else:
            k0 = None
        prev_t = self._prev_t
        if prev_t is not None:
            ts = t - prev_t
            if ts <= 0.0:
                self.rejected += 1
                return False
            if ts > self.params.max_gap_s:
                self.reinitialise()
            else:
                pwx, pwy, pwz = self._prev_u  # type: ignore[misc]
                self.predict(pwx, pwy, pwz, ts)
        if measure:
            if k0 is not None:
                vdot = accel_long * k0 if vdot_lean is None else vdot_lean
                self.update(ax, ay, az, wx, wz, vdot, speed * k0)  # type: ignore[arg-type]
            else:
                self.update(ax, ay, az, wx, wz, float(accel_long), float(speed))
        if self._prev_t is None:
            self.start_time = t
        self._prev_t = t
        self._prev_u = (wx, wy, wz)
        return True

    def run(
        self,
        t: np.ndarray,
        gyro: np.ndarray,
        accel: np.ndarray,
        speed: np.ndarray,
        accel_long: np.ndarray,
        measure: np.ndarray | None = None,
        feed: np.ndarray | None = None,
        crown: np.ndarray | None = None,
        on_chunk: ChunkCallback | None = None,
        chunk: int = 512,
    ) -> np.ndarray:
        """Step through N samples: t (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s^2, speed (N,) m/s,
        accel_long (N,) m/s^2, measure (N,) bool (default all True), feed (N,) bool: samples to
        give the filter at all (the pipeline skips IMU-stale samples; default all), crown (N,)
        the per-sample ``crown_ratio`` of ``step`` (default 0).

        After each sample the states are recorded; every ``chunk`` samples (and at the end)
        ``on_chunk(start, stop, states, accepted)`` gets the states of samples start..stop-1 as
        an array (stop - start, 2, M) (roll row 0, pitch row 1; a reused buffer) and their
        acceptance flags. Returns a bool (N,) array: True where the sample was fed and accepted.
        """
        n = len(t)
        tl = np.asarray(t, dtype=float).tolist()
        g = np.asarray(gyro, dtype=float).tolist()
        a = np.asarray(accel, dtype=float).tolist()
        v = np.asarray(speed, dtype=float).tolist()
        vd = np.asarray(accel_long, dtype=float).tolist()
        meas = [True] * n if measure is None else np.asarray(measure, dtype=bool).tolist()
        fed = [True] * n if feed is None else np.asarray(feed, dtype=bool).tolist()
        cr = [0.0] * n if crown is None else np.asarray(crown, dtype=float).tolist()
        accepted = np.zeros(n, dtype=bool)
        buf = np.empty((max(1, min(chunk, n)), 2, self.size))
        start = 0
        k = 0
        step = self.step
        for i in range(n):
            if fed[i]:
                accepted[i] = step(tl[i], g[i], a[i], v[i], vd[i], meas[i], cr[i])
            buf[k] = self._x
            k += 1
            if k == len(buf):
                if on_chunk is not None:
                    on_chunk(start, i + 1, buf, accepted[start:i + 1])
                start = i + 1
                k = 0
        if k and on_chunk is not None:
            on_chunk(start, n, buf[:k], accepted[start:n])
        return accepted
