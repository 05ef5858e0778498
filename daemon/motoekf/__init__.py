"""motoekf: roll and pitch of a motorcycle from IMU and wheel speed, on CAN.

Frames and signs (paper, ERRATA.md): body x forward, y left, z up; Euler ZXY;
roll positive with the right side down, pitch positive nose down. All estimator
code works in SI units (rad, rad/s, m/s, m/s^2).
"""

__version__ = "0.1.0"
