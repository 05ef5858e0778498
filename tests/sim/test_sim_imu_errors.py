"""Optional simulator realism: IMU scale/misalignment, bias walk and ramp, quantisation, engine
order, other ECU rates, the race scenario and `motoekf simulate --option/--rate/--imu`."""

from __future__ import annotations

import argparse
import hashlib
import io
import math
from pathlib import Path

import numpy as np
import pytest

from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline.accuracy import load_csv_columns
from motoekf.offline.replay import replay_log
from motoekf.sim.ride_simulator import (
    FRAME_ORDER,
    IMU_PRESETS,
    SimOptions,
    add_simulate_arguments,
    check_ride_arguments,
    parse_option,
    ride_options,
    simulate,
    write_candump,
    write_truth_csv,
)

# sha256 of simulate("circuit", 10.0, seed=1).gyro.tobytes(), computed before the new options existed:
# the default options must leave a ride bit for bit as it was
DEFAULT_CIRCUIT_GYRO_SHA256 = "4909a6dafa0b72ccd4621c08d4618cb639dcdfba9e5db391bbd33cac6d3b6008"
IDEAL = {"noise": False, "lowpass": False}


def test_default_options_leave_the_ride_unchanged():
    ride = simulate("circuit", 10.0, seed=1)
    assert hashlib.sha256(np.ascontiguousarray(ride.gyro).tobytes()).hexdigest() == DEFAULT_CIRCUIT_GYRO_SHA256
    assert ride.gyro_drift.size == 0
    np.testing.assert_array_equal(ride.gyro_matrix, np.eye(3))
    np.testing.assert_array_equal(ride.accel_matrix, np.eye(3))
    # the explicit defaults of the new options are the same ride
    same = simulate("circuit", 10.0, seed=1, vibration_gyro_dps=0.5, engine_idle_hz=20.0, engine_hz_per_mps=1.5,
                    fs_out=100.0, gyro_scale_error=0.0, gyro_bias_ramp_dps=(0.0, 0.0, 0.0))
    np.testing.assert_array_equal(same.gyro, ride.gyro)
    np.testing.assert_array_equal(same.accel_meas, ride.accel_meas)


def _fit_matrix(measured: np.ndarray, true: np.ndarray) -> np.ndarray:
    """M minimising |measured - true M^T| (least squares): measured = M @ true per sample."""
    mt, *_ = np.linalg.lstsq(true, measured, rcond=None)
    return mt.T


@pytest.mark.parametrize(("kind", "scale", "mis_deg"), [("gyro", 0.01, 0.5), ("accel", 0.02, 1.0)])
def test_scale_and_misalignment_are_a_sensor_matrix(kind, scale, mis_deg):
    ride = simulate("slalom", 20.0, seed=3, **IDEAL, **{f"{kind}_scale_error": scale,
                                                         f"{kind}_misalignment_deg": mis_deg})
    measured, true = (ride.gyro, ride.gyro_true) if kind == "gyro" else (ride.accel_meas, ride.accel_true)
    m = _fit_matrix(measured, true)
    assert np.max(np.abs(measured - true @ m.T)) < 1e-9
    np.testing.assert_allclose(m, ride.gyro_matrix if kind == "gyro" else ride.accel_matrix, atol=1e-9)
    diag = np.abs(np.diag(m) - 1.0)
    off = np.abs(m - np.diag(np.diag(m)))[~np.eye(3, dtype=bool)]
    assert np.all(diag >= 0.5 * scale - 1e-9) and np.all(diag <= scale + 1e-9)
    b = math.radians(mis_deg)
    assert np.all(off >= 0.5 * b - 1e-9) and np.all(off <= b + 1e-9)
    # the other sensor is untouched
    other = (ride.accel_meas, ride.accel_true) if kind == "gyro" else (ride.gyro, ride.gyro_true)
    np.testing.assert_array_equal(*other)


def test_imu_errors_leave_the_main_random_stream_alone():
    base = simulate("slalom", 10.0, seed=2)
    err = simulate("slalom", 10.0, seed=2, **IMU_PRESETS["automotive"])
    for name in ("roll", "front_count", "rear_edge_us", "dist_left", "gyro_bias", "accel_bias"):
        np.testing.assert_array_equal(getattr(base, name), getattr(err, name))
    assert not np.array_equal(base.gyro, err.gyro)
    lsb = math.radians(0.01)
    np.testing.assert_allclose(err.gyro / lsb, np.round(err.gyro / lsb), atol=1e-6)
    np.testing.assert_allclose(err.accel_meas / 0.01, np.round(err.accel_meas / 0.01), atol=1e-6)


def test_bias_ramp_and_walk():
    ramp = simulate("circuit", 12.0, seed=1, **IDEAL, gyro_bias_ramp_dps=(0.0, 0.5, 1.5), gyro_bias_ramp_s=(2.0, 8.0))
    d = np.degrees(ramp.gyro - ramp.gyro_true)
    t = ramp.t
    assert np.max(np.abs(d[t <= 2.0])) < 1e-9
    np.testing.assert_allclose(d[t >= 8.0], np.tile([0.0, 0.5, 1.5], ((t >= 8.0).sum(), 1)), atol=1e-9)
    mid = np.argmin(np.abs(t - 5.0))
    np.testing.assert_allclose(d[mid], [0.0, 0.25, 0.75], atol=1e-9)
    walk = simulate("circuit", 60.0, seed=1, **IDEAL, gyro_bias_walk_dps=0.01)
    drift = np.degrees(walk.gyro - walk.gyro_true)
    np.testing.assert_allclose(drift, np.degrees(walk.gyro_drift), atol=1e-12)
    assert np.all(drift[0] == 0.0)
    # a random walk: the increments' spread is sigma sqrt(dt), independent between axes
    inc = np.diff(drift, axis=0)
    np.testing.assert_allclose(inc.std(axis=0), 0.01 * math.sqrt(0.01), rtol=0.1)


