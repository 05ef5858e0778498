"""Accuracy of an estimate against a reference: RMSE, maximum error and ESR (ERRATA.md).

ESR = sum((phi - phi_hat)^2) / sum(phi^2), in percent. Angles in degrees here.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Accuracy:
    rmse_deg: float
    max_abs_deg: float
    esr_pct: float
    n: int


def accuracy(estimate_deg: np.ndarray, truth_deg: np.ndarray) -> Accuracy:
    """RMSE, max |error| and ESR of an estimate (degrees) against the truth (degrees)."""
    est = np.asarray(estimate_deg, dtype=float)
    ref = np.asarray(truth_deg, dtype=float)
    ok = np.isfinite(est) & np.isfinite(ref)
    err = est[ok] - ref[ok]
    if err.size == 0:
        return Accuracy(math.nan, math.nan, math.nan, 0)
    energy = float(np.sum(ref[ok] ** 2))
    esr = 100.0 * float(np.sum(err**2)) / energy if energy > 0 else math.nan
    return Accuracy(float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err))), esr, int(err.size))


def load_csv_columns(path: str | Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV with a header row; ValueError naming the file, line and column."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path}: empty file") from None
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (has: {', '.join(header)})")
        rows = []
        for number, row in enumerate(reader, 2):
            if not row:
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}:{number}: {len(row)} fields, expected {len(header)}")
            try:
                rows.append([float(v) for v in row])
            except ValueError as exc:
                raise ValueError(f"{path}:{number}: not a number: {exc}") from None
    data = np.array(rows, dtype=float).reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def match_times(t_est: np.ndarray, t_ref: np.ndarray, tolerance_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_ref) of samples whose times agree within tolerance_s."""
    t_ref = np.asarray(t_ref, dtype=float)
    order = np.argsort(t_ref)
    sorted_ref = t_ref[order]
    pos = np.clip(np.searchsorted(sorted_ref, t_est), 1, max(len(sorted_ref) - 1, 1))
    left = sorted_ref[pos - 1]
    right = sorted_ref[np.minimum(pos, len(sorted_ref) - 1)]
    use_left = np.abs(t_est - left) <= np.abs(t_est - right)
    nearest = np.where(use_left, pos - 1, pos)
    ok = np.abs(sorted_ref[nearest] - t_est) <= tolerance_s
    return np.nonzero(ok)[0], order[nearest[ok]]
