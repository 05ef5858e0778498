"""Estimation room: the paper's EKF, its bank, wheel speed, gyro bias, frequency separation.

Pure code in SI units (rad, rad/s, m/s, m/s^2, s); no I/O; imports nothing else of motoekf.
"""