def test_engine_order_and_gyro_vibration():
    kw = {"lowpass": False, "seed": 4}
    base = simulate("circuit", 8.0, **kw)
    none = simulate("circuit", 8.0, vibration_gyro_dps=0.0, **kw)
    other = simulate("circuit", 8.0, engine_idle_hz=30.0, engine_hz_per_mps=3.0, **kw)
    np.testing.assert_array_equal(base.gyro_bias, none.gyro_bias)
    assert np.std(base.gyro[:, 0] - none.gyro[:, 0]) > math.radians(0.2)
    assert not np.array_equal(base.accel_meas, other.accel_meas)


@pytest.mark.parametrize("fs", [50.0, 200.0])
def test_other_rates_replay(tmp_path: Path, fs):
    ride = simulate("circuit", 30.0, seed=3, fs_out=fs)
    n = int(round(30.0 * fs)) + 1
    assert len(ride.t) == n and ride.gyro.shape == (n, 3) and ride.front_count.shape == (n,)
    assert np.allclose(np.diff(ride.t), 1.0 / fs)
    log, truth = tmp_path / "r.log", tmp_path / "r.truth.csv"
    assert write_candump(ride, log) == n * len(FRAME_ORDER)
    write_truth_csv(ride, truth)
    assert len(truth.read_text().splitlines()) == n + 1
    stamps = np.array([float(line[1:18]) for line in log.read_text().splitlines()])
    assert np.all(np.diff(stamps) > 0)  # every cycle's frames in order, within its cycle
    cycle = stamps.reshape(n, len(FRAME_ORDER))
    assert np.all(cycle[:, -1] - ride.t - cycle[0, 0] + ride.t[0] < 1.0 / fs)
    summary = replay_log(str(log), load_config(DEFAULT_CONFIG), io.StringIO(), "-", str(truth), 5.0)
    acc = summary.accuracy
    assert acc is not None and acc["valid_pct"] > 10.0
    assert acc["output_roll"].rmse_deg < 2.0


def test_bad_rates_and_faults_at_other_rates():
    for fs in (30.0, 0.0, -100.0, 1500.0, float("nan")):
        with pytest.raises(ValueError, match="fs_out"):
            simulate("circuit", 2.0, fs_out=fs)
    with pytest.raises(ValueError, match="100 Hz"):
        simulate("circuit", 5.0, faults="imu-gap", fs_out=200.0)
    with pytest.raises(ValueError, match="100 Hz"):
        simulate("faults", 5.0, fs_out=50.0)
    with pytest.raises(ValueError, match="gyro_bias_ramp_s"):
        simulate("circuit", 2.0, gyro_bias_ramp_dps=(0, 0, 1.0), gyro_bias_ramp_s=(5.0, 5.0))


def test_race_lean_and_speed():
    ride = simulate("race", seed=1, noise=False, lowpass=False)
    assert ride.t[-1] == pytest.approx(120.0)
    lean = np.degrees(np.abs(ride.roll)).max()
    assert 55.0 <= lean <= 61.0, lean
    assert 67.0 <= ride.speed.max() <= 73.0, ride.speed.max()
    assert ride.accel.min() < -10.0  # hard braking, ~11 m/s^2


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_simulate_arguments(parser)
    return parser.parse_args(list(argv))


def test_option_parsing():
    assert parse_option("gyro_scale_error=0.01") == ("gyro_scale_error", 0.01)
    assert parse_option("imu_pos=0.3,0,0.9") == ("imu_pos", (0.3, 0.0, 0.9))
    assert parse_option("noise=false") == ("noise", False)
    assert parse_option("teeth=60") == ("teeth", 60)
    for bad in ("nope=1", "imu_pos=1,2", "teeth=x", "noise=maybe", "lowpass_hz", "gyro_scale_error=nan"):
        with pytest.raises(ValueError, match="--option") as err:
            parse_option(bad)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="valid names: noise, lowpass"):
        parse_option("nope=1")
    opts = ride_options(_args("--imu", "automotive", "--rate", "200", "--option", "gyro_lsb_dps=0.02"))
    assert opts == {**IMU_PRESETS["automotive"], "fs_out": 200.0, "gyro_lsb_dps": 0.02}
    SimOptions(**opts)
    assert check_ride_arguments(_args("--rate", "30")).startswith("--rate")
    assert "100 Hz" in check_ride_arguments(_args("--rate", "200", "--scenario", "faults"))
    assert check_ride_arguments(_args("--rate", "50", "--option", "imu_pos=0.3,0,0.9")) is None


def test_simulate_command_options(tmp_path: Path, capsys):
    out = tmp_path / "r.log"
    assert main(["simulate", "--duration", "3", "--rate", "200", "--imu", "automotive",
                 "--option", "imu_pos=0.3,0,0.9", "--out", str(out)]) == 0
    truth = load_csv_columns(tmp_path / "r.truth.csv", ("t", "roll_deg"))
    assert len(truth["t"]) == 601
    assert len(out.read_text().splitlines()) == 601 * len(FRAME_ORDER)
    capsys.readouterr()
    assert main(["simulate", "--duration", "2", "--option", "bogus=1", "--out", str(tmp_path / "x.log")]) == 64
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("motoekf: --option: unknown option 'bogus'") and "fs_out" in err
    assert not (tmp_path / "x.log").exists()
