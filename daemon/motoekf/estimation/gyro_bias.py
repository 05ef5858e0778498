"""Gyro bias from standstill: at rest the body rates are zero, so their mean is the bias.

The paper's EKF has no bias state; with the small process noise of its
experimental tuning (q = 1e-6) a gyro bias of a few tenths of a degree per second
integrates into degrees of roll and pitch error. motoekf therefore re-estimates
the bias of all three axes whenever the vehicle stands still (wheel standstill
flag) with small rates, and subtracts it before the estimators.

The edges of a standstill are left out: the suspension still pitches for a while
after the stop (``lead_s``), and the wheel standstill flag only clears at the
first tooth edge after the launch, when the bike has already begun to squat
(``tail_s``). Rest is told from motion by the rates low-passed over ``motion_tau_s``
staying below ``max_rate``, not by each sample: a single sample of a noisy gyro with a bias
of 2 deg/s and a noise of 1 deg/s exceeds 3 deg/s one time in five, so such a sensor never
had a standstill of its own and its bias, the very one that needs measuring, was never measured
(bench/bench_validity.py, case gyro_bad). Units: rad/s, s.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence


class StandstillGyroBias:
    """Mean gyro over the middle of each standstill with at least ``min_s`` seconds of usable samples."""

    def __init__(
        self,
        initial: Sequence[float] = (0.0, 0.0, 0.0),
        min_s: float = 0.5,
        lead_s: float = 0.5,
        tail_s: float = 0.4,
        max_rate: float = math.radians(3.0),
        enabled: bool = True,
        motion_tau_s: float = 0.1,
    ) -> None:
        self.bias = (float(initial[0]), float(initial[1]), float(initial[2]))
        self.min_s, self.lead_s, self.tail_s, self.max_rate = min_s, lead_s, tail_s, max_rate
        self.motion_tau_s = motion_tau_s
        self._rate: list[float] | None = None  # the rates low-passed over motion_tau_s
        self._rate_t = -math.inf
        self.enabled = enabled
        self.updates = 0  # standstills that produced a bias estimate
        self._start: float | None = None
        self._pending: deque[tuple[float, float, float, float]] = deque()
        self._sum = [0.0, 0.0, 0.0]
        self._n = 0
        self._first_used: float | None = None
        self._counted = False

    def update(self, t: float, gyro: Sequence[float], standstill: bool) -> tuple[float, float, float]:
        """Feed one sample (t in s, gyro in rad/s); returns the bias to subtract (rad/s)."""
        if not self.enabled:
            return self.bias
        rate = self._rate
        if (rate is None or not t > self._rate_t or self.motion_tau_s <= 0.0  # first sample, time not advancing,
                or not math.isfinite(rate[0] + rate[1] + rate[2])):  # no low-pass, or a non-finite sample in it
            rate = self._rate = [gyro[0], gyro[1], gyro[2]]  # start afresh
        else:
            a = min(1.0, (t - self._rate_t) / self.motion_tau_s)
            for i in range(3):
                rate[i] += a * (gyro[i] - rate[i])
        self._rate_t = t
        m = self.max_rate
        if not (standstill and abs(rate[0]) < m and abs(rate[1]) < m and abs(rate[2]) < m):
            self._start = None
            return self.bias
        if self._start is None:
            self._start = t
            self._pending.clear()
            self._sum = [0.0, 0.0, 0.0]
            self._n = 0
            self._first_used = None
            self._counted = False
        if t - self._start >= self.lead_s:
            self._pending.append((t, gyro[0], gyro[1], gyro[2]))
        pending, s = self._pending, self._sum
        while pending and t - pending[0][0] >= self.tail_s:
            ts, gx, gy, gz = pending.popleft()
            if self._first_used is None:
                self._first_used = ts
            s[0] += gx
            s[1] += gy
            s[2] += gz
            self._n += 1
            if ts - self._first_used >= self.min_s:
                n = self._n
                self.bias = (s[0] / n, s[1] / n, s[2] / n)
                if not self._counted:
                    self._counted = True
                    self.updates += 1
        return self.bias

    def reset(self) -> None:
        self._start = None
        self._rate = None
        self._rate_t = -math.inf
