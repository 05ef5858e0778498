"""Valid only while right, on bikes that are not the simulator's default (bench/bench_validity.py).

Each ride here was flagged valid while more than 5 deg wrong before the fix named in its test
(measured with bench/bench_validity.py); the test replays it through the real pipeline and asserts
0 s valid while wrong, in roll and in pitch (offline.replay.TruthComparison).
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.estimation.gyro_bias import StandstillGyroBias
from motoekf.offline.replay import replay_log
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv


@pytest.fixture(scope="module")
def config():
    return load_config(DEFAULT_CONFIG)


def _replayed(tmp_path, config, scenario, duration, seed, **options):
    ride = simulate(scenario, duration, seed, **options)
    log, truth = tmp_path / "ride.log", tmp_path / "ride.truth.csv"
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    return replay_log(str(log), config, io.StringIO(), "-", str(truth), 5.0).accuracy


def test_noisy_biased_gyro_measured_at_standstill():
    """A gyro with 1.5 deg/s of bias and 1 deg/s of noise at rest: the standstill gives its bias.

    Before, every sample beyond 3 deg/s ended the standstill, so this one never gave an estimate.
    """
    rng = np.random.default_rng(5)
    bias = np.radians([1.5, -1.8, 1.2])
    est = StandstillGyroBias(min_s=0.5)
    for k in range(300):  # 3 s at rest, 100 Hz
        est.update(k * 0.01, bias + np.radians(1.0) * rng.standard_normal(3), True)
    assert est.updates == 1
    # the mean of about 1.6 s of samples: 1 deg/s / sqrt(160) = 0.08 deg/s; 0.3 deg/s is 4 sigma
    assert np.max(np.abs(np.degrees(np.array(est.bias) - bias))) < 0.3
    # motion still ends it: 10 deg/s of roll rate for 0.2 s
    moving = StandstillGyroBias(min_s=0.5)
    for k in range(300):
        rate = bias + (np.radians([10.0, 0.0, 0.0]) if 50 <= k % 100 < 70 else 0.0)
        moving.update(k * 0.01, rate, True)
    assert moving.updates == 0


def test_noisy_biased_gyro_never_valid_while_wrong(tmp_path, config):
    """bench_validity case gyro_bad (gyro noise 1 deg/s, bias 1-2 deg/s), circuit, seed 3.

    Before the standstill fix: no standstill bias estimate; on the straight the yaw-rate bias
    (V b_z = g roll error) held roll 8-10 deg off with roll_std below 2 deg: 8.2 s valid while
    wrong in 90 s, 9.0 s in these 30 s (valid 46 %, max |roll error| while valid 10.8 deg, measured).
    After: 0 s, valid 72 %, max |roll error| while valid 2.0 deg.
    """
    acc = _replayed(tmp_path, config, "circuit", 30.0, 3, gyro_noise_dps=1.0, gyro_bias_dps=(1.0, 2.0))
    assert acc["valid_pct"] > 60.0  # not won by never being valid (measured 72 %)
    assert acc["valid_wrong_s"] == 0.0
    assert acc["valid_wrong_pitch_s"] == 0.0
    assert acc["max_valid_error_deg"] < 5.0 and math.isfinite(acc["max_valid_error_deg"])


def test_reinitialised_mid_corner_not_valid_while_wrong(tmp_path, config):
    """bench_validity case pitchy (suspension pitch 1.2 deg per m/s^2, heave 2 cm), faults ride, seed 1.

    The IMU gap at 44.5 s re-initialises the filter at 50 deg of lean, right before a flick to the
    other side; 1 s after it (the old extended.resettle_s) the filter's gain was still high and the
    roll transient pulled it 7 deg off while valid (measured 0.16 s, max 7.4 deg). With 2 s: 0 s, max 3.6 deg.
    """
    import dataclasses

    options = {"pitch_per_accel": math.radians(1.2), "heave_m": 0.02}
    assert config.resettle_s == 2.0
    acc = _replayed(tmp_path, config, "faults", 120.0, 1, **options)
    assert acc["valid_wrong_s"] == 0.0 and acc["valid_wrong_pitch_s"] == 0.0
    assert acc["valid_pct"] > 33.0  # measured 38.4 % (39.7 % with 1 s)
    before = _replayed(tmp_path, dataclasses.replace(config, resettle_s=1.0), "faults", 120.0, 1, **options)
    assert before["valid_wrong_s"] > 0.0  # the ride still shows what the setting is for
