"""Plausibility of one estimator sample before it reaches any filter.

- No new data: a sample whose IMU values were not all received again since the previous
  sample (a lost frame, its old value reused) is skipped: no step, no error (``SKIP``).
- Frozen IMU: real sensor noise makes bit-identical readings implausible. Freshly received
  rates, or accelerations, identical on all three axes to the previous sample's (the frames keep
  coming but their payload stopped changing) are rejected as frozen. One axis unchanged for
  ``stuck_s`` while the vehicle moves is rejected too (a dead channel).
- Out of range: a rate beyond ``max_rate`` (rad/s) or a specific force beyond ``max_accel``
  (m/s^2) on any axis is no motorcycle's; nor is a rate that changed since the last accepted
  sample faster than ``max_rate_change`` rad/s^2 (plus ``rate_step`` rad/s) allows: a body with
  a rider does not spin up that fast, least of all through the IMU's own low-pass (random
  payloads, a sensor glitch).
- Speed jump: a wheel speed that changes faster than any tyre can (``max_dvdt`` m/s^2 plus
  ``jump_mps``) from the last accepted one, and from the sample before, is not used for this
  sample (the filter predicts only): a one-sample glitch is dropped, a new level (the other
  wheel taking over) is taken from its second sample on.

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
        self._changed_at = [-math.inf] * 6
        self._checked_t = -math.inf
        self._accepted: tuple[float, float, float, float] | None = None  # t, gyro of the last accepted
        self._prev_v: float | None = None
        self._seen_v: float | None = None
        self._prev_t = -math.inf

    def check_imu(self, t: float, gyro: Sequence[float], accel: Sequence[float], speed: float,
                  updated: bool = True) -> int:
        """Verdict for this sample's IMU values: OK, SKIP, FROZEN or OUT_OF_RANGE.

        ``updated``: every IMU value was received again since the previous sample (else SKIP).
        """
        p = self.params
        if not updated and self._prev is not None:
            return SKIP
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
            self._checked_t = t
            self._accepted = (t, values[0], values[1], values[2])
            return OK
        changed = self._changed_at
        if t - self._checked_t > 0.1:  # samples missed in between: what did not change then is unknown
            changed[:] = [t] * 6
        self._checked_t = t
        for i in range(6):
            if values[i] != prev[i]:
                changed[i] = t
        repeated = values[:3] == prev[:3] or values[3:] == prev[3:]
        stuck = speed > p.moving_mps and min(changed) < t - p.stuck_s
        if repeated or stuck:
            self.frozen += 1
            return FROZEN
        self._accepted = (t, values[0], values[1], values[2])
        return OK

    def speed_ok(self, t: float, speed: float) -> bool:
        """False for a wheel speed (m/s) that jumped implausibly since the last accepted one."""
        p = self.params
        prev, dt = self._prev_v, t - self._prev_t
        seen, self._seen_v = self._seen_v, speed
        if prev is not None and 0.0 < dt < 1.0 and abs(speed - prev) > p.max_dvdt * dt + p.jump_mps and not (
                seen is not None and abs(speed - seen) <= p.jump_mps):
            self.speed_jumps += 1
            return False
        self._prev_v, self._prev_t = speed, t
        return True
