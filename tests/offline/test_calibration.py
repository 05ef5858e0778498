"""motoekf calibrate: IMU misalignment from a simulated ride with a known one of (1.5, -2, 3) deg, and the
IMU position from a ride with the IMU where the default config does not have it.

The simulator writes a misaligned IMU through write_candump_for_config with a config that
declares the misalignment (sensor = M^T body); the calibration then reads the log with a
config that does not (or declares part of it). The misalignment tests run ``--no-position``
(the position replays the log a few times); the position tests have rides of their own.
"""

from __future__ import annotations

import io
import math
from contextlib import redirect_stdout

import numpy as np
import pytest
import yaml
from test_replay import joined

from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config, misalignment_matrix
from motoekf.offline.accuracy import accuracy
from motoekf.offline.calibration import body_samples, estimate, with_calibration
from motoekf.sim.ride_simulator import simulate, write_candump, write_candump_for_config, write_truth_csv

TRUE_DEG = (1.5, -2.0, 3.0)  # roll, pitch, yaw
DEFAULT = REPO_ROOT / "config" / "motoekf.yaml"


def config_file(path, **misalignment):
    data = yaml.safe_load(DEFAULT.read_text())
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    if misalignment:
        data["imu_misalignment_deg"] = misalignment
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("calib")
    mis = config_file(d / "mis.yaml", roll=TRUE_DEG[0], pitch=TRUE_DEG[1], yaw=TRUE_DEG[2])
    return d, mis


def misaligned_log(work, name, **sim):
    d, mis = work
    ride = simulate(sim.pop("scenario", "urban"), **sim)
    log, truth = d / f"{name}.log", d / f"{name}.truth.csv"
    write_candump_for_config(ride, log, load_config(mis))
    write_truth_csv(ride, truth)
    return ride, log, truth


def run_calibrate(*args):
    out = io.StringIO()
    with redirect_stdout(out):
        code = main(["calibrate", *map(str, args)])
    return code, out.getvalue()


def test_noise_free_ride_gives_the_misalignment(work):
    _, log, _ = misaligned_log(work, "clean", seed=1, noise=False)
    cal = estimate(body_samples(load_config(DEFAULT), log))
    # measured: 1.502, -2.001, 3.000 deg (the sensor's quantisation)
    np.testing.assert_allclose(np.degrees(cal.total), TRUE_DEG, atol=0.02)
    assert cal.stretches == 5 and cal.accel_samples > 1000  # the start and four stops (the track loops)


@pytest.fixture(scope="module")
def noisy(work):
    return misaligned_log(work, "noisy", seed=2)


def test_noisy_ride_within_the_bounds(noisy):
    """With noise, vibration and biases: yaw to 0.2 deg; roll and pitch take up the accelerometer bias."""
    ride, log, _ = noisy
    cal = estimate(body_samples(load_config(DEFAULT), log))
    roll, pitch, yaw = np.degrees(cal.total)
    # measured over seeds 1-5: yaw 2.94-3.09 deg (standard error 0.055)
    assert abs(yaw - TRUE_DEG[2]) < 0.2
    assert abs(yaw - TRUE_DEG[2]) < 4 * math.degrees(cal.std_error[2])
    # at rest an accelerometer bias b is indistinguishable from a misalignment (b/g rad, here up to
    # 0.1 m/s^2 = 0.6 deg): what is determinable is the direction the biased sensor sees +g in
    m = misalignment_matrix(*np.radians(TRUE_DEG))
    f = m.T @ np.array([0.0, 0.0, 9.80665]) + ride.accel_bias
    apparent = (math.degrees(math.asin(f[1] / np.linalg.norm(f))), math.degrees(math.atan2(-f[0], f[2])))
    # measured over seeds 1-5: within 0.06 deg of the apparent angles (0.04 roll, 0.03 pitch for seed 2)
    assert abs(roll - apparent[0]) < 0.15 and abs(pitch - apparent[1]) < 0.15, (roll, pitch, apparent)
    bias_deg = math.degrees(np.abs(ride.accel_bias).max() / 9.80665)
    assert abs(roll - TRUE_DEG[0]) < bias_deg + 0.15 and abs(pitch - TRUE_DEG[1]) < bias_deg + 0.15


