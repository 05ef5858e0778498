"""A fixed-interval Rauch-Tung-Striebel smoother over the default filter's forward pass (``replay --smooth``).

The forward pass is replay's own: the pipeline steps the default filter (estimation/attitude_bias_ekf_step.py)
as always, and ``ForwardRecorder`` looks at its state before and after each step. Per estimator step it
records one row (RECORD_WIDTH float64, ``RECORD_BYTES`` bytes) into a temporary file, in blocks:

    kind, t (s), status, x_post (5), P_post (15, upper triangle), x_prior (5), P_prior (15), F (8), raw gyro (3)

x_post / P_post: the filter's state after the step (a standstill anchor at the next step, a measurement of the
bias states at this time, is folded into it); x_prior / P_prior: the prediction the update started from,
recomputed by running the same ``filter_step`` with ``measure=False`` on a copy of the state before the step (plus
the covariance the update opened, when it did); F: the transition's attitude rows, as ``predict_step`` returned
them (aux A_F*). No formula of the filter is repeated here.

Kinds: START (an initialisation from the measurements: a new interval, the backward pass restarts there),
PREDICT (a prediction, with or without an update: gated axes and predict-only steps are the same to the
smoother), HOLD (the state did not move: a refused or skipped sample, a frozen stretch), NONE (no estimate).

``backward_pass`` reads the file in reverse, block by block (memory flat for a log of any length):
C_k = P_post(k) F(k+1)^T P_prior(k+1)^-1, x_s(k) = x_post(k) + C_k (x_s(k+1) - x_prior(k+1)),
P_s(k) = P_post(k) + C_k (P_s(k+1) - P_prior(k+1)) C_k^T. ``smoothed_rows`` turns the smoothed states into
replay's output quantities (roll and pitch predicted over the IMU delay with the step's rates, as the causal
output; stds with the unobservable accelerometer-bias floor) in degrees.

Units: rad, rad/s, s inside; the columns in deg, deg/s. Body x forward, y left, z up.
"""

from __future__ import annotations

import math
import os
import tempfile
from array import array
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..estimation import attitude_bias_ekf_step as step
from ..vector_layout import VectorLayout

KIND_NONE, KIND_START, KIND_PREDICT, KIND_HOLD = 0.0, 1.0, 2.0, 3.0
# one step's record, for the backward pass
RECORD = VectorLayout("", "RECORD_WIDTH", "record", """
    i_kind          count   KIND_*: what the step did
    i_t             s       its time
    i_status        count   its status bits
    x_post[5]       -       the default filter's x after the step (attitude_bias_ekf_step.STATE)
    p_post[15]      -       ... and its covariance's upper triangle
    x_prior[5]      -       x predicted to this step, before the update
    p_prior[15]     -       ... and its covariance
    f_rows[8]       1       the prediction's transition, attitude rows (aux A_F*)
    gyro[3]         rad/s   the raw rates of the step
""")
# generated from RECORD by `python -m motoekf.vector_layout --write`: edit RECORD, not these lines
(I_KIND, I_T, I_STATUS) = range(3)
X_POST = 3  # [5]
P_POST = 8  # [15]
X_PRIOR = 23  # [5]
P_PRIOR = 28  # [15]
F_ROWS = 43  # [8]
GYRO = 51  # [3]
RECORD_WIDTH = 54
# end of generated RECORD
RECORD.verify(globals())
RECORD_BYTES = RECORD_WIDTH * 8
BLOCK_ROWS = 8192  # records per block written or read (3.5 MB)
F_SLOTS = (step.A_F01, step.A_F10, step.A_F11, step.A_F02, step.A_F04, step.A_F12, step.A_F13, step.A_F14)
_TRIU = np.triu_indices(5)
_DEG = 180.0 / math.pi
SMOOTH_COLUMNS = ("roll_smooth_deg", "pitch_smooth_deg", "roll_smooth_std_deg", "pitch_smooth_std_deg",
                  "bias_x_smooth_dps", "bias_y_smooth_dps", "bias_z_smooth_dps")
SMOOTH_HEADER = "," + ",".join(SMOOTH_COLUMNS)
SMOOTH_FORMAT = ",%.6f,%.6f,%.6f,%.6f,%.5f,%.5f,%.5f"


