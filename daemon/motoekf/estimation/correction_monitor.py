"""Sustained corrections of the attitude by the accelerometers: the gyro and the model disagree.

The default filter carries roll and pitch on the bias-corrected gyro; each measurement update
moves them by K e (attitude_bias_ekf_step.filter_step reports by how much). In a consistent
filter those corrections are noise and sum to little over a few seconds. A gyro bias that
changed, or a yaw-rate bias, which the model cannot tell from a steady turn (on a straight it
is explained by a lean of atan(b V / g) and a pitch-rate bias), makes the filter correct in one
direction for seconds: the innovations stay small all the while (the filter keeps up), so the
innovation monitor does not see it, and the state it settles in can be wrong and consistent.

This monitor sums each axis' corrections with a leak of ``tau_s`` (a sustained correction rate
c rad/s reads c tau_s); beyond its limit (``corrections_limits``: ``sigmas`` times the std of what a
consistent filter may correct over the window, at least ``floor``) the output is degraded for ``hold_s``,
long enough for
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

from ..vector_layout import ConstantsSlot, VectorLayout

# the flat state s
STATE = VectorLayout("S_", "STATE_SIZE", "s", """
    sum_roll,sum_pitch  rad  leaky sums of the roll and pitch corrections
    quiet           flag    the sums are within quiet_fraction of the limits
    has_prev_t      flag    there was an update since the last restart
    prev_t          s       its time
    degraded_until  s       the output is degraded until then
    alarms          count   times the output turned degraded (kept by a reset)
    q_roll,q_pitch  rad^2   leaky sums of the process noise the filter added to roll and pitch
    drift_roll,drift_pitch  rad  leaky sums of the gyro's systematic rate error (1 sigma) times dt
    var_roll,var_pitch  rad^2  the largest roll and pitch variance of the window (decaying over tau_s)
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
(S_SUM_ROLL, S_SUM_PITCH, S_QUIET, S_HAS_PREV_T, S_PREV_T, S_DEGRADED_UNTIL, S_ALARMS, S_Q_ROLL, S_Q_PITCH,
 S_DRIFT_ROLL, S_DRIFT_PITCH, S_VAR_ROLL, S_VAR_PITCH) = range(13)
STATE_SIZE = 13
# end of generated STATE
STATE.verify(globals())

# the constants prm
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    tau_s           s       the sums' leak (the window)
    sigmas          1       the limit, in sigmas of the filter's own std
    hold            s       how long an alarm holds
    settle_s        s       no alarm this soon after a start
    quiet_fraction  1       the sums within this fraction of the limits are quiet
    floor           rad     the limit is at least this
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_TAU_S, K_SIGMAS, K_HOLD, K_SETTLE_S, K_QUIET_FRACTION, K_FLOOR) = range(6)
PRM_SIZE = 6
# end of generated PRM
PRM.verify(globals())


@dataclass(frozen=True)
class CorrectionParams:
    tau_s: float = 2.0
    # the test in units of the filter's own sigma: a consistent filter's corrections over tau_s undo the error
    # it had when the window began and the gyro error it predicted over tau_s, of variance (its largest roll or
    # pitch variance of the window + the process noise added over tau_s); 3 sigma is a two-sided false-alarm
    # rate of 0.27 % per independent window (Gaussian). Chosen on the tuning set (bench_bias_steps, seeds 11
    # and 3): 4 sigma let yaw-rate bias steps through for 56 s in all against 38 s at 3 sigma (and 37 s with the
    # former fixed 3 deg)
    sigmas: float = 3.0
    # rad: the limit is never below this. The held-out set (bench_validity) lost availability with the sigma
    # test alone (circuit valid 98.7 -> 71.5 %: on straights 3 sigma is about 2 deg); 3 deg is the former fixed
    # limit (the most seen on the simulated nominal rides was 1.9 deg), so the sigma test only widens it where
    # the filter itself is uncertain (rate-proportional gyro noise in corners)
    floor: float = math.radians(3.0)
    hold_s: float = 15.0
    settle_s: float = 5.0
    quiet_fraction: float = 0.5  # sums within this share of the limits: the filter has stopped correcting


def corrections_parameters(params: CorrectionParams) -> list[float]:
    """The constants prm (K_* indices) of the monitor: s, sigmas, s, s, a fraction."""
    return [float(params.tau_s), float(params.sigmas), float(params.hold_s), float(params.settle_s),
            float(params.quiet_fraction), float(params.floor)]


def corrections_restart(s) -> None:
    """Forget the sums (the filter was initialised afresh); a degraded hold stands (its biases are kept)."""
    s[S_SUM_ROLL], s[S_SUM_PITCH], s[S_QUIET] = 0.0, 0.0, 1.0
    s[S_HAS_PREV_T], s[S_PREV_T] = 0.0, 0.0
    s[S_Q_ROLL], s[S_Q_PITCH] = 0.0, 0.0
    s[S_DRIFT_ROLL], s[S_DRIFT_PITCH] = 0.0, 0.0
    s[S_VAR_ROLL], s[S_VAR_PITCH] = 0.0, 0.0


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


