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
DEGRADED = 1 << 7  # the innovation monitor found the model and the accelerometers persistently at odds
STATUS_BITS = {
    "Valid": VALID,
    "ImuStale": IMU_STALE,
    "SpeedStale": SPEED_STALE,
    "Converging": CONVERGING,
    "WheelDisagree": WHEEL_DISAGREE,
    "Standstill": STANDSTILL,
    "InputRejected": INPUT_REJECTED,
    "Degraded": DEGRADED,
}

# which check acted on a sample (AttitudeResult.checks, the replay CSV's ``checks`` column)
CHECK_FROZEN = 1 << 0  # IMU values frozen (input_integrity)
CHECK_OUT_OF_RANGE = 1 << 1  # an IMU value beyond any motorcycle's
CHECK_SPEED_JUMP = 1 << 2  # the wheel speed jumped implausibly: not used for this sample
CHECK_GATED_X = 1 << 3  # the accelerometer axis' innovation was gated (an outlier), x, y, z
CHECK_GATED_Y = 1 << 4
CHECK_GATED_Z = 1 << 5
CHECK_INPUT_LOST = 1 << 6  # an input frame of this sample failed its E2E checks
CHECK_REPEATED = 1 << 7  # no new IMU data in this sample (one repeat): no step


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
    paper_roll: float = float("nan")  # rad, the paper's EKF (always run beside the default filter)
    paper_pitch: float = float("nan")
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s, the default filter's bias states
    checks: int = 0  # CHECK_* bits: which check acted on this sample

    @property
    def valid(self) -> bool:
        return bool(self.status & VALID)
