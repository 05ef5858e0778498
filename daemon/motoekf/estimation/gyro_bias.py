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

The estimate is plain functions on a flat state vector ``s`` (S_* indices) and the constants
``prm`` (K_* indices, ``gyro_bias_parameters``), like attitude_ekf_step.py: ``StandstillGyroBias``
holds ``s`` and ``prm`` and runs them as Python; numba compiles the same source offline
(``KERNEL_FUNCTIONS``, jit_compiler.jit_functions). The samples waiting out ``tail_s`` sit in a
ring buffer of RING_CAPACITY samples inside ``s``; when it is full, the oldest is taken into the
mean early. That only happens with more than RING_CAPACITY samples within ``tail_s``: beyond
about 2.5 kHz, or a clock that stands still or runs back through a standstill (a queue without
bound grew there before).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..vector_layout import VectorLayout

RING_CAPACITY = 1024  # samples waiting out tail_s, at most

# the flat state s
STATE = VectorLayout("S_", "STATE_SIZE", "s", f"""
    bias_x,bias_y,bias_z  rad/s  the bias to subtract
    updates         count   standstills that produced a bias estimate
    has_rate        flag    the rates low-passed over motion_tau_s exist
    rate_x,rate_y,rate_z  rad/s  the rates low-passed over motion_tau_s
    rate_t          s       the time of their last sample
    has_start       flag    in a standstill ...
    start           s       ... since then
    sum_x,sum_y,sum_z  rad/s  sum of the rates taken
    n               count   their number
    has_first       flag    a sample was taken in this standstill
    first_used      s       the time of the first one
    counted         flag    this standstill is counted in updates
    head            count   ring buffer: slot of the oldest waiting sample
    count           count   ... the number waiting
    ring[{4 * RING_CAPACITY}]  s  RING_CAPACITY slots of (t in s, gx, gy, gz in rad/s)
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
(S_BIAS_X, S_BIAS_Y, S_BIAS_Z, S_UPDATES, S_HAS_RATE, S_RATE_X, S_RATE_Y, S_RATE_Z, S_RATE_T, S_HAS_START, S_START,
 S_SUM_X, S_SUM_Y, S_SUM_Z, S_N, S_HAS_FIRST, S_FIRST_USED, S_COUNTED, S_HEAD, S_COUNT) = range(20)
S_RING = 20  # [4096]
STATE_SIZE = 4116
# end of generated STATE
STATE.verify(globals())

# the constants prm
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    min_s           s       a standstill with at least this much usable samples gives an estimate
    lead_s          s       the samples this soon after a standstill began are not used
    tail_s          s       nor those this soon before it ended
    max_rate        rad/s   a faster rate is motion, not a standstill
    enabled         flag    the estimate is made at all
    motion_tau_s    s       the rates' low-pass for the motion test
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_MIN_S, K_LEAD_S, K_TAIL_S, K_MAX_RATE, K_ENABLED, K_MOTION_TAU_S) = range(6)
PRM_SIZE = 6
# end of generated PRM
PRM.verify(globals())

def gyro_bias_parameters(min_s: float, lead_s: float, tail_s: float, max_rate: float, enabled: bool,
                         motion_tau_s: float) -> list[float]:
    """The constants prm (K_* indices): s, s, s, rad/s, 1.0/0.0, s."""
    return [float(min_s), float(lead_s), float(tail_s), float(max_rate), 1.0 if enabled else 0.0,
            float(motion_tau_s)]


def gyro_bias_initial_state(initial: Sequence[float]) -> list[float]:
    """A fresh state s with the bias ``initial`` (rad/s, body x, y, z) and no standstill seen."""
    s = [0.0] * STATE_SIZE
    s[S_BIAS_X], s[S_BIAS_Y], s[S_BIAS_Z] = float(initial[0]), float(initial[1]), float(initial[2])
    s[S_RATE_T] = -math.inf
    return s


def gyro_bias_reset(s) -> None:
    """Forget the low-passed rates and the standstill under way; the bias and the count are kept."""
    s[S_HAS_START] = 0.0
    s[S_HAS_RATE] = 0.0
    s[S_RATE_T] = -math.inf


def gyro_bias_take_oldest(s, prm) -> None:
    """Take the oldest waiting sample into the mean; the bias once the samples taken span min_s (s)."""
    i = int(s[S_HEAD])
    k = S_RING + 4 * i
    ts, gx, gy, gz = s[k], s[k + 1], s[k + 2], s[k + 3]
    s[S_HEAD] = float((i + 1) % RING_CAPACITY)
    s[S_COUNT] -= 1.0
    if s[S_HAS_FIRST] == 0.0:
        s[S_HAS_FIRST], s[S_FIRST_USED] = 1.0, ts
    s[S_SUM_X] += gx
    s[S_SUM_Y] += gy
    s[S_SUM_Z] += gz
    s[S_N] += 1.0
    if ts - s[S_FIRST_USED] >= prm[K_MIN_S]:
        n = s[S_N]
        s[S_BIAS_X], s[S_BIAS_Y], s[S_BIAS_Z] = s[S_SUM_X] / n, s[S_SUM_Y] / n, s[S_SUM_Z] / n
        if s[S_COUNTED] == 0.0:
            s[S_COUNTED] = 1.0
            s[S_UPDATES] += 1.0


def motion_rates(s, prm, t: float, g0: float, g1: float, g2: float) -> tuple[float, float, float]:
    """The rates (rad/s) low-passed over motion_tau_s to t (s) with this sample's gyro g, kept in s (started afresh
    at the first sample, a time that does not advance, no low-pass, or a non-finite one in it)."""
    r0, r1, r2, tau = s[S_RATE_X], s[S_RATE_Y], s[S_RATE_Z], prm[K_MOTION_TAU_S]
    if s[S_HAS_RATE] == 0.0 or not t > s[S_RATE_T] or tau <= 0.0 or not math.isfinite(r0 + r1 + r2):
        r0, r1, r2 = g0, g1, g2
    else:
        a = (t - s[S_RATE_T]) / tau
        a = a if a < 1.0 else 1.0
        r0 = r0 + a * (g0 - r0)
        r1 = r1 + a * (g1 - r1)
        r2 = r2 + a * (g2 - r2)
    s[S_HAS_RATE], s[S_RATE_X], s[S_RATE_Y], s[S_RATE_Z], s[S_RATE_T] = 1.0, r0, r1, r2, t
    return r0, r1, r2


def gyro_bias_step(s, prm, t: float, g0: float, g1: float, g2: float, standstill: bool) -> None:
    """One sample: t (s), gyro (rad/s), the wheel standstill flag; the bias (S_BIAS_*) moves at a standstill's end."""
    if prm[K_ENABLED] == 0.0:
        return
    r0, r1, r2 = motion_rates(s, prm, t, g0, g1, g2)
    m = prm[K_MAX_RATE]
    if not (standstill and abs(r0) < m and abs(r1) < m and abs(r2) < m):
        s[S_HAS_START] = 0.0
        return
    if s[S_HAS_START] == 0.0:
        s[S_HAS_START], s[S_START], s[S_HEAD], s[S_COUNT] = 1.0, t, 0.0, 0.0
        s[S_SUM_X], s[S_SUM_Y], s[S_SUM_Z], s[S_N] = 0.0, 0.0, 0.0, 0.0
        s[S_HAS_FIRST], s[S_COUNTED] = 0.0, 0.0
    if t - s[S_START] >= prm[K_LEAD_S]:
        if s[S_COUNT] >= RING_CAPACITY:  # full: the oldest goes into the mean before tail_s
            gyro_bias_take_oldest(s, prm)
        k = S_RING + 4 * ((int(s[S_HEAD]) + int(s[S_COUNT])) % RING_CAPACITY)
        s[k], s[k + 1], s[k + 2], s[k + 3] = t, g0, g1, g2
        s[S_COUNT] += 1.0
    tail = prm[K_TAIL_S]
    while s[S_COUNT] > 0.0 and t - s[S_RING + 4 * int(s[S_HEAD])] >= tail:
        gyro_bias_take_oldest(s, prm)


