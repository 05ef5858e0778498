"""One estimator step's result and its status bits: what the pipeline produces and the bus encodes.

Plain values in SI units (rad, m/s, m/s^2, s); no I/O.
"""

from __future__ import annotations

from typing import NamedTuple

# status bits, in the order of the DBC's 1-bit signals of MOTOEKF_ATTITUDE
VALID = 1 << 0
IMU_STALE = 1 << 1
SPEED_STALE = 1 << 2
CONVERGING = 1 << 3
WHEEL_DISAGREE = 1 << 4
STANDSTILL = 1 << 5
INPUT_REJECTED = 1 << 6
STATUS_BITS = {
    "Valid": VALID,
    "ImuStale": IMU_STALE,
    "SpeedStale": SPEED_STALE,
    "Converging": CONVERGING,
    "WheelDisagree": WHEEL_DISAGREE,
    "Standstill": STANDSTILL,
    "InputRejected": INPUT_REJECTED,
}


class AttitudeResult(NamedTuple):
    """One estimator step. Angles in rad, speed in m/s, dV/dt in m/s^2, t in s (host time)."""

    t: float
    roll: float
    pitch: float
    roll_std: float
    pitch_std: float
    speed: float
    accel: float
    baseline_roll: float
    status: int
    nis: float  # normalised innovation squared of this step (chi-square, 3 dof, when consistent)
    innovation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # measured - predicted specific force, m/s^2

    @property
    def valid(self) -> bool:
        return bool(self.status & VALID)
