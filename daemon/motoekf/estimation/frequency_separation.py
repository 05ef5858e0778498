"""Frequency-separation roll baseline (Boniolo, Savaresi & Tanelli 2009), reconstructed.

The comparison method of the paper's Fig. 8, as docs/errata.md reconstructs it: the
high-frequency roll comes from integrating the body roll rate, the low-frequency
roll from the kinematic steady-turn relation sin(phi_lf) = -V wz / g, and the two
are blended by first-order complementary filters with one crossover frequency:

    phi = HP(integral of wx) + LP(phi_lf),  HP = s tau / (1 + s tau), LP = 1 / (1 + s tau)

discretised as phi_k = a (phi_{k-1} + wx Ts) + (1 - a) phi_lf,k with a = tau / (tau + Ts).
Units: rad, rad/s, m/s, s.

The step is a plain function on a flat state vector ``s`` (S_* indices) and the constants
``prm`` (K_* indices, ``baseline_parameters``), like attitude_ekf_step.py:
``FrequencySeparationRoll`` holds ``s`` and ``prm`` and runs it as Python; numba compiles the
same source offline (``KERNEL_FUNCTIONS``, jit_compiler.jit_functions).
"""

from __future__ import annotations

import math

from ..vector_layout import VectorLayout
from .attitude_ekf import STANDARD_GRAVITY

DEFAULT_CROSSOVER_HZ = 0.02

# the flat state s
STATE = VectorLayout("S_", "STATE_SIZE", "s", """
    roll            rad     the baseline's roll
    has_prev_t      flag    there was a step since the reset
    prev_t          s       its time
    prev_wx         rad/s   its roll rate
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
(S_ROLL, S_HAS_PREV_T, S_PREV_T, S_PREV_WX) = range(4)
STATE_SIZE = 4
# end of generated STATE
STATE.verify(globals())

# the constants prm
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    crossover_hz    Hz      the complementary filter's crossover
    tau             s       1 / (2 pi crossover)
    gravity         m/s^2   gravity
    max_gap_s       s       a longer interval restarts
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_CROSSOVER_HZ, K_TAU, K_GRAVITY, K_MAX_GAP_S) = range(4)
PRM_SIZE = 4
# end of generated PRM
PRM.verify(globals())


def kinematic_roll(speed: float, yaw_rate: float, gravity: float = STANDARD_GRAVITY) -> float:
    """Steady-turn roll (rad) from V (m/s) and body yaw rate wz (rad/s): asin(clip(-V wz / g))."""
    s = -speed * yaw_rate / gravity
    return math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))


def baseline_parameters(crossover_hz: float, gravity: float = STANDARD_GRAVITY, max_gap_s: float = 0.1
                        ) -> list[float]:
    """The constants prm (K_* indices): crossover (Hz), its time constant (s), gravity (m/s^2), max gap (s).

    Raises ValueError for a crossover that is not a positive finite number.
    """
    if not (math.isfinite(crossover_hz) and crossover_hz > 0.0):
        raise ValueError(f"crossover_hz must be a positive finite number, got {crossover_hz!r}")
    return [float(crossover_hz), 1.0 / (2.0 * math.pi * crossover_hz), float(gravity), float(max_gap_s)]


def baseline_reset(s) -> None:
    """Roll back to 0 rad and no previous step: the next step starts from the kinematic roll."""
    s[S_ROLL], s[S_HAS_PREV_T] = 0.0, 0.0


def baseline_initial_state() -> list[float]:
    """A fresh state s: roll 0 rad, no step yet."""
    s = [0.0] * STATE_SIZE
    baseline_reset(s)
    return s


def baseline_step(s, prm, t: float, wx: float, wz: float, speed: float) -> float:
    """Advance to time t (s) with roll rate wx, yaw rate wz (rad/s) and V (m/s); returns roll (rad)."""
    lf = kinematic_roll(speed, wz, prm[K_GRAVITY])
    prev_t = s[S_PREV_T]
    if s[S_HAS_PREV_T] == 0.0 or not (0.0 < t - prev_t <= prm[K_MAX_GAP_S]):
        roll = lf  # start (or restart after a gap) from the kinematic roll
    else:
        ts = t - prev_t
        tau = prm[K_TAU]
        a = tau / (tau + ts)
        roll = a * (s[S_ROLL] + s[S_PREV_WX] * ts) + (1.0 - a) * lf
    s[S_ROLL], s[S_HAS_PREV_T], s[S_PREV_T], s[S_PREV_WX] = roll, 1.0, t, wx
    return roll


# every function of the step, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (kinematic_roll, baseline_reset, baseline_step)


class FrequencySeparationRoll:
    """Complementary roll estimator with a configurable crossover frequency (Hz).

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    crossover_hz = PRM.slot("crossover_hz")  # Hz
    tau = PRM.slot("tau")  # s
    gravity = PRM.slot("gravity")  # m/s^2
    max_gap_s = PRM.slot("max_gap_s")  # s
    roll = STATE.slot("roll")  # rad

    def __init__(
        self,
        crossover_hz: float = DEFAULT_CROSSOVER_HZ,
        gravity: float = STANDARD_GRAVITY,
        max_gap_s: float = 0.1,
    ) -> None:
        self.prm = baseline_parameters(crossover_hz, gravity, max_gap_s)
        self.s = baseline_initial_state()

    def reset(self) -> None:
        """Roll back to 0 rad; the next step starts from the kinematic roll."""
        baseline_reset(self.s)

    def step(self, t: float, wx: float, wz: float, speed: float) -> float:
        """Advance to time t (s) with roll rate wx, yaw rate wz (rad/s) and V (m/s); returns roll (rad)."""
        return baseline_step(self.s, self.prm, t, wx, wz, speed)
