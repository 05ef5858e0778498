"""Sustained corrections of the attitude by the accelerometers: the gyro and the model disagree.

The default filter carries roll and pitch on the bias-corrected gyro; each measurement update
moves them by K e (attitude_bias_ekf_step.filter_step reports by how much). In a consistent
filter those corrections are noise and sum to little over a few seconds. A gyro bias that
changed, or a yaw-rate bias, which the model cannot tell from a steady turn (on a straight it
is explained by a lean of atan(b V / g) and a pitch-rate bias), makes the filter correct in one
direction for seconds: the innovations stay small all the while (the filter keeps up), so the
innovation monitor does not see it, and the state it settles in can be wrong and consistent.

This monitor sums each axis' corrections with a leak of ``tau_s`` (a sustained correction rate
c rad/s reads c tau_s); beyond ``limits`` the output is degraded for ``hold_s``, long enough for
the bias states to be re-learned in corners, or for a wrong steady state to show again in the
next one. The first ``settle_s`` after an initialisation, when large corrections are the
filter converging, do not count; ``quiet`` says whether the sums are back within
``quiet_fraction`` of the limits (the pipeline calls a filter, after its first start and every
re-initialisation, converged only once they are: a filter started mid-corner can settle on the
gyro first and be corrected after).
Units: s, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class CorrectionParams:
    tau_s: float = 2.0
    # rad; the most seen on the simulated nominal rides (circuit, banked, slalom, urban, mountain,
    # seeds 3, 5, 11) is 1.9 deg (roll) and 1.7 deg (pitch). 2.5 deg with a 20 s hold caught more
    # yaw-rate bias steps (bench_bias_steps 28 s valid while wrong against 37 s) but cost 7-12 points
    # of valid share on the circuit on plausible bikes (IMU 0.35 m higher than configured, radii 3 %
    # off, bench_validity); 3 deg with 15 s costs them nothing
    limits: tuple[float, float] = (math.radians(3.0), math.radians(3.0))
    hold_s: float = 15.0
    settle_s: float = 5.0
    quiet_fraction: float = 0.5  # sums within this share of the limits: the filter has stopped correcting


class CorrectionMonitor:
    """Feed ``update`` once per filter step that had a measurement update; ``degraded`` as InnovationMonitor's."""

    def __init__(self, params: CorrectionParams | None = None) -> None:
        self.params = params or CorrectionParams()
        self.alarms = 0  # times the output turned degraded
        self.reset()

    def reset(self) -> None:
        self.restart()
        self.degraded_until = -math.inf

    def restart(self) -> None:
        """Forget the sums (the filter was initialised afresh); a degraded hold stands (its biases are kept)."""
        self.sums = [0.0, 0.0]  # leaky sums of the roll and pitch corrections, rad
        self.quiet = True
        self._prev_t: float | None = None

    def degraded(self, t: float) -> bool:
        return t < self.degraded_until

    def update(self, t: float, d_roll: float, d_pitch: float, since_start: float) -> None:
        """One update at time t (s) that moved roll and pitch by d_roll, d_pitch (rad), since_start (s)
        after the filter's last initialisation."""
        p = self.params
        dt = 0.0 if self._prev_t is None else min(p.tau_s, max(0.0, t - self._prev_t))
        self._prev_t = t
        leak = dt / p.tau_s
        sums = self.sums
        sums[0] += d_roll - leak * sums[0]
        sums[1] += d_pitch - leak * sums[1]
        q = p.quiet_fraction
        self.quiet = abs(sums[0]) <= q * p.limits[0] and abs(sums[1]) <= q * p.limits[1]
        if since_start < p.settle_s:
            return
        if abs(sums[0]) > p.limits[0] or abs(sums[1]) > p.limits[1]:
            if not self.degraded(t):
                self.alarms += 1
            self.degraded_until = t + p.hold_s