def test_snippet_applied_reduces_the_replay_error(work, noisy):
    d, mis = work
    _, log, truth = noisy
    code, out = run_calibrate(log, "--no-position")
    assert code == 0
    snippet = yaml.safe_load(out)
    assert set(snippet) == {"imu_misalignment_deg"} and set(snippet["imu_misalignment_deg"]) == {"roll", "pitch", "yaw"}
    data = yaml.safe_load(DEFAULT.read_text())
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    data.update(snippet)
    calibrated = d / "calibrated.yaml"
    calibrated.write_text(yaml.safe_dump(data))
    rmse = {}
    for name, cfg in (("default", DEFAULT), ("calibrated", calibrated), ("true", mis)):
        est = d / f"{name}.csv"
        with redirect_stdout(io.StringIO()):
            assert main(["replay", str(log), "--config", str(cfg), "--out", str(est)]) == 0
        e, t = joined(est, truth)
        rmse[name] = tuple(accuracy(e[k], t[k]).rmse_deg for k in ("roll_deg", "pitch_deg"))
    # measured (seed 2): roll / pitch RMSE default 1.20 / 1.72, calibrated 0.49 / 0.33, true misalignment
    # 0.53 / 0.44 deg (the calibration also takes up the accelerometer bias at rest)
    assert rmse["calibrated"][0] < 0.6 * rmse["default"][0]
    assert rmse["calibrated"][1] < 0.4 * rmse["default"][1]
    assert rmse["calibrated"][0] < rmse["true"][0] + 0.15 and rmse["calibrated"][1] < rmse["true"][1] + 0.15


def test_configured_misalignment_is_accounted_for(work, noisy):
    """Reading the log with part of the misalignment configured: the same total, the rest as correction."""
    d, _ = work
    _, log, _ = noisy
    partial = config_file(d / "partial.yaml", roll=1.0, yaw=2.0)
    base = estimate(body_samples(load_config(DEFAULT), log))
    cfg = load_config(partial)
    cal = estimate(body_samples(cfg, log), cfg.imu_misalignment)
    np.testing.assert_allclose(np.degrees(cal.total), np.degrees(base.total), atol=0.03)
    np.testing.assert_allclose(np.degrees(cal.correction), np.degrees(base.total) - (1.0, 0.0, 2.0), atol=0.1)
    code, out = run_calibrate(log, "--config", partial, "--no-position")
    assert code == 0 and "configured 1.00, correction" in out
    printed = yaml.safe_load(out)["imu_misalignment_deg"]
    np.testing.assert_allclose([printed[k] for k in ("roll", "pitch", "yaw")], np.degrees(base.total), atol=0.02)


def test_refused_without_standstill(work, capsys):
    _, log, _ = misaligned_log(work, "rolling", scenario="circuit", duration_s=30.0, seed=1, start_still_s=0.0)
    code, out = run_calibrate(log)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 65 and out == "" and len(err) == 1 and "no usable standstill" in err[0]


def test_refused_without_straight_line_acceleration(work, capsys):
    _, log, _ = misaligned_log(work, "parked", duration_s=6.0, seed=1, start_still_s=5.0)
    code, out = run_calibrate(log)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 65 and len(err) == 1 and "no straight-line acceleration and braking" in err[0]


def test_missing_log(tmp_path, capsys):
    assert run_calibrate(tmp_path / "none.log")[0] == 66
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# --- the IMU position -------------------------------------------------------------------------------------------

AUTOMOTIVE = {"gyro_scale_error": 0.01, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.5,
              "accel_misalignment_deg": 0.5}
RAISED = (0.6, 0.0, 1.0)  # m from the rear contact; the default config has (0, 0, 0.7)


@pytest.fixture(scope="module")
def raised(work):
    """40 s of the race track (the main straight, braking into T1, the chicane, T3, T4) with the IMU at RAISED,
    the automotive IMU errors and a standstill long enough for roll and pitch, through ``motoekf calibrate``."""
    d, _ = work
    ride = simulate("race", duration_s=40.0, seed=3, imu_pos=RAISED, start_still_s=4.0, **AUTOMOTIVE)
    log = d / "raised.log"
    write_candump(ride, log)
    return log, run_calibrate(log)


