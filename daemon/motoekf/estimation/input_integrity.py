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

Units: rad/s, m/s^2, m/s, s. Values are compared exactly as they arrive (decoded, body axes);
a NaN never equals anything, not even the previous sample's NaN.

The checks are plain functions on a flat state vector ``s`` (S_* indices) and the constants
``prm`` (K_* indices, ``integrity_parameters``), like attitude_ekf_step.py: ``InputIntegrity``
holds ``s`` and ``prm`` and runs them as Python; numba compiles the same source offline
(``KERNEL_FUNCTIONS``, jit_compiler.jit_functions). No numpy, no exceptions, no allocation there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..vector_layout import ConstantsSlot, VectorLayout

# verdicts of check_imu
OK = 0
SKIP = 1  # no new IMU data in this sample: no step, not an error
FROZEN = 2
OUT_OF_RANGE = 3

# the flat state s
STATE = VectorLayout("S_", "STATE_SIZE", "s", """
    has_prev        flag    a sample was seen since the last reset
    prev[6]         -       the previous sample: gyro x, y, z (rad/s), accel x, y, z (m/s^2)
    changed[6]      s       when each of those 6 values last changed
    checked_t       s       the last sample compared with its predecessor
    has_acc         flag    a sample was accepted ...
    acc_t           s       ... at this time
    acc_g0,acc_g1,acc_g2  rad/s  ... with this gyro
    has_prev_v      flag    a wheel speed was accepted ...
    prev_v          m/s     ... this one
    prev_vt         s       ... at this time
    has_seen_v      flag    a wheel speed was seen, accepted or not ...
    seen_v          m/s     ... this one
    frozen,out_of_range,speed_jumps  count  the verdicts since start (kept by a reset)
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
S_HAS_PREV = 0
S_PREV = 1  # [6]
S_CHANGED = 7  # [6]
(S_CHECKED_T, S_HAS_ACC, S_ACC_T, S_ACC_G0, S_ACC_G1, S_ACC_G2, S_HAS_PREV_V, S_PREV_V, S_PREV_VT, S_HAS_SEEN_V,
 S_SEEN_V, S_FROZEN, S_OUT_OF_RANGE, S_SPEED_JUMPS) = range(13, 27)
STATE_SIZE = 27
# end of generated STATE
STATE.verify(globals())

# the constants prm
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    max_rate        rad/s   a faster gyro value is out of range
    max_accel       m/s^2   a larger accelerometer value is out of range
    max_rate_change  rad/s^2  a faster change of the gyro between accepted samples is out of range ...
    rate_step       rad/s   ... beyond this much on top, whatever the interval
    stuck_s         s       no value changed for this long while moving: frozen
    moving_mps      m/s     moving: faster than this
    max_dvdt        m/s^2   a wheel speed changing faster jumped ...
    jump_mps        m/s     ... by more than this on top
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_MAX_RATE, K_MAX_ACCEL, K_MAX_RATE_CHANGE, K_RATE_STEP, K_STUCK_S, K_MOVING_MPS, K_MAX_DVDT, K_JUMP_MPS) = range(8)
PRM_SIZE = 8
# end of generated PRM
PRM.verify(globals())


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


def integrity_parameters(params: IntegrityParams) -> list[float]:
    """The constants prm (K_* indices) of the checks: rad/s, m/s^2, rad/s^2, rad/s, s, m/s, m/s^2, m/s."""
    return [float(params.max_rate), float(params.max_accel), float(params.max_rate_change),
            float(params.rate_step), float(params.stuck_s), float(params.moving_mps), float(params.max_dvdt),
            float(params.jump_mps)]


def integrity_reset(s) -> None:
    """Forget every sample seen (as after a restart); the counters are kept."""
    s[S_HAS_PREV] = 0.0
    for i in range(6):
        s[S_PREV + i] = 0.0
        s[S_CHANGED + i] = -math.inf
    s[S_CHECKED_T] = -math.inf
    s[S_HAS_ACC], s[S_ACC_T], s[S_ACC_G0], s[S_ACC_G1], s[S_ACC_G2] = 0.0, 0.0, 0.0, 0.0, 0.0
    s[S_HAS_PREV_V], s[S_PREV_V], s[S_PREV_VT] = 0.0, 0.0, -math.inf
    s[S_HAS_SEEN_V], s[S_SEEN_V] = 0.0, 0.0


def integrity_initial_state() -> list[float]:
    """A fresh state s: nothing seen, counters 0."""
    s = [0.0] * STATE_SIZE
    integrity_reset(s)
    return s


def imu_values_taken(s, values) -> int:
    """The sample's 6 values (gyro rad/s, accel m/s^2) kept as the previous ones; returns the bits (bit i) of
    those that are not the previous sample's (a NaN never is)."""
    changed = 0
    for i in range(6):
        if values[i] != s[S_PREV + i]:
            changed |= 1 << i
        s[S_PREV + i] = values[i]
    s[S_HAS_PREV] = 1.0
    return changed


def imu_out_of_range(s, prm, t: float, values) -> bool:
    """A value beyond its limit, or a gyro change since the last accepted sample faster than the rate change
    allows (the largest of the three; NaN if the first is, as Python's max)."""
    for i in range(6):
        if abs(values[i]) > (prm[K_MAX_RATE] if i < 3 else prm[K_MAX_ACCEL]):
            return True
    if s[S_HAS_ACC] == 0.0:
        return False
    dt = t - s[S_ACC_T]
    allowed = prm[K_MAX_RATE_CHANGE] * (dt if dt > 0.0 else 0.0) + prm[K_RATE_STEP]
    change = abs(values[0] - s[S_ACC_G0])
    d = abs(values[1] - s[S_ACC_G1])
    if d > change:
        change = d
    d = abs(values[2] - s[S_ACC_G2])
    if d > change:
        change = d
    return change > allowed


def imu_frozen(s, prm, t: float, changed: int, speed: float) -> bool:
    """Each value's last change (``changed``: this sample's bits) brought up to t (s); frozen: all three gyro or all
    three accel values repeated, or (moving faster than moving_mps) one value unchanged for stuck_s."""
    missed = t - s[S_CHECKED_T] > 0.1  # samples missed in between: what did not change then is unknown
    s[S_CHECKED_T] = t
    for i in range(6):
        if missed or changed >> i & 1:
            s[S_CHANGED + i] = t
    if (changed & 7) == 0 or (changed & 56) == 0:
        return True
    if not speed > prm[K_MOVING_MPS]:
        return False
    oldest = s[S_CHANGED]  # the earliest change, as Python's min
    for i in range(1, 6):
        c = s[S_CHANGED + i]
        if c < oldest:
            oldest = c
    return oldest < t - prm[K_STUCK_S]


def integrity_check_imu(s, prm, t: float, g0: float, g1: float, g2: float, a0: float, a1: float, a2: float,
                        speed: float, updated: bool) -> int:
    """Verdict for the sample at t (s), gyro g (rad/s), accel a (m/s^2), V (m/s): OK, SKIP, FROZEN, OUT_OF_RANGE.

    ``updated``: every IMU value was received again since the previous sample (else SKIP).
    FROZEN and OUT_OF_RANGE are counted in S_FROZEN, S_OUT_OF_RANGE.
    """
    has_prev = s[S_HAS_PREV] != 0.0
    if not updated and has_prev:
        return SKIP
    values = (g0, g1, g2, a0, a1, a2)
    changed = imu_values_taken(s, values)
    if imu_out_of_range(s, prm, t, values):
        s[S_OUT_OF_RANGE] += 1.0
        return OUT_OF_RANGE
    if not has_prev:
        for i in range(6):
            s[S_CHANGED + i] = t
        s[S_CHECKED_T] = t
    elif imu_frozen(s, prm, t, changed, speed):
        s[S_FROZEN] += 1.0
        return FROZEN
    s[S_HAS_ACC], s[S_ACC_T], s[S_ACC_G0], s[S_ACC_G1], s[S_ACC_G2] = 1.0, t, g0, g1, g2
    return OK


def integrity_speed_ok(s, prm, t: float, speed: float) -> bool:
    """False (counted in S_SPEED_JUMPS) for a wheel speed (m/s) at t (s) that jumped implausibly since the last
    accepted one and is not confirmed by the one seen before."""
    has_prev, prev, dt = s[S_HAS_PREV_V] != 0.0, s[S_PREV_V], t - s[S_PREV_VT]
    has_seen, seen = s[S_HAS_SEEN_V] != 0.0, s[S_SEEN_V]
    s[S_HAS_SEEN_V], s[S_SEEN_V] = 1.0, speed
    jump = prm[K_JUMP_MPS]
    if has_prev and 0.0 < dt < 1.0 and abs(speed - prev) > prm[K_MAX_DVDT] * dt + jump and not (
            has_seen and abs(speed - seen) <= jump):
        s[S_SPEED_JUMPS] += 1.0
        return False
    s[S_HAS_PREV_V], s[S_PREV_V], s[S_PREV_VT] = 1.0, speed, t
    return True


# every function of the checks, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (integrity_reset, imu_values_taken, imu_out_of_range, imu_frozen, integrity_check_imu,
                    integrity_speed_ok)


