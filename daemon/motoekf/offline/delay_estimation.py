"""Best-fit time lag between an estimate and a reference (the IMU delay for ``motoekf tune``).

The estimate lags the reference by tau when estimate(t + tau) ~ reference(t). For each tau of a
grid (0 .. max_lag_s in step_s) the estimate is interpolated linearly at t_ref + tau and the mean
squared error against the reference is taken over the same samples for every tau (those where
the shifted estimate exists for the whole grid); the grid minimum is refined by a parabola
through it and its two neighbours. A minimum on the edge of the grid is reported as it is, with
``on_edge`` set. Several runs pool their squared errors (one MSE over all their samples).
Units: t in s; the estimate and the reference in any one unit (rad), the RMSEs in that unit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_MAX_LAG_S = 0.15
DEFAULT_LAG_STEP_S = 0.0025


@dataclass(frozen=True)
class LagFit:
    """The best-fit lag (s) and the RMSE of the estimate against the reference without / with it."""

    lag_s: float
    rmse_at_0: float
    rmse_at_lag: float
    on_edge: bool  # the grid minimum is its first or last point (no refinement)
    n_samples: int  # reference samples in the MSE


Segment = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # t, estimate, t_ref, reference


def shifted(t: np.ndarray, estimate: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """The estimate interpolated linearly at t_query (t increasing); NaN outside t or next to a NaN."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(estimate, dtype=float)
    tq = np.asarray(t_query, dtype=float)
    out = np.full(tq.shape, math.nan)
    if len(t) < 2:
        return out
    i = np.searchsorted(t, tq, side="right") - 1
    inside = (i >= 0) & (i < len(t) - 1)
    inside |= tq == t[-1]
    i = np.clip(i, 0, len(t) - 2)
    t0, t1 = t[i], t[i + 1]
    dt = t1 - t0
    w = np.where(dt > 0, (tq - t0) / np.where(dt > 0, dt, 1.0), 0.0)
    value = x[i] + w * (x[i + 1] - x[i])
    value = np.where(w == 0.0, x[i], value)  # exactly on a sample: that sample (a NaN next to it is no matter)
    value = np.where(w == 1.0, x[i + 1], value)
    out[inside] = value[inside]
    return out


def _check(segment: Segment) -> Segment:
    t, est, t_ref, ref = (np.asarray(a, dtype=float) for a in segment)
    if t.shape != est.shape or t_ref.shape != ref.shape or t.ndim != 1 or t_ref.ndim != 1:
        raise ValueError("t/estimate and t_ref/reference must be 1-D arrays of equal length")
    if len(t) > 1 and not np.all(np.diff(t) >= 0):
        raise ValueError("estimate times must be non-decreasing")
    return t, est, t_ref, ref


def _lag_grid(max_lag_s: float, step_s: float) -> np.ndarray:
    if not (math.isfinite(max_lag_s) and math.isfinite(step_s) and step_s > 0 and max_lag_s >= step_s):
        raise ValueError(f"lag grid needs 0 < step_s <= max_lag_s, got step {step_s!r}, max {max_lag_s!r}")
    n = int(round(max_lag_s / step_s))
    return np.arange(n + 1) * step_s


def pooled_best_fit_lag(segments: Sequence[Segment], max_lag_s: float = DEFAULT_MAX_LAG_S,
                        step_s: float = DEFAULT_LAG_STEP_S) -> LagFit:
    """Best-fit lag (s) of the estimates behind the references, one MSE pooled over all segments."""
    lags = _lag_grid(max_lag_s, step_s)
    segs = [_check(s) for s in segments]
    masks = []
    for t, est, t_ref, ref in segs:
        ok = np.isfinite(ref)
        for lag in lags:  # the same samples for every lag: the shifted estimate exists at each
            ok &= np.isfinite(shifted(t, est, t_ref + lag))
        masks.append(ok)
    n = int(sum(int(m.sum()) for m in masks))
    if n == 0:
        raise ValueError("no reference sample where the estimate exists over the whole lag grid")

    def mse(lag: float) -> float:
        sse = 0.0
        for (t, est, t_ref, ref), ok in zip(segs, masks, strict=True):
            err = shifted(t, est, t_ref[ok] + lag) - ref[ok]
            sse += float(np.dot(err, err))
        return sse / n

    curve = np.array([mse(lag) for lag in lags])
    k = int(np.argmin(curve))
    on_edge = k in (0, len(lags) - 1)
    lag = float(lags[k])
    best = float(curve[k])
    if not on_edge:
        a, b, c = curve[k - 1], curve[k], curve[k + 1]
        den = a - 2.0 * b + c
        if den > 0:
            lag += float(0.5 * (a - c) / den * step_s)  # vertex of the parabola through the three points
            best = mse(lag)
    return LagFit(lag, math.sqrt(float(curve[0])), math.sqrt(best), on_edge, n)


def best_fit_lag(t: np.ndarray, estimate: np.ndarray, t_ref: np.ndarray, reference: np.ndarray,
                 max_lag_s: float = DEFAULT_MAX_LAG_S, step_s: float = DEFAULT_LAG_STEP_S) -> LagFit:
    """Best-fit lag tau (s) minimising mean (estimate(t_ref + tau) - reference)^2 over tau in [0, max_lag_s]."""
    return pooled_best_fit_lag([(t, estimate, t_ref, reference)], max_lag_s, step_s)
