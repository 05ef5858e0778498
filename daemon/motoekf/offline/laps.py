"""Laps of a closed track, found from the estimated heading and the distance ridden (``motoekf report``).

The heading is the integral of the yaw rate psi_dot (rad/s) of eq. (5) from the log's body rates and the
estimated roll and pitch, the distance the integral of the estimated speed (m). A lap closes when the heading
has turned by a further full +-2 pi (in the sense of the first turn; counted from the middle of the tightest
corner, so that a heading drift moves the lap line little), its length is within ``tol`` of the
first full lap's and the integrated position has come back near the lap's start (within ``closure`` of the
lap's length). A closed track needs two such laps; a ride that never completes them (an open road, a town, a
road that turns 2 pi without coming back) has none. The out-lap, from the log's start to the first passage of
the lap line, is lap 1.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..estimation.attitude_ekf import euler_rates

TWO_PI = 2.0 * math.pi


class Track(NamedTuple):
    """Per sample: heading psi (rad, unwrapped), distance (m), position x, y (m) from the start."""

    psi: np.ndarray
    dist: np.ndarray
    x: np.ndarray
    y: np.ndarray


def _cumtrapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Running trapezoid integral of y over t, 0 at the first sample."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def yaw_rate(est: dict[str, np.ndarray], gyro_t: np.ndarray, gyro: np.ndarray, min_speed_mps: float = 0.5
             ) -> np.ndarray:
    """psi_dot (rad/s) at the estimate times, eq. (5) (``euler_rates``, the filters' own): the body
    rates (rad/s, interpolated onto est["t"]) less the filter's bias estimate (the smoothed one if present),
    phi and theta the estimated roll and pitch (the smoothed ones if present); 0 where no rate is known or the
    speed is below min_speed_mps (m/s: a bike at rest does not turn, its bias would)."""
    t = est["t"]
    if gyro_t.size < 2:
        return np.zeros_like(t)
    suffix = "_smooth" if "roll_smooth_deg" in est else ""
    phi = np.radians(np.clip(np.nan_to_num(est[f"roll{suffix}_deg"]), -80.0, 80.0))
    theta = np.radians(np.nan_to_num(est[f"pitch{suffix}_deg"]))
    w = [np.interp(t, gyro_t, gyro[:, i]) - np.radians(np.nan_to_num(est.get(f"bias_{a}{suffix}_dps", 0.0 * t)))
         for i, a in enumerate("xyz")]
    moving = (t >= gyro_t[0]) & (t <= gyro_t[-1]) & (np.nan_to_num(est["speed_mps"]) >= min_speed_mps)
    psi_dot = _PSI_DOT(phi, theta, w[0], w[1], w[2]) if t.size else np.zeros(0)
    return np.where(moving, psi_dot.astype(float), 0.0)


_PSI_DOT = np.vectorize(lambda phi, theta, wx, wy, wz: euler_rates(phi, theta, wx, wy, wz)[2], otypes=[float])


def dead_reckon(t: np.ndarray, psi_dot: np.ndarray, speed_mps: np.ndarray) -> Track:
    """Heading (rad, the integral of psi_dot in rad/s), distance (m, the integral of the speed in m/s) and
    position (m) over time t (s); a missing speed counts as 0."""
    v = np.nan_to_num(np.asarray(speed_mps, dtype=float))
    psi = _cumtrapz(np.nan_to_num(psi_dot), t)
    return Track(psi, _cumtrapz(v, t), _cumtrapz(v * np.cos(psi), t), _cumtrapz(v * np.sin(psi), t))


def _first_full_turn(psi: np.ndarray) -> int | None:
    """First index where the heading (rad) has turned by 2 pi either way since sample 0; None if never."""
    hits = np.nonzero(np.abs(psi - psi[0]) >= TWO_PI)[0]
    return int(hits[0]) if hits.size else None


def _first_at(turned: np.ndarray, start: int, level: float) -> int | None:
    """First index >= start where the heading turned (rad, in the track's sense) reaches level; None if never."""
    hits = np.nonzero(turned[start:] >= level)[0]
    return start + int(hits[0]) if hits.size else None


def sharp_level(turned: np.ndarray, dist: np.ndarray, end: int, bins: int = 72) -> float:
    """The heading (rad, 0 to 2 pi from the start, in the track's sense) passed in the fewest metres over the
    first full turn (samples 0 to end): the middle of the tightest corner, where a lap line crossed by heading
    is least moved by a heading drift (on a straight it would slide along it)."""
    h = np.mod(turned[1:end + 1], TWO_PI)
    metres, edges = np.histogram(h, bins=bins, range=(0.0, TWO_PI), weights=np.diff(dist[:end + 1]))
    metres = np.where(metres > 0, metres, np.inf)
    k = int(np.argmin(metres))
    return 0.5 * float(edges[k] + edges[k + 1])


def _closed(track: Track, i: int, j: int, length_m: float, closure: float) -> bool:
    """True if the position at j is within closure * length_m of the position at i."""
    return math.hypot(track.x[j] - track.x[i], track.y[j] - track.y[i]) <= closure * length_m


def turn_ends(track: Track) -> list[int]:
    """Indices where the heading passes a lap line: the heading of the tightest corner of the first full 2 pi
    turn (``sharp_level``), then that plus each further 2 pi, all in the sense of the first turn."""
    first = _first_full_turn(track.psi)
    if first is None:
        return []
    turned = (track.psi - track.psi[0]) * math.copysign(1.0, track.psi[first] - track.psi[0])
    level = sharp_level(turned, track.dist, first)
    ends: list[int] = []
    while (end := _first_at(turned, ends[-1] if ends else 0, level + TWO_PI * len(ends))) is not None:
        ends.append(end)
    return ends


def split_laps(track: Track, tol: float = 0.10, closure: float = 0.15, min_lap_m: float = 200.0,
               min_laps: int = 2) -> list[tuple[int, int]]:
    """Laps as (first index, end index) pairs of the samples; [] unless at least min_laps full laps close.

    A lap ends each time the heading passes the lap line's heading plus a further 2 pi (``turn_ends``). The
    first full lap (between the first two passages) sets the lap length (>= min_lap_m); each next one is kept
    while its length is within tol of it and it closes in position (within closure of the length); the
    splitting stops at the first that does not. The out-lap (from the first sample to the first passage) leads
    the list when it is no longer than a lap (+ tol)."""
    ends = turn_ends(track)
    if len(ends) < 2:
        return []
    length = float(track.dist[ends[1]] - track.dist[ends[0]])
    if length < min_lap_m:
        return []
    laps: list[tuple[int, int]] = []
    for i, j in zip(ends, ends[1:], strict=False):
        lap_m = float(track.dist[j] - track.dist[i])
        if abs(lap_m - length) > tol * length or not _closed(track, i, j, length, closure):
            break
        laps.append((i, j))
    if len(laps) < min_laps:
        return []
    out_m = float(track.dist[ends[0]] - track.dist[0])
    return ([(0, ends[0])] if out_m <= (1.0 + tol) * length else []) + laps


def find_laps(est: dict[str, np.ndarray], gyro_track: np.ndarray) -> tuple[list[tuple[int, int]], Track]:
    """The laps of a replayed log (est: its estimate CSV's columns; gyro_track: (n, 4) rows of t in s and the
    body rates in rad/s the filter was given, the smoothed replay's) and the dead-reckoned track behind them."""
    ok = np.isfinite(gyro_track).all(axis=1)
    gyro_t, gyro = gyro_track[ok, 0], gyro_track[ok, 1:]
    track = dead_reckon(est["t"], yaw_rate(est, gyro_t, gyro), est["speed_mps"])
    return split_laps(track), track


def _lap_truth(t: np.ndarray, roll: np.ndarray, valid: np.ndarray, truth: dict[str, np.ndarray]) -> list[str]:
    """Roll RMSE (deg), max |roll error| (deg) and seconds valid with |roll error| > 5 deg of one lap's samples
    against the truth (matched in time within 1 ms); dashes where no sample matches."""
    from .accuracy import match_times

    i_est, i_ref = match_times(t, truth["t"])
    if i_est.size == 0:
        return ["-", "-", "-"]
    err = roll[i_est] - truth["roll_deg"][i_ref]
    dt = np.diff(t, append=t[-1]) if t.size > 1 else np.zeros(1)
    wrong = float(np.sum(dt[i_est][valid[i_est] & (np.abs(err) > 5.0)]))
    return [f"{math.sqrt(float(np.mean(err ** 2))):.3f}", f"{float(np.max(np.abs(err))):.3f}", f"{wrong:.2f}"]


def lap_rows(est: dict[str, np.ndarray], laps: list[tuple[int, int]], valid: np.ndarray, track: Track,
             truth: dict[str, np.ndarray] | None = None) -> list[list[str]]:
    """One row per lap: number, start (s from the first estimate), duration (s), distance (m), max |roll| (deg),
    valid share (%), and with a truth roll RMSE, max |roll error| (deg), seconds valid while |roll error| > 5."""
    t, roll = est["t"], est["roll_deg"]
    rows: list[list[str]] = []
    for n, (i, j) in enumerate(laps, 1):
        sl = slice(i, j)
        row = [str(n), f"{t[i] - t[0]:.1f}", f"{t[j] - t[i]:.2f}", f"{track.dist[j] - track.dist[i]:.0f}",
               f"{float(np.nanmax(np.abs(roll[sl]))):.1f}", f"{100.0 * float(np.mean(valid[sl])):.1f}"]
        if truth is not None:
            row += _lap_truth(t[sl], roll[sl], valid[sl], truth)
        rows.append(row)
    return rows


LAP_HEADER = ("lap", "start [s]", "duration [s]", "distance [m]", "max |roll| [deg]", "valid [%]")
LAP_TRUTH_HEADER = ("roll RMSE [deg]", "max |roll error| [deg]", "valid while |roll error| > 5 deg [s]")
NO_LAPS = "no laps detected (not a closed track)"


def lap_table_html(rows: list[list[str]], with_truth: bool) -> str:
    """The per-lap table as HTML (or the no-laps sentence when rows is empty)."""
    import html

    if not rows:
        return f"<p class='laps'>{NO_LAPS}</p>"
    header = LAP_HEADER + (LAP_TRUTH_HEADER if with_truth else ())
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table class='laps'><tr>{head}</tr>{body}</table>"
