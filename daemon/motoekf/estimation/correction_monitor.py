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

The monitor is plain functions on a flat state vector ``s`` (S_* indices) and the constants
``prm`` (K_* indices, ``corrections_parameters``), like attitude_ekf_step.py: ``CorrectionMonitor``
holds ``s`` and ``prm`` and runs them as Python; numba compiles the same source offline
(``KERNEL_FUNCTIONS``, jit_compiler.jit_functions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .state_slot import ConstantsSlot, StateSlot

# the flat state s
S_SUM_ROLL, S_SUM_PITCH = 0, 1  # leaky sums of the roll and pitch corrections, rad
S_QUIET = 2  # 1.0 when the sums are within quiet_fraction of the limits, else 0.0
S_HAS_PREV_T, S_PREV_T = 3, 4  # time (s) of the previous update since the last restart
S_DEGRADED_UNTIL, S_ALARMS = 5, 6  # s; times the output turned degraded (kept by a reset)
STATE_SIZE = 7
# the constants prm
K_TAU_S, K_LIMIT_ROLL, K_LIMIT_PITCH, K_HOLD, K_SETTLE_S, K_QUIET_FRACTION = range(6)  # s, rad, rad, s, s, 1
PRM_SIZE = 6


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


def corrections_parameters(params: CorrectionParams) -> list[float]:
    """The constants prm (K_* indices) of the monitor: s, rad, rad, s, s, a fraction."""
    return [float(params.tau_s), float(params.limits[0]), float(params.limits[1]), float(params.hold_s),
            float(params.settle_s), float(params.quiet_fraction)]


def corrections_restart(s) -> None:
    """Forget the sums (the filter was initialised afresh); a degraded hold stands (its biases are kept)."""
    s[S_SUM_ROLL], s[S_SUM_PITCH], s[S_QUIET] = 0.0, 0.0, 1.0
    s[S_HAS_PREV_T], s[S_PREV_T] = 0.0, 0.0


def corrections_reset(s) -> None:
    """Forget the sums and the hold; the alarm count is kept."""
    corrections_restart(s)
    s[S_DEGRADED_UNTIL] = -math.inf


def corrections_initial_state() -> list[float]:
    """A fresh state s: no update seen, no alarm."""
    s = [0.0] * STATE_SIZE
    corrections_reset(s)
    return s


def corrections_degraded(s, t: float) -> bool:
    """Whether the output at t (s) is within a degraded hold."""
    return t < s[S_DEGRADED_UNTIL]


def corrections_update(s, prm, t: float, d_roll: float, d_pitch: float, since_start: float) -> None:
    """One update at time t (s) that moved roll and pitch by d_roll, d_pitch (rad), since_start (s)
    after the filter's last initialisation."""
    tau = prm[K_TAU_S]
    dt = 0.0
    if s[S_HAS_PREV_T] != 0.0:
        dt = t - s[S_PREV_T]
        dt = dt if dt > 0.0 else 0.0  # as min(tau, max(0.0, dt)): NaN counts as 0
        dt = dt if dt < tau else tau
    s[S_HAS_PREV_T], s[S_PREV_T] = 1.0, t
    leak = dt / tau
    s[S_SUM_ROLL] += d_roll - leak * s[S_SUM_ROLL]
    s[S_SUM_PITCH] += d_pitch - leak * s[S_SUM_PITCH]
    q = prm[K_QUIET_FRACTION]
    limit_roll, limit_pitch = prm[K_LIMIT_ROLL], prm[K_LIMIT_PITCH]
    quiet = abs(s[S_SUM_ROLL]) <= q * limit_roll and abs(s[S_SUM_PITCH]) <= q * limit_pitch
    s[S_QUIET] = 1.0 if quiet else 0.0
    if since_start < prm[K_SETTLE_S]:
        return
    if abs(s[S_SUM_ROLL]) > limit_roll or abs(s[S_SUM_PITCH]) > limit_pitch:
        if not corrections_degraded(s, t):
            s[S_ALARMS] += 1.0
        s[S_DEGRADED_UNTIL] = t + prm[K_HOLD]


# every function of the monitor, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (corrections_restart, corrections_reset, corrections_degraded, corrections_update)


class CorrectionMonitor:
    """Feed ``update`` once per filter step that had a measurement update; ``degraded`` as InnovationMonitor's.

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    quiet = StateSlot(S_QUIET, bool)  # the sums are back within quiet_fraction of the limits
    degraded_until = StateSlot(S_DEGRADED_UNTIL)  # s
    alarms = StateSlot(S_ALARMS, int)  # times the output turned degraded

    params = ConstantsSlot(corrections_parameters)  # setting them rewrites prm in place

    def __init__(self, params: CorrectionParams | None = None) -> None:
        self.s = corrections_initial_state()
        self.prm = [0.0] * PRM_SIZE
        self.params = params or CorrectionParams()


    @property
    def sums(self) -> list[float]:
        """The leaky sums of the roll and pitch corrections (rad), a copy."""
        return [self.s[S_SUM_ROLL], self.s[S_SUM_PITCH]]

    def reset(self) -> None:
        """Forget the sums and the hold; the alarm count is kept."""
        corrections_reset(self.s)

    def restart(self) -> None:
        """Forget the sums (the filter was initialised afresh); a degraded hold stands (its biases are kept)."""
        corrections_restart(self.s)

    def degraded(self, t: float) -> bool:
        """Whether the output at t (s) is within a degraded hold."""
        return t < self.s[S_DEGRADED_UNTIL]

    def update(self, t: float, d_roll: float, d_pitch: float, since_start: float) -> None:
        """One update at time t (s) that moved roll and pitch by d_roll, d_pitch (rad), since_start (s)
        after the filter's last initialisation."""
        corrections_update(self.s, self.prm, t, d_roll, d_pitch, since_start)
