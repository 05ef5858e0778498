"""Accuracy of an estimate against a reference: RMSE, maximum error and ESR (docs/errata.md).

ESR = sum((phi - phi_hat)^2) / sum(phi^2), in percent. Angles in degrees here.
Accumulated as sums (``AccuracySums``), so a replay of any length compares against its truth
in constant memory; the truth CSV is read row by row and matched in time order (``TimeMatcher``).
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Accuracy:
    rmse_deg: float
    max_abs_deg: float
    esr_pct: float
    n: int


def _from_sums(n: int, sum_err2: float, sum_ref2: float, max_abs: float) -> Accuracy:
    """The one definition of RMSE, max |error| and ESR, from the sums of a sample."""
    if n == 0:
        return Accuracy(math.nan, math.nan, math.nan, 0)
    esr = 100.0 * sum_err2 / sum_ref2 if sum_ref2 > 0 else math.nan
    return Accuracy(math.sqrt(sum_err2 / n), max_abs, esr, n)


def accuracy(estimate_deg: np.ndarray, truth_deg: np.ndarray) -> Accuracy:
    """RMSE, max |error| and ESR of an estimate (degrees) against the truth (degrees)."""
    est = np.asarray(estimate_deg, dtype=float)
    ref = np.asarray(truth_deg, dtype=float)
    ok = np.isfinite(est) & np.isfinite(ref)
    err = est[ok] - ref[ok]
    if err.size == 0:
        return _from_sums(0, 0.0, 0.0, 0.0)
    return _from_sums(int(err.size), float(np.sum(err**2)), float(np.sum(ref[ok] ** 2)), float(np.max(np.abs(err))))


class AccuracySums:
    """``accuracy`` accumulated one pair at a time (degrees): constant memory for any length."""

    __slots__ = ("n", "sum_err2", "sum_ref2", "max_abs")

    def __init__(self) -> None:
        self.n, self.sum_err2, self.sum_ref2, self.max_abs = 0, 0.0, 0.0, 0.0

    def add(self, estimate_deg: float, truth_deg: float) -> None:
        err = estimate_deg - truth_deg
        if not (math.isfinite(err) and math.isfinite(truth_deg)):
            return
        self.n += 1
        self.sum_err2 += err * err
        self.sum_ref2 += truth_deg * truth_deg
        if abs(err) > self.max_abs:
            self.max_abs = abs(err)

    def result(self) -> Accuracy:
        return _from_sums(self.n, self.sum_err2, self.sum_ref2, self.max_abs)


MAX_CSV_LINE = 4096  # characters: a truth row is ~100; /dev/zero or a file without newlines is refused


def _bounded_lines(f, path: Path) -> Iterator[str]:
    """The lines of ``f``, each at most MAX_CSV_LINE characters (else ValueError naming the line)."""
    for number in itertools.count(1):
        line = f.readline(MAX_CSV_LINE + 1)
        if not line:
            return
        if len(line) > MAX_CSV_LINE:
            raise ValueError(f"{path}:{number}: a line longer than {MAX_CSV_LINE} characters: not a CSV of numbers")
        yield line


def iter_csv_rows(path: str | Path, required: tuple[str, ...]) -> tuple[list[str], Iterator[tuple[int, list[float]]]]:
    """(header, rows as (line number, floats)) of a numeric CSV; ValueError naming file, line and column.

    The header is checked at once (missing columns); the rows are read lazily, one at a time.
    """
    path = Path(path)
    f = open(path, newline="", encoding="utf-8-sig", errors="replace")  # noqa: SIM115 - read lazily, closed below
    reader = csv.reader(_bounded_lines(f, path))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        f.close()
        raise ValueError(f"{path}: empty file") from None
    except (ValueError, csv.Error) as exc:
        f.close()
        raise ValueError(str(exc) if str(exc).startswith(str(path)) else f"{path}:1: {exc}") from None
    missing = [c for c in required if c not in header]
    if missing:
        f.close()
        has = ", ".join(h.encode("unicode_escape").decode("ascii") for h in header)  # one printable line
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (has: {has[:200]})")

    def rows() -> Iterator[tuple[int, list[float]]]:
        with f:
            for number, row in enumerate(_rows_or_error(reader, path), 2):
                if not row:
                    continue
                if len(row) != len(header):
                    raise ValueError(f"{path}:{number}: {len(row)} fields, expected {len(header)}")
                try:
                    yield number, [float(v) for v in row]
                except ValueError as exc:
                    raise ValueError(f"{path}:{number}: not a number: {exc}") from None

    return header, rows()


def _rows_or_error(reader, path: Path) -> Iterator[list[str]]:
    """csv.reader's rows, its errors (a NUL byte, a field past csv's size limit) as ValueError naming the file."""
    try:
        yield from reader
    except csv.Error as exc:
        raise ValueError(f"{path}:{reader.line_num}: not a CSV row: {exc}") from None


def load_csv_columns(path: str | Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV with a header row; ValueError naming the file, line and column."""
    header, rows = iter_csv_rows(path, required)
    data = np.array([values for _, values in rows], dtype=float).reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def match_times(t_est: np.ndarray, t_ref: np.ndarray, tolerance_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_ref) of samples whose times agree within tolerance_s (none with an empty reference)."""
    t_ref = np.asarray(t_ref, dtype=float)
    if t_ref.size == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    order = np.argsort(t_ref)
    sorted_ref = t_ref[order]
    pos = np.clip(np.searchsorted(sorted_ref, t_est), 1, max(len(sorted_ref) - 1, 1))
    left = sorted_ref[pos - 1]
    right = sorted_ref[np.minimum(pos, len(sorted_ref) - 1)]
    use_left = np.abs(t_est - left) <= np.abs(t_est - right)
    nearest = np.where(use_left, pos - 1, pos)
    ok = np.abs(sorted_ref[nearest] - t_est) <= tolerance_s
    return np.nonzero(ok)[0], order[nearest[ok]]


class TimeMatcher:
    """The reference row nearest in time to each estimate, within tolerance_s, merging two sorted streams.

    Estimates come in increasing time; ``rows`` yields (line number, values) with the time in
    column ``t_index``, in increasing time (else ValueError naming the line). Holds two rows.
    Same pairs as ``match_times`` for increasing estimate times (ties go to the earlier row).
    """

    def __init__(self, path: str | Path, rows: Iterator[tuple[int, list[float]]], t_index: int,
                 tolerance_s: float = 1e-3) -> None:
        self.path, self.rows, self.t_index, self.tolerance_s = path, rows, t_index, tolerance_s
        self.prev: list[float] | None = None
        self.next: list[float] | None = self._read(None)

    def _read(self, after: list[float] | None) -> list[float] | None:
        item = next(self.rows, None)
        if item is None:
            return None
        number, values = item
        if after is not None and values[self.t_index] < after[self.t_index]:
            raise ValueError(f"{self.path}:{number}: time {values[self.t_index]} before the previous row's: "
                             "the truth must be in time order")
        return values

    def match(self, t: float) -> list[float] | None:
        """The row nearest to t within the tolerance, or None."""
        ti = self.t_index
        while self.next is not None and self.next[ti] < t:
            self.prev = self.next
            self.next = self._read(self.prev)
        best = self.prev
        if self.next is not None and (best is None or self.next[ti] - t < t - best[ti]):
            best = self.next
        if best is None or abs(best[ti] - t) > self.tolerance_s:
            return None
        return best