class InputIntegrity:
    """Per-sample checks; counters per cause (``frozen``, ``out_of_range``, ``speed_jumps``).

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    frozen = STATE.slot("frozen")
    out_of_range = STATE.slot("out_of_range")
    speed_jumps = STATE.slot("speed_jumps")

    params = ConstantsSlot(integrity_parameters)  # setting them rewrites prm in place

    def __init__(self, params: IntegrityParams | None = None) -> None:
        self.s = integrity_initial_state()
        self.prm = [0.0] * PRM_SIZE
        self.params = params or IntegrityParams()


    def reset(self) -> None:
        """Forget every sample seen; the counters are kept."""
        integrity_reset(self.s)

    def check_imu(self, t: float, gyro: Sequence[float], accel: Sequence[float], speed: float,
                  updated: bool = True) -> int:
        """Verdict for this sample's IMU values (t in s, rad/s, m/s^2, V in m/s): OK, SKIP, FROZEN or OUT_OF_RANGE.

        ``updated``: every IMU value was received again since the previous sample (else SKIP).
        """
        return integrity_check_imu(self.s, self.prm, t, gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2],
                                   speed, updated)

    def speed_ok(self, t: float, speed: float) -> bool:
        """False for a wheel speed (m/s) that jumped implausibly since the last accepted one."""
        return integrity_speed_ok(self.s, self.prm, t, speed)
