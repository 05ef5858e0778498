"""Frequency-separation roll baseline (Boniolo, Savaresi & Tanelli 2009), reconstructed.

The comparison method of the paper's Fig. 8, as ERRATA.md reconstructs it: the
high-frequency roll comes from integrating the body roll rate, the low-frequency
roll from the kinematic steady-turn relation sin(phi_lf) = -V wz / g, and the two
are blended by first-order complementary filters with one crossover frequency:

    phi = HP(integral of wx) + LP(phi_lf),  HP = s tau / (1 + s tau), LP = 1 / (1 + s tau)

discretised as phi_k = a (phi_{k-1} + wx Ts) + (1 - a) phi_lf,k with a = tau / (tau + Ts).
Units: rad, rad/s, m/s, s.
"""

from __future__ import annotations

import math

from .attitude_ekf import STANDARD_GRAVITY

DEFAULT_CROSSOVER_HZ = 0.02


def kinematic_roll(speed: float, yaw_rate: float, gravity: float = STANDARD_GRAVITY) -> float:
    """Steady-turn roll (rad) from V (m/s) and body yaw rate wz (rad/s): asin(clip(-V wz / g))."""
    s = -speed * yaw_rate / gravity
    return math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))


class FrequencySeparationRoll:
    """Complementary roll estimator with a configurable crossover frequency (Hz)."""

    def __init__(
        self,
        crossover_hz: float = DEFAULT_CROSSOVER_HZ,
        gravity: float = STANDARD_GRAVITY,
        max_gap_s: float = 0.1,
    ) -> None:
        if not (math.isfinite(crossover_hz) and crossover_hz > 0.0):
            raise ValueError(f"crossover_hz must be a positive finite number, got {crossover_hz!r}")
        self.crossover_hz = crossover_hz
        self.tau = 1.0 / (2.0 * math.pi * crossover_hz)
        self.gravity = gravity
        self.max_gap_s = max_gap_s
        self.roll = 0.0
        self._prev_t: float | None = None
        self._prev_wx = 0.0

    def reset(self) -> None:
        self.roll = 0.0
        self._prev_t = None

    def step(self, t: float, wx: float, wz: float, speed: float) -> float:
        """Advance to time t (s) with roll rate wx, yaw rate wz (rad/s) and V (m/s); returns roll (rad)."""
        lf = kinematic_roll(speed, wz, self.gravity)
        prev_t = self._prev_t
        if prev_t is None or not (0.0 < t - prev_t <= self.max_gap_s):
            self.roll = lf  # start (or restart after a gap) from the kinematic roll
        else:
            ts = t - prev_t
            a = self.tau / (self.tau + ts)
            self.roll = a * (self.roll + self._prev_wx * ts) + (1.0 - a) * lf
        self._prev_t = t
        self._prev_wx = wx
        return self.roll
