"""A 5-axis IMU (no pitch-rate gyro, as the Bosch MM5.10) drives the default filter (issue 20, item 2).

Its pitch rate is the one that keeps the pitch constant at the filter's roll (theta_dot = 0 in eq. 5), the
pitch's unmeasured rate goes into the process noise (``estimator.extended.unmeasured_pitch_rate_dps``), the
lag of the wheels' dV/dt into the longitudinal R, and a fast dV/dt change (a braking onset, which a pitch gyro
would have held the pitch through) makes the output not valid until it settles. The layout is the MM7.10
example's with its pitch-rate input left out.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from motoekf.attitude_pipeline import VALID, AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import REPO_ROOT, ConfigError, load_config
from motoekf.sim.ride_simulator import simulate, write_candump_for_config

MM710 = REPO_ROOT / "config" / "mm710_abs.yaml"
AUTOMOTIVE = {"gyro_scale_error": 0.01, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.5,
              "accel_misalignment_deg": 0.5}


def _config(tmp_path, drop: tuple[str, ...], name: str, mounting: dict | None = None):
    data = yaml.safe_load(MM710.read_text())
    for key in drop:
        del data["inputs"][key]
    if mounting:
        data["imu_mounting"] = mounting
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _errors(config_path, log, ride):
    pipeline = AttitudePipeline(load_config(config_path))
    res = [r for t, a, d, e in read_log(log) if (r := pipeline.process(t, a, d, e)) is not None]
    assert len(res) == len(ride.t)
    roll = np.degrees(np.array([r.roll for r in res]) - ride.roll)[500:]
    pitch = np.degrees(np.array([r.pitch for r in res]) - ride.pitch)[500:]
    valid = np.array([bool(r.status & VALID) for r in res])[500:]
    return roll, pitch, valid


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("five")
    six = _config(tmp, (), "six.yaml")
    five = _config(tmp, ("gyro_y",), "five.yaml")
    out = {}
    for scenario in ("circuit", "urban"):
        ride = simulate(scenario, 40.0, seed=3, **AUTOMOTIVE)
        log = tmp / f"{scenario}.log"
        write_candump_for_config(ride, log, load_config(six))
        out[scenario] = (ride, log)
    return six, five, out


@pytest.mark.parametrize("scenario", ["circuit", "urban"])
def test_five_axis_roll_is_as_good_and_valid_is_honest(logs, scenario):
    six, five, rides = logs
    ride, log = rides[scenario]
    roll6, pitch6, valid6 = _errors(six, log, ride)
    roll5, pitch5, valid5 = _errors(five, log, ride)
    rms = lambda e: math.sqrt(np.mean(e ** 2))  # noqa: E731
    assert rms(roll5) < max(0.8, 1.3 * rms(roll6))
    assert rms(pitch5) < 2.0  # without a pitch gyro: worse than the 6-axis IMU's, still bounded
    assert not np.any(valid5 & ((np.abs(roll5) > 5.0) | (np.abs(pitch5) > 5.0)))
    assert valid5.mean() > 0.4
    assert not np.any(valid6 & ((np.abs(roll6) > 5.0) | (np.abs(pitch6) > 5.0)))


def test_the_missing_gyro_is_read_from_the_config(tmp_path):
    cfg = load_config(_config(tmp_path, ("gyro_y",), "five.yaml"))
    assert cfg.missing_gyro == "gyro_y" and "gyro_y" not in cfg.imu
    assert cfg.bias_ekf.unmeasured_pitch_rate == pytest.approx(math.radians(3.0))
    assert load_config(MM710).missing_gyro is None and load_config(MM710).bias_ekf.unmeasured_pitch_rate == 0.0


@pytest.mark.parametrize("drop", [("accel_x",), ("gyro_y", "gyro_z"), ("accel_z",)])
def test_only_a_single_gyro_may_be_missing(tmp_path, drop):
    with pytest.raises(ConfigError, match="is required"):
        load_config(_config(tmp_path, drop, "bad.yaml"))


def test_the_missing_gyro_must_be_the_pitch_axis(tmp_path):
    """Without the sensor's x gyro the roll rate would be missing: that is no 5-axis IMU motoekf can use."""
    with pytest.raises(ConfigError, match="pitch axis"):
        load_config(_config(tmp_path, ("gyro_x",), "bad.yaml"))
    # a sensor mounted turned by 90 deg in yaw: its x axis is the bike's pitch axis, and may be the missing one
    cfg = load_config(_config(tmp_path, ("gyro_x",), "turned.yaml", {"x": "-y", "y": "+x", "z": "+z"}))
    assert cfg.missing_gyro == "gyro_x"


@pytest.mark.numba
def test_the_compiled_kernel_replays_a_five_axis_log_alike(logs, tmp_path):
    pytest.importorskip("numba", reason="numba is not installed (the fast extra)")
    from motoekf.cli import main

    _, five, rides = logs
    _, log = rides["urban"]
    csv = {}
    for engine in ("python", "numba"):
        out = tmp_path / f"{engine}.csv"
        assert main(["replay", str(log), "--config", str(five), "--out", str(out), "--engine", engine]) == 0
        csv[engine] = out.read_text()
    assert csv["python"] == csv["numba"] and csv["python"].count("\n") > 3900


def test_cantools_mm510_dbc_drives_the_filter(tmp_path):
    """cantools' own test DBC of a Bosch MM5.10 + ABS (dbc/mm510_abs.dbc, its rate unit '°/s' in
    Latin-1), simulated in that layout by `motoekf simulate --config` and replayed: roll within 1 deg RMS, never
    valid while more than 5 deg wrong in roll or pitch."""
    from motoekf.cli import main
    from motoekf.offline.accuracy import load_csv_columns, match_times

    config = REPO_ROOT / "config" / "mm510_abs.yaml"
    log, out = tmp_path / "mm510.log", tmp_path / "est.csv"
    assert main(["simulate", "--config", str(config), "--duration", "40", "--seed", "7", "--out", str(log)]) == 0
    assert main(["replay", str(log), "--config", str(config), "--out", str(out)]) == 0
    est = load_csv_columns(out, ("t", "roll_deg", "pitch_deg", "status"))
    truth = load_csv_columns(tmp_path / "mm510.truth.csv", ("t", "roll_deg", "pitch_deg"))
    i, j = match_times(est["t"], truth["t"])
    after = est["t"][i] > est["t"][0] + 5.0
    roll = (est["roll_deg"][i] - truth["roll_deg"][j])[after]
    pitch = (est["pitch_deg"][i] - truth["pitch_deg"][j])[after]
    valid = (est["status"][i].astype(int) & 1 == 1)[after]
    assert math.sqrt(np.mean(roll ** 2)) < 1.0 and valid.mean() > 0.4
    assert not np.any(valid & ((np.abs(roll) > 5.0) | (np.abs(pitch) > 5.0)))
