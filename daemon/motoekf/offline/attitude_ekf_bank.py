"""A bank of M attitude EKFs with different (q, r, Kq, Kr), advanced over the same samples.

Every member sees the same inputs; only the tuning differs. Each member is exactly the scalar
``AttitudeEKF``: the kernel below runs, per member, the function ``AttitudeEKF.step`` runs,
``attitude_ekf_step.filter_step`` (the one definition of the step: which samples are taken,
Euler-forward prediction with the previous sample's gyro, information-form update,
re-initialisation after a gap > ``max_gap_s``, predict-only samples, rejected samples), after the
pipeline's lean correction of V.

With numba (the ``motoekf[fast]`` extra) the kernel is compiled, blocks of members in parallel (prange),
with fused multiply-adds (``BANK_FASTMATH``: results within a few ulp of the scalar filter's);
without it the same source runs as Python (slower: about the scalar filter's cost per member-step).

Shapes: ``q, r, kq, kr`` (M,); state ``x`` (M, 2) = [roll, pitch] in rad; covariance as three
arrays ``p11, p12, p22`` (M,) in rad^2.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..estimation import attitude_ekf_step as step
from ..estimation.attitude_ekf import STANDARD_GRAVITY, EkfParams, parameter_vector
from ..estimation.wheel_speed import speed_at_lean
from .jit_compiler import compile_kernel, jit_functions, numba_missing_reason

ChunkCallback = Callable[[int, int, np.ndarray, np.ndarray], None]


MEMBER_BLOCK = 16  # members advanced together, sample by sample (module docstring of make_bank_kernel)
# numba's fastmath flags for the compiled bank: only ``contract`` (a * b + c as one fused multiply-add,
# rounded once): the members then differ from the scalar filter by a few ulp (P by <= 5e-14 relative
# over 6000 samples, measured), never by NaN/inf handling, which the step's checks rely on
BANK_FASTMATH = frozenset({"contract"})


def make_bank_kernel(filter_step: Callable[..., Any], reinitialise: Callable[..., Any], lean: Callable[..., Any],
                     prange: Callable[..., Any], block: int = MEMBER_BLOCK) -> Callable[..., None]:
    """The bank kernel over ``filter_step`` and ``reinitialise`` (the scalar filter's whole step and its
    re-initialisation, attitude_ekf_step.py) and ``lean`` (the pipeline's V, dV/dt at lean,
    wheel_speed.speed_at_lean); plain or compiled.

    ``bank_chunk(i0, i1, t, gyro, accel, speed, accel_long, measure, feed, crown, restart, prm, lean_rate,
    state, out, accepted)`` advances every member j through samples i0..i1-1, in blocks of ``block``
    members (``prange`` over the blocks), each block sample by sample: per sample and member a
    re-initialisation where ``restart`` (the pipeline restarted before it: its clock stepped back),
    the pipeline's V, dV/dt lean correction by ``crown`` with the member's state before the step,
    then ``filter_step(state[j], prm[j], ...)`` (the state and constant layouts S_*, K_* of
    attitude_ekf_step.py), writing roll and pitch to ``out[j][0][i - i0]``, ``out[j][1][i - i0]``;
    member 0 writes ``accepted[i]``. ``lean_rate``: the lean-rate term on (True) or off.
    Members in the inner loop: one member's steps are one long chain of dependent operations (each
    step starts from the last one's state), the next member's step is independent of it, so the
    processor overlaps them (compiled: about 10 % faster per member-step than member by member,
    bench/bench_tune.py).
    Indexing is ``a[i][k]`` throughout so the same source runs on numpy arrays (compiled) and on
    nested Python lists (plain Python, much faster there than numpy element access).
    """
    phi_i, theta_i = step.S_PHI, step.S_THETA

    def bank_chunk(i0, i1, t, gyro, accel, speed, accel_long, measure, feed, crown, restart,
                   prm, lean_rate, state, out, accepted):
        m = len(prm)
        for b in prange((m + block - 1) // block):
            j0 = b * block
            j1 = min(m, j0 + block)
            for i in range(i0, i1):
                fed, meas, cr = feed[i], measure[i], crown[i]
                g, a = gyro[i], accel[i]
                for j in range(j0, j1):
                    s, pj = state[j], prm[j]
                    ok = False
                    if restart[i]:
                        reinitialise(s, pj)
                    if fed:
                        v, vd = speed[i], accel_long[i]
                        if meas and cr != 0.0:  # the pipeline's V, dV/dt at lean, with the state before this step
                            v, vd = lean(s[phi_i], s[theta_i], (g[0], g[1], g[2]), v, vd, cr, lean_rate)
                        ok = filter_step(s, pj, t[i], g[0], g[1], g[2], a[0], a[1], a[2], v, vd, meas)
                    if j == 0:
                        accepted[i] = ok
                    out[j][0][i - i0] = s[phi_i]
                    out[j][1][i - i0] = s[theta_i]

    return bank_chunk


def _compiled_kernel() -> Callable[..., None] | None:
    def factory(njit: Callable[..., Any], prange: Callable[..., Any]) -> Callable[..., None]:
        # the step inlined into the kernel (numba's own inlining, before LLVM's): about 10 % faster
        compiled = jit_functions(lambda f: njit(f, inline="always"), step.KERNEL_FUNCTIONS)
        return make_bank_kernel(compiled["filter_step"], compiled["reinitialise_state"], njit(speed_at_lean), prange)

    return compile_kernel("attitude_ekf_bank", factory, parallel=True, fastmath=BANK_FASTMATH)


_python_kernel = make_bank_kernel(step.filter_step, step.reinitialise_state, speed_at_lean, range)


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
        # filter_step's constants per member: the configured ones, with the member's Q and R^-1 as
        # attitude_ekf.parameter_vector forms them
        prm = np.tile(np.array(parameter_vector(self.params, self.gravity)), (m, 1))
        prm[:, step.K_Q11] = self.q
        prm[:, step.K_Q22] = self.q * self.kq
        prm[:, step.K_IR1] = 1.0 / self.r
        prm[:, step.K_IR2] = 1.0 / (self.r * self.kr)
        prm[:, step.K_IR3] = 1.0 / self.r
        self._prm = prm
        if compiled and numba_missing_reason():
            raise RuntimeError(numba_missing_reason())
        self._kernel = _compiled_kernel() if compiled is None or compiled else None
        self.compiled = self._kernel is not None
        self._state = np.zeros((m, step.STATE_SIZE))
        self.reset()

    # --- views ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.size

    @property
    def x(self) -> np.ndarray:
        """States (M, 2): [roll, pitch] in rad (a copy)."""
        return self._state[:, step.S_PHI:step.S_THETA + 1].copy()

    @property
    def roll(self) -> np.ndarray:
        """Roll estimates (M,), rad."""
        return self._state[:, step.S_PHI].copy()

    @property
    def pitch(self) -> np.ndarray:
        """Pitch estimates (M,), rad."""
        return self._state[:, step.S_THETA].copy()

    @property
    def p11(self) -> np.ndarray:
        """Roll variance (M,), rad^2."""
        return self._state[:, step.S_P11].copy()

    @property
    def p12(self) -> np.ndarray:
        """Roll-pitch covariance (M,), rad^2."""
        return self._state[:, step.S_P12].copy()

    @property
    def p22(self) -> np.ndarray:
        """Pitch variance (M,), rad^2."""
        return self._state[:, step.S_P22].copy()

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of the last update (M,), as AttitudeEKF.nis."""
        return self._state[:, step.S_NIS].copy()

    @property
    def resets(self) -> int:
        """Re-initialisations (gaps), as AttitudeEKF.resets (member 0's; the sample rules are common)."""
        return int(self._state[0, step.S_RESETS])

    @property
    def rejected(self) -> int:
        """Refused samples, as AttitudeEKF.rejected (member 0's)."""
        return int(self._state[0, step.S_REJECTED])

    @property
    def start_time(self) -> float | None:
        """Time of the first sample since the last (re)start (member 0's), s."""
        v = float(self._state[0, step.S_START])
        return None if math.isnan(v) else v

    # --- state ---------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the configured initial state and covariance for every member; counters to 0."""
        p = self.params
        self._state[:] = 0.0
        for s, prm in zip(self._state, self._prm, strict=True):
            step.reset_state(s, prm, p.initial_roll, p.initial_pitch)

    def reinitialise(self) -> None:
        """Re-initialise on request (as after a gap); counted in ``resets``."""
        for s, prm in zip(self._state, self._prm, strict=True):
            step.reinitialise_state(s, prm)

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
        restart: np.ndarray | None = None,
    ) -> np.ndarray:
        """Step through N samples: t (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s^2, speed (N,) m/s,
        accel_long (N,) m/s^2, measure (N,) bool (default all True), feed (N,) bool: samples to
        give the filter at all (the pipeline skips IMU-stale samples; default all), crown (N,)
        the per-sample ``crown_ratio`` of ``step`` (default 0), restart (N,) bool: re-initialise every
        member before the sample, as the pipeline does when the host clock stepped back (default none).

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
            np.zeros(n, dtype=bool) if restart is None else np.ascontiguousarray(restart, dtype=bool),
        )
        prm: Any = self._prm
        accepted = np.zeros(n, dtype=bool)
        size = max(1, min(chunk, n))
        buf = np.empty((self.size, 2, size))  # member-major for the kernel; handed out as (samples, 2, M)
        kernel = self._kernel
        if kernel is None:  # plain Python: nested lists index far faster than numpy elements
            cols = tuple(c.tolist() for c in cols)
            prm = prm.tolist()
        acc = [False] * n
        for start in range(0, n, size):
            stop = min(n, start + size)
            if kernel is None:
                state = self._state.tolist()
                out = [[[0.0] * (stop - start), [0.0] * (stop - start)] for _ in range(self.size)]
                _python_kernel(start, stop, *cols, prm, self.lean_rate_term, state, out, acc)
                self._state[:] = state
                buf[:, :, :stop - start] = out
                accepted[start:stop] = acc[start:stop]
            else:
                kernel(start, stop, *cols, prm, self.lean_rate_term, self._state, buf, accepted)
            if on_chunk is not None:
                on_chunk(start, stop, buf[:, :, :stop - start].transpose(2, 1, 0), accepted[start:stop])
        return accepted