def test_position_recovered(raised):
    log, (code, out) = raised
    assert code == 0
    snippet = yaml.safe_load(out)
    assert set(snippet) == {"imu_misalignment_deg", "vehicle"} and set(snippet["vehicle"]) == {"imu_position_m"}
    assert "wheel radii: the ride gives x 0.9" in out and "configured ones, within 3%" in out  # the true radii
    x, y, z = snippet["vehicle"]["imu_position_m"]
    # measured (seed 3): x 0.69, z 1.02 m (the radii fitted with it, x 0.9886: 0.70, 1.03 without), standard
    # errors 0.04 and 0.01 m, 3 replays; before the radii were fitted, seeds 1-5: x 0.63-0.79,
    # z 0.99-1.03 (x is the weaker: steady turns tell it only against the pitch, roll-ins against the sideslip)
    assert abs(z - RAISED[2]) < 0.05 and abs(x - RAISED[0]) < 0.15, (x, z)
    assert y == 0.0 and "y left at 0" in out  # on the centre line: not told apart from 0
    assert "replays" in out and "not converged" not in out


def test_wheels_larger_than_configured_are_told(work):
    """The same ride on wheels 10 % larger than the config's (0.33 / 0.341 m against 0.30 / 0.31 m): the snippet
    gives radii within 3 % of them, every other key of the wheels as configured, and the position as before.

    measured (seed 3): x 1.0873 +- 0.0037 (true 1.10; the true radii read x 0.9886: the fit is 1.1-1.3 % low on
    the simulator's rides), x 0.69 m, z 1.016 m."""
    d, _ = work
    ride = simulate("race", duration_s=40.0, seed=3, imu_pos=RAISED, start_still_s=4.0, front_radius=0.33,
                    rear_radius=0.341, **AUTOMOTIVE)
    log = d / "big_wheels.log"
    write_candump(ride, log)
    code, out = run_calibrate(log)
    assert code == 0
    vehicle = yaml.safe_load(out)["vehicle"]
    assert vehicle["front"]["radius_m"] == pytest.approx(0.33, rel=0.03)
    assert vehicle["rear"]["radius_m"] == pytest.approx(0.341, rel=0.03)
    assert (vehicle["front"]["teeth"], vehicle["front"]["crown_radius_m"]) == (48, 0.06)
    assert (vehicle["rear"]["teeth"], vehicle["rear"]["crown_radius_m"]) == (48, 0.08)
    x, _, z = vehicle["imu_position_m"]
    assert abs(z - RAISED[2]) < 0.05 and abs(x - RAISED[0]) < 0.15, (x, z)


def test_radius_scale_touches_encoder_wheels_only():
    config = load_config(DEFAULT_CONFIG)
    scaled = with_calibration(config, radius_scale=1.1)
    for name, wheel in config.wheels.items():
        assert scaled.wheels[name].radius_m == pytest.approx(1.1 * wheel.radius_m)
        assert scaled.wheels[name].crown_radius_m == wheel.crown_radius_m
    signal = load_config(REPO_ROOT / "config" / "mm710_abs.yaml")
    assert any(w is not None and w.speed is not None for w in signal.wheels.values())
    kept = with_calibration(signal, radius_scale=1.1)
    for name, wheel in signal.wheels.items():
        if wheel is not None and wheel.speed is not None:
            assert kept.wheels[name] == wheel


def test_position_without_turning_is_refused(work, capsys):
    """The first block of the urban ride: away from the stop line, a straight, braking to the next stop.

    measured: standard error x 0.21 m (z, 0.05 m, is told by the pitch of braking alone)."""
    _, log, _ = misaligned_log(work, "straight", duration_s=22.0, seed=1)
    code, out = run_calibrate(log)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 65 and out == "" and len(err) == 1, (code, out, err)
    assert "too little rotation to tell the IMU position" in err[0] and "standard error x" in err[0]
    code, out = run_calibrate(log, "--no-position")  # the misalignment alone is there
    assert code == 0 and set(yaml.safe_load(out)) == {"imu_misalignment_deg"}
