"""Persistent inconsistency between the accelerometers and the model: degraded output, opened bias.

A single-sample outlier is the filter's business (it gates it). What the gate cannot see is a
small but persistent misfit: a gyro bias that stepped, a model that no longer holds. Those
show as innovations (measured - predicted specific force, m/s^2) that keep one sign. The
monitor low-passes each axis' innovation:

- over ``tau_s`` (0.5 s): beyond ``limits`` (m/s^2; the lateral axis carries roll, about
  g * 2.6 deg = 0.45 m/s^2) the output is *degraded* (not valid) for at least ``hold_s``. The
  lateral limit grows while the bike rolls in or out of a corner: the sideslip the model
  neglects builds up then, and its rate puts V d(beta)/dt ~ V slip_gain g roll_rate into the
  lateral axis (the paper's largest model error), so the allowance is that, low-passed alike;
  the longitudinal limit grows with the uncertainty of dV/dt the filter was given (tyre slip,
  a derivative at its clip), low-passed alike;
- over ``open_tau_s`` (1 s): beyond ``open_limits`` the roll-rate bias (lateral axis) or the
  pitch-rate bias (longitudinal axis) is let to move fast for ``hold_s``, so that the filter
  follows a bias step within seconds instead of minutes.

Gated samples do not enter the averages (a kerb strike is no persistent misfit). Units: s, m/s^2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class MonitorParams:
    tau_s: float = 0.5
    limits: tuple[float, float, float] = (1.0, 0.45, 1.2)  # m/s^2, body x, y, z
    open_tau_s: float = 1.0
    open_limits: tuple[float, float] = (0.5, 0.25)  # m/s^2, body x (pitch-rate bias), y (roll-rate bias)
    hold_s: float = 2.0
    degrade_limit: float = 0.2  # m/s^2: the 1 s lateral misfit beyond this plus the roll-in allowance degrades
    baseline_tau_s: float = 30.0  # s: the lateral misfit's long-run level (an accelerometer bias) is no alarm
    slip_gain: float = 0.006  # rad of sideslip per m/s^2 of lateral acceleration: allowance on the y limit


class InnovationMonitor:
    """Feed ``update`` once per filter update; ``degraded`` says whether the output may be trusted."""

    def __init__(self, params: MonitorParams | None = None) -> None:
        self.params = params or MonitorParams()
        self.alarms = 0  # times the output turned degraded
        self.reset()

    def reset(self) -> None:
        self._fast = [0.0, 0.0, 0.0]
        self._slow = [0.0, 0.0, 0.0]
        self._slip = 0.0
        self._slip_slow = 0.0
        self._base = 0.0
        self._long = 0.0
        self._prev_t: float | None = None
        self.degraded_until = -math.inf
        self.open_roll = self.open_pitch = False

    def degraded(self, t: float) -> bool:
        return t < self.degraded_until

    def update(self, t: float, innovation: Sequence[float], gated: Sequence[bool], speed: float = 0.0,
               roll_rate: float = 0.0, gravity: float = 9.80665, accel_long_std: float = 0.0) -> None:
        """One filter update at time t (s): innovation (m/s^2), gated axes, V (m/s), roll rate (rad/s), and the
        uncertainty of dV/dt (m/s^2, std) the filter was given."""
        p = self.params
        dt = 0.0 if self._prev_t is None else t - self._prev_t
        self._prev_t = t
        a_fast = min(1.0, max(0.0, dt) / p.tau_s)
        a_slow = min(1.0, max(0.0, dt) / p.open_tau_s)
        slip = p.slip_gain * gravity * abs(speed * roll_rate)
        self._slip += a_fast * (slip - self._slip)
        self._slip_slow += a_slow * (slip - self._slip_slow)  # the same allowance, low-passed like _slow
        self._long += a_fast * (accel_long_std - self._long)
        limits = (p.limits[0] + self._long, p.limits[1] + self._slip, p.limits[2])
        alarm = False
        for i in range(3):
            if gated[i]:
                continue
            e = innovation[i]
            self._fast[i] += a_fast * (e - self._fast[i])
            self._slow[i] += a_slow * (e - self._slow[i])
            if abs(self._fast[i]) > limits[i]:
                alarm = True
        self.open_pitch = abs(self._slow[0]) > p.open_limits[0]
        self.open_roll = abs(self._slow[1]) > p.open_limits[1]
        if not gated[1] and not self.degraded(t):  # learn the long-run level only from trusted stretches
            self._base += min(1.0, max(0.0, dt) / p.baseline_tau_s) * (innovation[1] - self._base)
        if abs(self._slow[1] - self._base) > p.degrade_limit + self._slip_slow:
            alarm = True  # a roll-rate bias moving outside a roll-in: roll itself is moving
        if alarm:
            if not self.degraded(t):
                self.alarms += 1
            self.degraded_until = t + p.hold_s

    @property
    def level(self) -> tuple[float, float, float]:
        """The low-passed innovations (m/s^2) that ``limits`` apply to."""
        return self._fast[0], self._fast[1], self._fast[2]