class RecordSpill:
    """Records appended in blocks to a temporary file, read back by block in any order (explicit reads, no map:
    the pages read do not stay in the process)."""

    def __init__(self, directory: str | Path | None = None, width: int = RECORD_WIDTH) -> None:
        self.width = width
        fd, name = tempfile.mkstemp(prefix="motoekf_smooth_", suffix=".bin", dir=directory)
        self.path = Path(name)
        self.file: BinaryIO = os.fdopen(fd, "w+b")
        self.block = np.empty((BLOCK_ROWS, width))
        self.fill = 0
        self.rows = 0

    def append(self, row: np.ndarray | list[float]) -> None:
        self.block[self.fill] = row
        self.fill += 1
        self.rows += 1
        if self.fill == BLOCK_ROWS:
            self.flush()

    def flush(self) -> None:
        if self.fill:
            self.file.seek(0, os.SEEK_END)
            self.file.write(self.block[:self.fill].tobytes())
            self.fill = 0

    def read(self, lo: int, hi: int) -> np.ndarray:
        """Rows [lo, hi) as an array (hi - lo, width)."""
        self.flush()
        self.file.seek(lo * self.width * 8)
        return np.fromfile(self.file, dtype=np.float64, count=(hi - lo) * self.width).reshape(-1, self.width)

    def write_at(self, lo: int, rows: np.ndarray) -> None:
        """Rows from index lo on (a file filled in any order; a hole reads as zeros)."""
        self.file.seek(lo * self.width * 8)
        self.file.write(np.ascontiguousarray(rows, dtype=np.float64).tobytes())

    def blocks_reversed(self) -> Iterator[tuple[int, np.ndarray]]:
        """(lo, rows) from the last block to the first."""
        hi = self.rows
        while hi > 0:
            lo = max(0, hi - BLOCK_ROWS)
            yield lo, self.read(lo, hi)
            hi = lo

    def close(self) -> None:
        self.file.close()
        self.path.unlink(missing_ok=True)


def unpack_covariance(tri: np.ndarray) -> np.ndarray:
    """(n, 15) upper triangles, row by row (the step's P00 P01 .. P44) -> (n, 5, 5) symmetric."""
    p = np.zeros((tri.shape[0], 5, 5))
    p[:, _TRIU[0], _TRIU[1]] = tri
    p[:, _TRIU[1], _TRIU[0]] = tri
    return p


def transition_matrices(f: np.ndarray) -> np.ndarray:
    """(n, 8) F attitude rows (a01, a10, a11, b02, b04, b12, b13, b14; predict_step) -> (n, 5, 5) F."""
    n = f.shape[0]
    m = np.broadcast_to(np.eye(5), (n, 5, 5)).copy()
    m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = f[:, 0], f[:, 1], f[:, 2]
    m[:, 0, 2], m[:, 0, 4] = f[:, 3], f[:, 4]
    m[:, 1, 2], m[:, 1, 3], m[:, 1, 4] = f[:, 5], f[:, 6], f[:, 7]
    return m


