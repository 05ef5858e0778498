"""A bank of M attitude EKFs with different (q, r, Kq, Kr), advanced over the same samples.

Every member sees the same inputs; only the tuning differs. Each member is exactly the scalar
``AttitudeEKF``: the kernel below runs, per member, the same ``predict_step`` and ``update_step``
(attitude_ekf_step.py, the one definition of the filter step) and ``sample_interval`` (which
samples a filter takes, attitude_ekf.py) in the same sequence as ``AttitudeEKF.step``:
Euler-forward prediction with the previous sample's gyro, information-form update,
re-initialisation after a gap > ``max_gap_s``, predict-only samples (``measure=False``),
rejection of non-finite samples and non-advancing times, plus the pipeline's lean correction of V.

With numba (the ``motoekf[fast]`` extra) the kernel is compiled, members in parallel (prange);
without it the same source runs as Python, one member after the other (slower: about the scalar
filter's cost per member-step).

Shapes: ``q, r, kq, kr`` (M,); state ``x`` (M, 2) = [roll, pitch] in rad; covariance as three
arrays ``p11, p12, p22`` (M,) in rad^2.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .attitude_ekf import REFUSED, STANDARD_GRAVITY, EkfParams, sample_interval
from .attitude_ekf_step import predict_step, update_step
from .jit_compiler import compile_kernel, numba_missing_reason
from .wheel_speed import speed_at_lean

ChunkCallback = Callable[[int, int, np.ndarray, np.ndarray], None]

# per-member state row: the scalar filter's attributes, as floats
_PHI, _THETA, _P11, _P12, _P22, _PREV_T, _PWX, _PWY, _PWZ, _HAS_PREV = range(10)
_E1, _E2, _E3, _NIS, _RESETS, _REJECTED, _START = range(10, 17)
_STATE_SIZE = 17


def make_bank_kernel(predict: Callable[..., Any], update: Callable[..., Any], lean: Callable[..., Any],
                     interval: Callable[..., Any], prange: Callable[..., Any]) -> Callable[..., None]:
    """The bank kernel over ``predict``/``update`` (the step functions, attitude_ekf_step.py), ``lean``
    (the pipeline's V, dV/dt at lean, wheel_speed.speed_at_lean) and ``interval`` (which samples a
    filter takes, attitude_ekf.sample_interval); plain or compiled.

    ``bank_chunk(i0, i1, t, gyro, accel, speed, accel_long, measure, feed, crown, q11, q22, ir1, ir2,
    ir3, consts, state, out, accepted)`` advances every member j (``prange``) through samples
    i0..i1-1: per sample exactly ``AttitudeEKF.step`` (after the pipeline's V, dV/dt lean correction
    by ``crown``), updating ``state[j]`` (the row layout above) and writing roll and pitch to
    ``out[j][0][i - i0]``, ``out[j][1][i - i0]``; member 0 writes ``accepted[i]``. ``consts`` =
    [gravity, max_roll, max_pitch, max_gap_s, initial roll, initial pitch, initial p11, initial p22,
    lean-rate term (1.0 on, 0.0 off)].
    Indexing is ``a[i][k]`` throughout so the same source runs on numpy arrays (compiled) and on
    nested Python lists (plain Python, much faster there than numpy element access).
    """

    def bank_chunk(i0, i1, t, gyro, accel, speed, accel_long, measure, feed, crown,  # noqa: PLR0913
                   q11, q22, ir1, ir2, ir3, consts, state, out, accepted):
        grav, max_roll, max_pitch, max_gap = consts[0], consts[1], consts[2], consts[3]
        phi0, theta0, p0_11, p0_22 = consts[4], consts[5], consts[6], consts[7]
        lean_rate = consts[8] != 0.0
        for j in prange(len(q11)):
            s = state[j]
            phi, theta, p11, p12, p22 = s[0], s[1], s[2], s[3], s[4]
            prev_t, pwx, pwy, pwz, has_prev = s[5], s[6], s[7], s[8], s[9] != 0.0
            e1, e2, e3, nis = s[10], s[11], s[12], s[13]
            resets, rejected, start = s[14], s[15], s[16]
            jq11, jq22, jir1, jir2, jir3 = q11[j], q22[j], ir1[j], ir2[j], ir3[j]
            roll_out, pitch_out = out[j][0], out[j][1]
            for i in range(i0, i1):
                ok = False
                if feed[i]:
                    ti = t[i]
                    g, a = gyro[i], accel[i]
                    wx, wy, wz = g[0], g[1], g[2]
                    ax, ay, az = a[0], a[1], a[2]
                    meas = measure[i]
                    v, vd = speed[i], accel_long[i]
                    cr = crown[i]
                    if meas and cr != 0.0:  # the pipeline's V, dV/dt at lean, with the state before this step
                        v, vd = lean(phi, theta, (wx, wy, wz), v, vd, cr, lean_rate)
                    # --- AttitudeEKF.step ---
                    total = wx + wy + wz + ax + ay + az + ti + ((v + vd) if meas else 0.0)
                    ts = interval(prev_t if has_prev else None, ti, total, max_gap)
                    ok = ts != REFUSED
                    if not ok:
                        rejected += 1.0
                    elif has_prev:
                        if ts == 0.0:  # a gap
                            resets += 1.0
                            phi, theta, p11, p12, p22 = phi0, theta0, p0_11, 0.0, p0_22
                            e1, e2, e3, nis = 0.0, 0.0, 0.0, 0.0
                            has_prev = False
                        else:
                            phi, theta, p11, p12, p22 = predict(phi, theta, p11, p12, p22, pwx, pwy, pwz, ts,
                                                                jq11, jq22, max_roll, max_pitch)
                    if ok:
                        if meas:
                            (phi, theta, p11, p12, p22, e1, e2, e3, nis, restarted) = update(
                                phi, theta, p11, p12, p22, ax, ay, az, wx, wz, vd, v, grav, jir1, jir2, jir3,
                                p0_11, p0_22, max_roll, max_pitch)
                            if restarted:
                                resets += 1.0
                                has_prev = False
                        if not has_prev:
                            start = ti
                        prev_t, pwx, pwy, pwz, has_prev = ti, wx, wy, wz, True
                if j == 0:
                    accepted[i] = ok
                roll_out[i - i0] = phi
                pitch_out[i - i0] = theta
            s[0], s[1], s[2], s[3], s[4] = phi, theta, p11, p12, p22
            s[5], s[6], s[7], s[8], s[9] = prev_t, pwx, pwy, pwz, 1.0 if has_prev else 0.0
            s[10], s[11], s[12], s[13] = e1, e2, e3, nis
            s[14], s[15], s[16] = resets, rejected, start

    return bank_chunk


def _compiled_kernel() -> Callable[..., None] | None:
    return compile_kernel("attitude_ekf_bank", lambda njit, prange: make_bank_kernel(
        njit(predict_step), njit(update_step), njit(speed_at_lean), njit(sample_interval), prange), parallel=True)


_python_kernel = make_bank_kernel(predict_step, update_step, speed_at_lean, sample_interval, range)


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
    kq, kr are ignored). ``compiled``: True needs numba, False runs the kernel as Python,
    None (default) compiles when numba is installed.
    """

    def __init__(
        self,
        q: float | Sequence[float] | np.ndarray,
        r: float | Sequence[float] | np.ndarray,
        kq: float | Sequence[float] | np.ndarray = 1.0,
        kr: float | Sequence[float] | np.ndarray = 1.0,
        params: EkfParams | None = None,
        gravity: float = STANDARD_GRAVITY,
        compiled: bool | None = None,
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
        self._consts = np.array([self.gravity, p.max_abs_roll, p.max_abs_pitch, p.max_gap_s, p.initial_roll,
                                 p.initial_pitch, p.initial_roll_std**2, p.initial_pitch_std**2,
                                 1.0 if lean_rate_term else 0.0])
        if compiled and numba_missing_reason():
            raise RuntimeError(numba_missing_reason())
        self._kernel = _compiled_kernel() if compiled is None or compiled else None
        self.compiled = self._kernel is not None
        self._state = np.empty((m, _STATE_SIZE))
        self.reset()

    # --- views ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.size

    @property
    def x(self) -> np.ndarray:
        """States (M, 2): [roll, pitch] in rad (a copy)."""
        return self._state[:, _PHI:_THETA + 1].copy()

    @property
    def roll(self) -> np.ndarray:
        """Roll estimates (M,), rad."""
        return self._state[:, _PHI].copy()

    @property
    def pitch(self) -> np.ndarray:
        """Pitch estimates (M,), rad."""
        return self._state[:, _THETA].copy()

    @property
    def p11(self) -> np.ndarray:
        """Roll variance (M,), rad^2."""
        return self._state[:, _P11].copy()

    @property
    def p12(self) -> np.ndarray:
        """Roll-pitch covariance (M,), rad^2."""
        return self._state[:, _P12].copy()

    @property
    def p22(self) -> np.ndarray:
        """Pitch variance (M,), rad^2."""
        return self._state[:, _P22].copy()

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of the last update (M,), as AttitudeEKF.nis."""
        return self._state[:, _NIS].copy()

    @property
    def resets(self) -> int:
        """Re-initialisations (gaps), as AttitudeEKF.resets (member 0's; the sample rules are common)."""
        return int(self._state[0, _RESETS]) + self._extra_resets

    @property
    def rejected(self) -> int:
        """Refused samples, as AttitudeEKF.rejected (member 0's)."""
        return int(self._state[0, _REJECTED])

    @property
    def start_time(self) -> float | None:
        """Time of the first sample since the last (re)start (member 0's), s."""
        v = float(self._state[0, _START])
        return None if math.isnan(v) or not self._state[0, _HAS_PREV] else v

    # --- state ---------------------------------------------------------------------------

    def _initial_state(self) -> None:
        p = self.params
        st = self._state
        st[:] = 0.0
        st[:, _PHI] = p.initial_roll
        st[:, _THETA] = p.initial_pitch
        st[:, _P11] = p.initial_roll_std**2
        st[:, _P22] = p.initial_pitch_std**2
        st[:, _PREV_T] = math.nan
        st[:, _START] = math.nan

    def reset(self) -> None:
        """Back to the configured initial state and covariance for every member; counters to 0."""
        self._initial_state()
        self._extra_resets = 0

    def reinitialise(self) -> None:
        """Re-initialise on request (as after a gap); counted in ``resets``."""
        counts = self._state[:, _RESETS:_REJECTED + 1].copy()
        self._initial_state()
        self._state[:, _RESETS:_REJECTED + 1] = counts
        self._extra_resets += 1

    # --- the filter ----------------------------------------------------------------------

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
        lean correction of the wheel speed per member before the step, with that member's state:
        ``wheel_speed.speed_at_lean`` (only when measuring).
        Returns False (counted in ``rejected``) for a refused sample: non-finite input or a
        time that does not advance. A gap > ``params.max_gap_s`` re-initialises all members.
        """
        accepted = self.run(np.array([t], dtype=float), np.array([gyro], dtype=float).reshape(1, 3),
                            np.array([accel], dtype=float).reshape(1, 3), np.array([speed], dtype=float),
                            np.array([accel_long], dtype=float), np.array([measure], dtype=bool),
                            crown=np.array([crown_ratio], dtype=float))
        return bool(accepted[0])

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
        cols = (
            np.ascontiguousarray(t, dtype=float),
            np.ascontiguousarray(gyro, dtype=float).reshape(n, 3),
            np.ascontiguousarray(accel, dtype=float).reshape(n, 3),
            np.ascontiguousarray(speed, dtype=float),
            np.ascontiguousarray(accel_long, dtype=float),
            np.ones(n, dtype=bool) if measure is None else np.ascontiguousarray(measure, dtype=bool),
            np.ones(n, dtype=bool) if feed is None else np.ascontiguousarray(feed, dtype=bool),
            np.zeros(n) if crown is None else np.ascontiguousarray(crown, dtype=float),
        )
        members = (self._q11, self._q22, self._ir1, self._ir2, self._ir3)
        accepted = np.zeros(n, dtype=bool)
        size = max(1, min(chunk, n))
        buf = np.empty((self.size, 2, size))  # member-major for the kernel; handed out as (samples, 2, M)
        kernel = self._kernel
        if kernel is None:  # plain Python: nested lists index far faster than numpy elements
            cols = tuple(c.tolist() for c in cols)
            members = tuple(c.tolist() for c in members)
            consts: Any = self._consts.tolist()
        else:
            consts = self._consts
        acc = [False] * n
        for start in range(0, n, size):
            stop = min(n, start + size)
            if kernel is None:
                state = self._state.tolist()
                out = [[[0.0] * (stop - start), [0.0] * (stop - start)] for _ in range(self.size)]
                _python_kernel(start, stop, *cols, *members, consts, state, out, acc)
                self._state[:] = state
                buf[:, :, :stop - start] = out
                accepted[start:stop] = acc[start:stop]
            else:
                kernel(start, stop, *cols, *members, consts, self._state, buf, accepted)
            if on_chunk is not None:
                on_chunk(start, stop, buf[:, :, :stop - start].transpose(2, 1, 0), accepted[start:stop])
        return accepted
