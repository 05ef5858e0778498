"""A bank of M default filters (attitude_bias_ekf) with different noise levels, over the same samples.

Each member runs exactly what the pipeline runs around ``AttitudeBiasEKF.step`` per sample: the
standstill bias anchor, V and dV/dt at the member's own lean (``wheel_speed.speed_at_lean``),
the dV/dt variance (``wheel_speed.accel_long_variance``) and ``attitude_bias_ekf_step.filter_step``
itself: the same source, compiled by numba (``motoekf[fast]``; members in parallel) or run as
Python. What a member does not run is the innovation monitor: the windows in which it lets the
roll/pitch-rate bias walk fast (``open_bias``) are inputs, those of the pipeline's own run with
the configured filter. The member with the configured parameters therefore reproduces the
pipeline's default filter exactly; other members see the configured filter's windows.

The inputs are what ``AttitudePipeline.bias_ekf_inputs`` reports (offline/tuning.py records them):
only the samples the filter was given. Shapes: N samples, M members.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..estimation import attitude_bias_ekf_step as step
from ..estimation.attitude_bias_ekf import BiasEkfParams, initial_state, parameter_vector
from ..estimation.attitude_bias_ekf_step import (
    A_OPEN_PITCH,
    A_OPEN_ROLL,
    A_OUT_PITCH,
    A_OUT_ROLL,
    A_RESETS,
    BIAS_X,
    BIAS_Y,
    BIAS_Z,
    K_ANCHOR_VAR,
    PITCH,
    ROLL,
)
from ..estimation.attitude_ekf import STANDARD_GRAVITY
from ..estimation.wheel_speed import accel_long_variance, speed_at_lean
from .jit_compiler import compile_kernel, jit_functions, numba_missing_reason

ChunkCallback = Callable[[int, int, np.ndarray, np.ndarray], None]
KERNEL_FUNCTIONS = (*step.KERNEL_FUNCTIONS, speed_at_lean, accel_long_variance)



def make_bias_bank_kernel(f: dict[str, Callable[..., Any]], prange: Callable[..., Any]) -> Callable[..., None]:
    """The bank kernel over the step functions ``f`` (by name: plain, or compiled by ``jit_functions``).

    ``bias_bank_chunk(i0, i1, t, gyro, accel, v_wheel, vdot_wheel, crown, measure, anchor, anchor_bias,
    open_until, restart, lean_rate, prm, state, aux, out, accepted)`` advances every member j (``prange``) through
    samples i0..i1-1, changing ``state[j]`` and ``aux[j]`` (attitude_bias_ekf_step's layouts) with the
    constants ``prm[j]``, and writes the output roll and pitch to ``out[j][0][i - i0]``,
    ``out[j][1][i - i0]``; member 0 writes ``accepted[i]``. Indexing is ``a[i][k]`` throughout so that
    the same source runs on numpy arrays (compiled) and on nested lists (Python).
    """
    filter_step, anchor_step, reset_aux = f["filter_step"], f["anchor_step"], f["reset_aux"]
    lean, vdot_variance = f["speed_at_lean"], f["accel_long_variance"]

    def bias_bank_chunk(i0, i1, t, gyro, accel, v_wheel, vdot_wheel, crown, measure, anchor,
                        anchor_bias, open_until, restart, lean_rate, prm, state, aux, out, accepted):
        for j in prange(len(prm)):
            s, a, p = state[j], aux[j], prm[j]
            roll_out, pitch_out = out[j][0], out[j][1]
            for i in range(i0, i1):
                if restart[i]:  # the pipeline restarted before this sample (its clock stepped back)
                    a[A_RESETS] += 1.0
                    reset_aux(s, a)
                if anchor[i]:  # a standstill just ended: its bias estimate (AttitudePipeline._step_bias_ekf)
                    b = anchor_bias[i]
                    anchor_step(s, b[0], b[1], b[2], p[K_ANCHOR_VAR])
                g, acc = gyro[i], accel[i]
                gx, gy, gz = g[0], g[1], g[2]
                vw, vdw = v_wheel[i], vdot_wheel[i]
                v, vd = lean(s[ROLL], s[PITCH], (gx - s[BIAS_X], gy - s[BIAS_Y], gz - s[BIAS_Z]), vw, vdw, crown[i],
                             lean_rate)
                ok = filter_step(s, a, p, t[i], gx, gy, gz, acc[0], acc[1], acc[2], v, vd, measure[i],
                                 vdot_variance(vd, vdw))
                if ok:  # the monitor's windows of the pipeline's run (open_bias)
                    ou = open_until[i]
                    if ou[0] > a[A_OPEN_ROLL]:
                        a[A_OPEN_ROLL] = ou[0]
                    if ou[1] > a[A_OPEN_PITCH]:
                        a[A_OPEN_PITCH] = ou[1]
                if j == 0:
                    accepted[i] = ok
                roll_out[i - i0] = a[A_OUT_ROLL]
                pitch_out[i - i0] = a[A_OUT_PITCH]

    return bias_bank_chunk


def _compiled_kernel() -> Callable[..., None] | None:
    return compile_kernel("attitude_bias_ekf_bank", lambda njit, prange: make_bias_bank_kernel(
        jit_functions(njit, KERNEL_FUNCTIONS), prange), parallel=True)


_python_kernel = make_bias_bank_kernel({f.__name__: f for f in KERNEL_FUNCTIONS}, range)


class AttitudeBiasEKFBank:
    """M default filters, one per ``BiasEkfParams``, stepped together (roll/pitch outputs in rad).

    ``compiled``: True needs numba, False runs the kernel as Python, None (default) compiles when
    numba is installed. ``lean_rate_term``: the pipeline's ``estimator.lean_rate_term``.
    """

    def __init__(self, params: Sequence[BiasEkfParams], gravity: float = STANDARD_GRAVITY,
                 compiled: bool | None = None, lean_rate_term: bool = True) -> None:
        if not params:
            raise ValueError("a bank needs at least one parameter set")
        self.params = list(params)
        self.size = len(self.params)
        self.gravity = float(gravity)
        self.lean_rate_term = bool(lean_rate_term)
        self._prm = np.array([parameter_vector(p, self.gravity) for p in self.params])
        if compiled and numba_missing_reason():
            raise RuntimeError(numba_missing_reason())
        self._kernel = _compiled_kernel() if compiled is None or compiled else None
        self.compiled = self._kernel is not None
        self.state = np.array([initial_state(p) for p in self.params])
        self.aux = np.zeros((self.size, step.AUX_SIZE))
        for j in range(self.size):
            row = self.aux[j].tolist()
            step.reset_aux(self.state[j].tolist(), row)
            self.aux[j] = row

    def __len__(self) -> int:
        return self.size

    @property
    def roll(self) -> np.ndarray:
        """Output roll (M,), rad (the IMU delay compensated, as AttitudeBiasEKF.roll)."""
        return self.aux[:, A_OUT_ROLL].copy()

    @property
    def pitch(self) -> np.ndarray:
        """Output pitch (M,), rad."""
        return self.aux[:, A_OUT_PITCH].copy()

    @property
    def bias(self) -> np.ndarray:
        """Gyro bias estimates (M, 3), rad/s."""
        return self.state[:, step.BIAS_X:step.BIAS_Z + 1].copy()

    def run(
        self,
        t: np.ndarray,
        gyro: np.ndarray,
        accel: np.ndarray,
        v_wheel: np.ndarray,
        vdot_wheel: np.ndarray,
        crown: np.ndarray,
        measure: np.ndarray,
        anchor_bias: np.ndarray,
        open_until: np.ndarray,
        restart: np.ndarray | None = None,
        on_chunk: ChunkCallback | None = None,
        chunk: int = 512,
    ) -> np.ndarray:
        """Step through N samples: t (N,) s, raw gyro (N, 3) rad/s, accel (N, 3) m/s^2, wheel V (N,) m/s
        and dV/dt (N,) m/s^2, crown ratio (N,), measure (N,) bool, the standstill bias anchored before
        each sample (N, 3) rad/s (NaN rows: none) and the monitor's open-until times after it (N, 2) s
        (roll, pitch; -inf: none), restart (N,) bool: the pipeline restarted before the sample (a clock
        step: the filter is re-initialised, as ``AttitudeBiasEKF.reinitialise``; default none).

        Every ``chunk`` samples (and at the end) ``on_chunk(start, stop, outputs, accepted)`` gets the
        output roll and pitch of samples start..stop-1 as (stop - start, 2, M) (a reused buffer) and
        their acceptance flags. Returns the acceptance flags (N,) (the same for every member).
        """
        n = len(t)
        anchor_bias = np.ascontiguousarray(anchor_bias, dtype=float).reshape(n, 3)
        cols: tuple[Any, ...] = (
            np.ascontiguousarray(t, dtype=float),
            np.ascontiguousarray(gyro, dtype=float).reshape(n, 3),
            np.ascontiguousarray(accel, dtype=float).reshape(n, 3),
            np.ascontiguousarray(v_wheel, dtype=float),
            np.ascontiguousarray(vdot_wheel, dtype=float),
            np.ascontiguousarray(crown, dtype=float),
            np.ascontiguousarray(measure, dtype=bool),
            np.isfinite(anchor_bias).all(axis=1),
            np.nan_to_num(anchor_bias),
            np.ascontiguousarray(open_until, dtype=float).reshape(n, 2),
            np.zeros(n, dtype=bool) if restart is None else np.ascontiguousarray(restart, dtype=bool),
        )
        accepted = np.zeros(n, dtype=bool)
        size = max(1, min(chunk, n))
        buf = np.empty((self.size, 2, size))
        kernel = self._kernel
        if kernel is None:  # plain Python: nested lists index far faster than numpy elements
            cols = tuple(c.tolist() for c in cols)
            prm: Any = self._prm.tolist()
            state, aux = self.state.tolist(), self.aux.tolist()
            acc = [False] * n
        for start in range(0, n, size):
            stop = min(n, start + size)
            if kernel is None:
                out = [[[0.0] * (stop - start), [0.0] * (stop - start)] for _ in range(self.size)]
                _python_kernel(start, stop, *cols, self.lean_rate_term, prm, state, aux, out, acc)
                buf[:, :, :stop - start] = out
                accepted[start:stop] = acc[start:stop]
            else:
                kernel(start, stop, *cols, self.lean_rate_term, self._prm, self.state, self.aux, buf, accepted)
            if on_chunk is not None:
                on_chunk(start, stop, buf[:, :, :stop - start].transpose(2, 1, 0), accepted[start:stop])
        if kernel is None:
            self.state[:] = state
            self.aux[:] = aux
        return accepted