def smoother_gains(post: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """C_k = P_post(k) F(k+1)^T P_prior(k+1)^-1 for row pairs (post[i], nxt[i]) of records: (n, 5, 5)."""
    pf = unpack_covariance(post[:, P_POST:P_POST + 15])
    pp = unpack_covariance(nxt[:, P_PRIOR:P_PRIOR + 15])
    f = transition_matrices(nxt[:, F_ROWS:F_ROWS + 8])
    gains = np.zeros_like(pf)
    use = nxt[:, I_KIND] == KIND_PREDICT
    if use.any():  # C^T = P_prior^-1 F P_post (P symmetric)
        gains[use] = np.transpose(np.linalg.solve(pp[use], f[use] @ pf[use]), (0, 2, 1))
    return gains


class _Backward:
    """The backward recursion's carry: record k+1 and its smoothed state (None: no estimate)."""

    def __init__(self) -> None:
        self.next_row: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self.p: np.ndarray | None = None

    def step(self, row: np.ndarray, gain: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The smoothed (x, P) of record ``row`` given the carry (record k+1), which it becomes."""
        kind = row[I_KIND]
        nxt, xn, pn = self.next_row, self.x, self.p
        if kind == KIND_NONE:
            x = p = None
        elif nxt is None or xn is None or nxt[I_KIND] in (KIND_START, KIND_NONE):
            x = row[X_POST:X_POST + 5].copy()
            p = unpack_covariance(row[None, P_POST:P_POST + 15])[0]
        elif nxt[I_KIND] == KIND_HOLD:
            x, p = xn, pn
        else:
            pp = unpack_covariance(nxt[None, P_PRIOR:P_PRIOR + 15])[0]
            x = row[X_POST:X_POST + 5] + gain @ (xn - nxt[X_PRIOR:X_PRIOR + 5])
            p = unpack_covariance(row[None, P_POST:P_POST + 15])[0] + gain @ (pn - pp) @ gain.T
        self.next_row, self.x, self.p = row, x, p
        return x, p


_NO_GAIN = np.zeros((5, 5))


def backward_pass(spill: RecordSpill, on_block: Callable[[int, np.ndarray, np.ndarray], None]) -> None:
    """The RTS recursion over every interval of the recorded forward pass, from the last record to the first.

    ``on_block(lo, x, P)``: the smoothed states (n, 5) and covariances (n, 5, 5) of records [lo, lo + n), NaN
    where there is no estimate; called for blocks from the end.
    """
    carry = _Backward()
    for lo, rows in spill.blocks_reversed():
        n = rows.shape[0]
        following = rows[1:] if carry.next_row is None else np.vstack([rows[1:], carry.next_row[None]])
        gains = smoother_gains(rows[:following.shape[0]], following)
        xs, ps = np.full((n, 5), math.nan), np.full((n, 5, 5), math.nan)
        for i in range(n - 1, -1, -1):
            x, p = carry.step(rows[i], gains[i] if i < gains.shape[0] else _NO_GAIN)
            if x is not None:
                xs[i], ps[i] = x, p
        on_block(lo, xs, ps)


def smoothed_columns(rows: np.ndarray, xs: np.ndarray, ps: np.ndarray, lead_s: float, floor2: float) -> np.ndarray:
    """The SMOOTH_COLUMNS (deg, deg/s) of records ``rows`` from their smoothed states: roll and pitch predicted
    over lead_s (s) with the step's raw rates (``output_step``, as the causal output), stds with the floor
    (rad^2) of the unobservable accelerometer bias."""
    out = np.full((rows.shape[0], len(SMOOTH_COLUMNS)), math.nan)
    for i in range(rows.shape[0]):
        x = xs[i]
        if not math.isfinite(x[0]):
            continue
        g = rows[i, GYRO:GYRO + 3]
        roll, pitch = step.output_step(x.tolist(), float(g[0]), float(g[1]), float(g[2]), lead_s)
        out[i, 0], out[i, 1] = roll * _DEG, pitch * _DEG
    ok = np.isfinite(xs[:, 0])
    out[ok, 2] = np.sqrt(ps[ok, 0, 0] + floor2) * _DEG
    out[ok, 3] = np.sqrt(ps[ok, 1, 1] + floor2) * _DEG
    out[ok, 4:7] = xs[ok, 2:5] * _DEG
    return out


class ForwardRecorder:
    """Spills the default filter's forward pass in a pipeline, one record per estimator result.

    ``attach(pipeline)`` sets its ``bias_ekf_inputs`` hook (called after each step the filter was given); call
    ``result(r)`` with every result in order. The record of a step stays pending until the next one, which may
    fold a standstill anchor into its posterior.
    """

    def __init__(self, directory: str | Path | None = None) -> None:
        self.spill = RecordSpill(directory)
        self.filter = None
        self.prm: list[float] = []
        self._before_s: list[float] = []
        self._before_aux: list[float] = []
        self._fed: list[float] | None = None
        self._pending: list[float] | None = None
        self._gyro = [0.0, 0.0, 0.0]
        self.gyro_track = array("d")  # t (s), gx, gy, gz (rad/s) of every step the filter was given, flat
        self.counts = {"start": 0, "predict": 0, "hold": 0, "none": 0, "opened": 0, "anchors": 0}

    def attach(self, pipeline) -> None:
        self.filter = pipeline.bias_ekf
        self.prm = list(self.filter.prm)
        self._snapshot()
        pipeline.bias_ekf_inputs = self._on_step

    def _snapshot(self) -> None:
        self._before_s, self._before_aux = list(self.filter.s), list(self.filter.aux)

    def _on_step(self, t, gyro, accel, _v_wheel, _vdot_wheel, _ratio, _measure, anchor) -> None:
        """The bias filter's hook: classify the step just made and build its record."""
        s, aux, before, before_aux = self.filter.s, self.filter.aux, self._before_s, self._before_aux
        self.gyro_track.extend((t, gyro[0], gyro[1], gyro[2]))
        if anchor is not None:  # the anchor, a measurement at the previous time, goes into the pending posterior
            step.anchor_step(before, float(anchor[0]), float(anchor[1]), float(anchor[2]), self.prm[step.K_ANCHOR_VAR])
            if self._pending is not None:
                self._pending[X_POST:X_POST + 20] = before[:20]
            self.counts["anchors"] += 1
        rec = [0.0] * RECORD_WIDTH
        rec[I_T] = t
        rec[X_POST:X_POST + 20] = s[:20]
        if aux[step.A_HAS_PREV] == 0.0:
            rec[I_KIND] = KIND_NONE
        elif aux[step.A_REJECTED] != before_aux[step.A_REJECTED]:
            rec[I_KIND] = KIND_HOLD
        elif aux[step.A_START] == t:
            rec[I_KIND] = KIND_START
        else:
            rec[I_KIND] = KIND_PREDICT
            self._prior(rec, t, gyro, accel)
            self._gyro = [float(g) for g in gyro]
        if rec[I_KIND] == KIND_START:
            self._gyro = [float(g) for g in gyro]
        self._fed = rec

    def _prior(self, rec: list[float], t: float, gyro, accel) -> None:
        """The step's prediction, by the same filter_step on a copy of the state before it, predict only."""
        s1, aux1 = list(self._before_s), list(self._before_aux)
        step.filter_step(s1, aux1, self.prm, t, float(gyro[0]), float(gyro[1]), float(gyro[2]), float(accel[0]),
                         float(accel[1]), float(accel[2]), 0.0, 0.0, False, 0.0)
        if self.filter.aux[step.A_OPENED] != 0.0:  # the update opened the attitude covariance first
            s1[step.P00] += self.prm[step.K_ROLL_VAR0]
            s1[step.P11] += self.prm[step.K_PITCH_VAR0]
            self.counts["opened"] += 1
        rec[X_PRIOR:X_PRIOR + 20] = s1[:20]
        rec[F_ROWS:F_ROWS + 8] = [aux1[i] for i in F_SLOTS]

    def result(self, r) -> None:
        """The pipeline's result of this step (every one, fed to the filter or not)."""
        rec = self._fed
        if rec is None:  # the filter was not stepped: its state holds (or there is none)
            rec = [0.0] * RECORD_WIDTH
            rec[I_T] = r.t
            rec[X_POST:X_POST + 20] = self.filter.s[:20]
            rec[I_KIND] = KIND_NONE if self.filter.aux[step.A_HAS_PREV] == 0.0 else KIND_HOLD
        rec[I_STATUS] = float(r.status)
        rec[GYRO:GYRO + 3] = self._gyro
        self.counts[("none", "start", "predict", "hold")[int(rec[I_KIND])]] += 1
        self._fed = None
        if self._pending is not None:
            self.spill.append(self._pending)
        self._pending = rec
        self._snapshot()

    def finish(self) -> RecordSpill:
        """The spill with every record written."""
        if self._pending is not None:
            self.spill.append(self._pending)
            self._pending = None
        self.spill.flush()
        return self.spill


def smooth(spill: RecordSpill, lead_s: float, floor2: float, directory: str | Path | None = None) -> RecordSpill:
    """The smoothed columns of every record, in a spill of (t, status, SMOOTH_COLUMNS) rows in record order."""
    out = RecordSpill(directory, width=2 + len(SMOOTH_COLUMNS))
    out.rows = spill.rows

    def write(lo: int, xs: np.ndarray, ps: np.ndarray) -> None:
        rows = spill.read(lo, lo + xs.shape[0])
        cols = smoothed_columns(rows, xs, ps, lead_s, floor2)
        out.write_at(lo, np.column_stack([rows[:, I_T], rows[:, I_STATUS], cols]))

    backward_pass(spill, write)
    return out


def smoothed_lines(forward_csv: Path, smoothed: RecordSpill) -> Iterator[tuple[str, np.ndarray]]:
    """(the forward CSV's row with the smoothed columns appended, its smoothed row (t, status, columns)) in order;
    the forward text is the plain replay's, byte for byte."""
    with open(forward_csv, encoding="utf-8", newline="\n") as f:
        f.readline()  # the header
        lo = 0
        while lo < smoothed.rows:
            block = smoothed.read(lo, min(smoothed.rows, lo + BLOCK_ROWS))
            for row in block:
                line = f.readline()
                yield line[:-1] + SMOOTH_FORMAT % tuple(row[2:]) + "\n", row
            lo += block.shape[0]