def corrections_limits(s, prm, var_roll: float, var_pitch: float) -> tuple[float, float]:
    """The limits (rad) of the sums: prm[K_SIGMAS] times the std of what they may hold in a consistent filter
    with roll and pitch variances var_roll, var_pitch (rad^2, the reported ones) or the window's larger ones
    (S_VAR_*: the sums undo the error the filter had when the window began, not the one it is left with), at
    least prm[K_FLOOR]."""
    k = prm[K_SIGMAS]
    d_roll, d_pitch = s[S_DRIFT_ROLL], s[S_DRIFT_PITCH]  # systematic: the amplitudes add over the window
    held_roll, held_pitch = s[S_VAR_ROLL], s[S_VAR_PITCH]
    v_roll = (var_roll if var_roll > held_roll else held_roll) + s[S_Q_ROLL] + d_roll * d_roll
    v_pitch = (var_pitch if var_pitch > held_pitch else held_pitch) + s[S_Q_PITCH] + d_pitch * d_pitch
    v_roll = v_roll if v_roll > 0.0 else 0.0  # NaN or below 0 (never from the filter): no allowance at all
    v_pitch = v_pitch if v_pitch > 0.0 else 0.0
    floor = prm[K_FLOOR]
    return max(floor, k * math.sqrt(v_roll)), max(floor, k * math.sqrt(v_pitch))


def corrections_update(s, prm, t: float, d_roll: float, d_pitch: float, since_start: float, var_roll: float,
                       var_pitch: float, q_roll: float, q_pitch: float, rate_err_roll: float,
                       rate_err_pitch: float) -> None:
    """One update at time t (s) that moved roll and pitch by d_roll, d_pitch (rad), since_start (s)
    after the filter's last initialisation; var_*: the filter's roll and pitch variances (rad^2) after it,
    q_*: the process noise (rad^2) its prediction added, rate_err_*: the std (rad/s) of the roll and pitch rate
    error the gyro's declared scale-factor and cross-axis errors make now (a systematic error: summed as an
    amplitude over the window, what the accelerometers must take out again).

    (An allowance for the accelerometer side's declared misfit as an angle was tried: race valid 85 -> 92 % on
    the tuning set, but a nominal race ride (seed 11) valid for 0.35 s while 5.7 deg off: left out.)"""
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
    s[S_Q_ROLL] += q_roll - leak * s[S_Q_ROLL]
    s[S_Q_PITCH] += q_pitch - leak * s[S_Q_PITCH]
    s[S_DRIFT_ROLL] += rate_err_roll * dt - leak * s[S_DRIFT_ROLL]
    s[S_DRIFT_PITCH] += rate_err_pitch * dt - leak * s[S_DRIFT_PITCH]
    s[S_VAR_ROLL] -= leak * s[S_VAR_ROLL]
    s[S_VAR_PITCH] -= leak * s[S_VAR_PITCH]
    limit_roll, limit_pitch = corrections_limits(s, prm, var_roll, var_pitch)
    if var_roll > s[S_VAR_ROLL]:  # NaN is not held
        s[S_VAR_ROLL] = var_roll
    if var_pitch > s[S_VAR_PITCH]:
        s[S_VAR_PITCH] = var_pitch
    q = prm[K_QUIET_FRACTION]
    quiet = abs(s[S_SUM_ROLL]) <= q * limit_roll and abs(s[S_SUM_PITCH]) <= q * limit_pitch
    s[S_QUIET] = 1.0 if quiet else 0.0
    if since_start < prm[K_SETTLE_S]:
        return
    if abs(s[S_SUM_ROLL]) > limit_roll or abs(s[S_SUM_PITCH]) > limit_pitch:
        if not corrections_degraded(s, t):
            s[S_ALARMS] += 1.0
        s[S_DEGRADED_UNTIL] = t + prm[K_HOLD]


# every function of the monitor, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (corrections_restart, corrections_reset, corrections_degraded, corrections_limits,
                    corrections_update)


class CorrectionMonitor:
    """Feed ``update`` once per filter step that had a measurement update; ``degraded`` as InnovationMonitor's.

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    quiet = STATE.slot("quiet")  # the sums are back within quiet_fraction of the limits
    degraded_until = STATE.slot("degraded_until")  # s
    alarms = STATE.slot("alarms")  # times the output turned degraded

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

    def update(self, t: float, d_roll: float, d_pitch: float, since_start: float, var_roll: float,
               var_pitch: float, q_roll: float = 0.0, q_pitch: float = 0.0, rate_err_roll: float = 0.0,
               rate_err_pitch: float = 0.0) -> None:
        """One update at time t (s) that moved roll and pitch by d_roll, d_pitch (rad), since_start (s)
        after the filter's last initialisation; the filter's variances (rad^2), its process noise (rad^2) and
        the gyro's systematic rate error (rad/s, 1 sigma)."""
        corrections_update(self.s, self.prm, t, d_roll, d_pitch, since_start, var_roll, var_pitch, q_roll, q_pitch,
                           rate_err_roll, rate_err_pitch)
