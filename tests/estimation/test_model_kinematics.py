"""The default filter's measurement model against rigid-body kinematics it did not write.

The ride simulator builds the IMU's specific force by differentiating the IMU's position twice (a 3-D
trajectory of the contact point, the body's attitude, the IMU's place on the bike, at 1 kHz). The
default filter predicts it from eq. (6) (corrected eq. 5) at the reference point plus the lever arm
w_dot x r + w x (w x r). On a flat road with the effects eq. (6) leaves out switched off (sideslip, heave,
tyre width, suspension pitch), the two must agree to the simulator's numerical differentiation; with the
lever arm left out they must not.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from motoekf.estimation.attitude_bias_ekf import lever_arm_accel, measurement_model
from motoekf.sim.ride_simulator import G, simulate

IMU = (0.35, 0.05, 0.9)  # m, body: ahead of, left of and above the reference point


@pytest.fixture(scope="module")
def ride():
    return simulate("slalom", 20.0, seed=4, noise=False, lowpass=False, tyre_t=1e-4, heave_m=0.0,
                    sideslip_per_alat=0.0, pitch_per_accel=0.0, imu_pos=IMU, start_still_s=0.5)


def _predicted(ride, with_lever_arm: bool) -> tuple[np.ndarray, np.ndarray]:
    dt = float(ride.t[1] - ride.t[0])
    w = ride.gyro_true
    wdot = np.gradient(w, dt, axis=0)
    keep = np.arange(len(ride.t))
    keep = keep[(keep > 5) & (keep < len(ride.t) - 5) & (ride.speed > 3.0)]
    pred = []
    for k in keep:
        y, _ = measurement_model(ride.roll[k], ride.pitch[k], w[k], ride.speed[k], ride.accel[k], G)
        lever = lever_arm_accel(w[k], wdot[k], IMU) if with_lever_arm else (0.0, 0.0, 0.0)
        pred.append(np.add(y, lever))
    return np.array(pred), ride.accel_true[keep]


def test_the_ride_exercises_the_model(ride):
    assert np.degrees(np.abs(ride.roll)).max() > 25.0  # leaning both ways
    assert np.abs(ride.accel).max() > 2.0 and ride.speed.max() > 10.0
    assert np.abs(np.gradient(ride.gyro_true[:, 0], 0.01)).max() > 2.0  # roll accelerations, rad/s^2


def test_eq6_with_the_lever_arm_is_the_rigid_body_specific_force(ride):
    pred, truth = _predicted(ride, with_lever_arm=True)
    rms = np.sqrt(np.mean((pred - truth) ** 2, axis=0))
    scale = np.sqrt(np.mean((truth - truth.mean(axis=0)) ** 2, axis=0))
    assert (rms < 0.02).all(), rms  # m/s^2 per axis (measured 0.0004 / 0.002 / 0.0002)
    assert (rms < 0.02 * np.maximum(scale, 1.0)).all(), (rms, scale)


def test_without_the_lever_arm_the_model_misses(ride):
    pred, truth = _predicted(ride, with_lever_arm=False)
    rms = np.sqrt(np.mean((pred - truth) ** 2, axis=0))
    assert rms[1] > 0.3, rms  # the roll acceleration of an IMU 0.9 m up, on y (measured 0.33 / 0.81 / 0.32 m/s^2)
    assert math.isfinite(rms.sum())