# every function of the estimate, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (gyro_bias_reset, gyro_bias_take_oldest, motion_rates, gyro_bias_step)


class StandstillGyroBias:
    """Mean gyro over the middle of each standstill with at least ``min_s`` seconds of usable samples.

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    updates = STATE.slot("updates")  # standstills that produced a bias estimate
    min_s = PRM.slot("min_s")
    lead_s = PRM.slot("lead_s")
    tail_s = PRM.slot("tail_s")
    max_rate = PRM.slot("max_rate")
    enabled = PRM.slot("enabled")
    motion_tau_s = PRM.slot("motion_tau_s")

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
        self.prm = gyro_bias_parameters(min_s, lead_s, tail_s, max_rate, enabled, motion_tau_s)
        self.s = gyro_bias_initial_state(initial)

    @property
    def bias(self) -> tuple[float, float, float]:
        """The bias to subtract (rad/s, body x, y, z)."""
        s = self.s
        return s[S_BIAS_X], s[S_BIAS_Y], s[S_BIAS_Z]

    @bias.setter
    def bias(self, bias: Sequence[float]) -> None:
        self.s[S_BIAS_X], self.s[S_BIAS_Y], self.s[S_BIAS_Z] = float(bias[0]), float(bias[1]), float(bias[2])

    def update(self, t: float, gyro: Sequence[float], standstill: bool) -> tuple[float, float, float]:
        """Feed one sample (t in s, gyro in rad/s); returns the bias to subtract (rad/s)."""
        s = self.s
        gyro_bias_step(s, self.prm, t, gyro[0], gyro[1], gyro[2], standstill)
        return s[S_BIAS_X], s[S_BIAS_Y], s[S_BIAS_Z]

    def reset(self) -> None:
        """Forget the low-passed rates and the standstill under way; the bias is kept."""
        gyro_bias_reset(self.s)
