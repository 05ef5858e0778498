"""Plausibility of one estimator sample before it reaches any filter.

- Frozen IMU: real sensor noise makes bit-identical readings implausible. The three rates,
  or the three accelerations, identical to the previous sample's (the frames keep coming
  but their payload stopped changing, or a frame was lost and its old value reused): the first
  such sample is merely skipped (no new data), a second in a row and every one after it are
  rejected as frozen. One axis unchanged for ``stuck_s`` while the vehicle moves is rejected
  too (a dead channel).
- Out of range: a rate beyond ``max_rate`` (rad/s) or a specific force beyond ``max_accel``
  (m/s^2) on any axis is no motorcycle's; nor is a rate that changed since the last accepted
  sample faster than ``max_rate_change`` rad/s^2 (plus ``rate_step`` rad/s) allows: a body with
  a rider does not spin up that fast, least of all through the IMU's own low-pass (random
  payloads, a sensor glitch).
- Speed jump: a wheel speed that changes faster than any tyre can (``max_dvdt`` m/s^2 plus
  ``jump_mps``) between two samples is not used for this sample (the filter predicts only).

Units: rad/s, m/s^2, m/s, s. Values are compared exactly as they arrive (decoded, body axes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

# verdicts of check_imu
OK = 0
SKIP = 1  # no new IMU data in this sample: no step, not an error
FROZEN = 2
OUT_OF_RANGE = 3


@dataclass(frozen=True)
class IntegrityParams:
    max_rate: float = math.radians(300.0)  # rad/s
    max_accel: float = 80.0  # m/s^2 (kerb strikes reach 40)
    max_rate_change: float = 60.0  # rad/s^2 between accepted samples
    rate_step: float = 0.5  # rad/s allowed on top, whatever the interval
    stuck_s: float = 0.5
    moving_mps: float = 3.0
    max_dvdt: float = 20.0  # m/s^2
    jump_mps: float = 2.0


class InputIntegrity:
    """Per-sample checks; counters per cause (``frozen``, ``out_of_range``, ``speed_jumps``)."""

    def __init__(self, params: IntegrityParams | None = None) -> None:
        self.params = params or IntegrityParams()
        self.frozen = 0
        self.out_of_range = 0
        self.speed_jumps = 0
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[float, ...] | None = None
        self._repeats = 0
        self._changed_at = [-math.inf] * 6
        self._accepted: tuple[float, float, float, float] | None = None  # t, gyro of the last accepted
        self._prev_v: float | None = None
        self._prev_t = -math.inf
        self.frozen_run = 0  # consecutive frozen samples so far

    def check_imu(self, t: float, gyro: Sequence[float], accel: Sequence[float], speed: float) -> int:
        """Verdict for this sample's IMU values: OK, SKIP, FROZEN or OUT_OF_RANGE."""
        p = self.params
        values = (gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2])
        prev = self._prev
        self._prev = values
        acc = self._accepted
        allowed = math.inf if acc is None else p.max_rate_change * max(0.0, t - acc[0]) + p.rate_step
        if (any(abs(v) > p.max_rate for v in values[:3]) or any(abs(v) > p.max_accel for v in values[3:])
                or (acc is not None and max(abs(values[0] - acc[1]), abs(values[1] - acc[2]),
                                            abs(values[2] - acc[3])) > allowed)):
            self.out_of_range += 1
            return OUT_OF_RANGE
        if prev is None:
            self._changed_at = [t] * 6
            self._accepted = (t, values[0], values[1], values[2])
            return OK
        changed = self._changed_at
        for i in range(6):
            if values[i] != prev[i]:
                changed[i] = t
        repeated = values[:3] == prev[:3] or values[3:] == prev[3:]
        stuck = speed > p.moving_mps and min(changed) < t - p.stuck_s
        if repeated or stuck:
            self._repeats += 1
            if self._repeats >= 2 or stuck:
                self.frozen += 1
                self.frozen_run += 1
                return FROZEN
            return SKIP
        self._repeats = 0
        self.frozen_run = 0
        self._accepted = (t, values[0], values[1], values[2])
        return OK

    def speed_ok(self, t: float, speed: float) -> bool:
        """False for a wheel speed (m/s) that jumped implausibly since the last accepted one."""
        p = self.params
        prev, dt = self._prev_v, t - self._prev_t
        if prev is not None and 0.0 < dt < 1.0 and abs(speed - prev) > p.max_dvdt * dt + p.jump_mps:
            self.speed_jumps += 1
            return False
        self._prev_v, self._prev_t = speed, t
        return True
