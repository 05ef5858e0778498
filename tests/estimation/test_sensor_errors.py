"""The default filter's sensor-error terms against independent Monte-Carlo sampling, and imu_spec's derivation.

Each variance formula of attitude_bias_ekf_step (rate-proportional gyro noise through eq. (5), the lever
arm's error for an uncertain IMU position, the accelerometer's scale-factor and cross-axis terms) is
checked against the spread of the very quantity it describes, computed by other code: the lever-arm
term of attitude_bias_ekf.lever_arm_accel and the Euler rates of eq. (5) with sampled sensor matrices.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.config.loader import imu_delay_s
from motoekf.estimation import attitude_bias_ekf_step as step
from motoekf.estimation.attitude_bias_ekf import lever_arm_accel
from motoekf.estimation.attitude_ekf import euler_rates

N = 20000


def test_lever_arm_variance_is_the_spread_of_the_lever_arm_term():
    rng = np.random.default_rng(1)
    for _ in range(5):
        w, wdot = rng.normal(scale=1.5, size=3), rng.normal(scale=4.0, size=3)
        sd = rng.uniform(0.05, 0.4)
        samples = np.array([lever_arm_accel(w, wdot, rng.normal(scale=sd, size=3)) for _ in range(N)])
        want = samples.var(axis=0)
        got = step.lever_arm_variance(*w, *wdot, sd * sd)
        np.testing.assert_allclose(got, want, rtol=0.05)


def test_rate_error_variance_is_the_spread_of_the_euler_rates():
    """Gyro matrix I + E, E's diagonal ~ N(0, scale^2), off-diagonal ~ N(0, cross^2): the roll and pitch rate
    errors of eq. (5) have the variances rate_error_variance gives."""
    rng = np.random.default_rng(2)
    scale, cross = 0.01, math.radians(0.5)
    for _ in range(5):
        phi, theta = rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.3)
        w = rng.normal(scale=1.0, size=3)
        true = np.array(euler_rates(phi, theta, *w)[:2])
        errs = []
        for _ in range(N):
            e = rng.normal(scale=cross, size=(3, 3))
            np.fill_diagonal(e, rng.normal(scale=scale, size=3))
            errs.append(np.array(euler_rates(phi, theta, *((np.eye(3) + e) @ w))[:2]) - true)
        want = np.var(errs, axis=0)
        got = step.rate_error_variance(phi, theta, *w, scale * scale, cross * cross)
        np.testing.assert_allclose(got, want, rtol=0.06)


def test_accel_error_variance_is_the_spread_of_the_specific_force():
    rng = np.random.default_rng(3)
    scale, cross = 0.01, math.radians(0.5)
    a = np.array([2.0, -9.0, 16.0])
    errs = []
    for _ in range(N):
        e = rng.normal(scale=cross, size=(3, 3))
        np.fill_diagonal(e, rng.normal(scale=scale, size=3))
        errs.append(e @ a)
    np.testing.assert_allclose(step.accel_error_variance(*a, scale * scale, cross * cross), np.var(errs, axis=0),
                               rtol=0.05)


def test_imu_spec_defaults_become_the_filter_s_constants():
    """The derivation, number by number, from the datasheet values of the default config."""
    config = load_config(DEFAULT_CONFIG)
    spec, p = config.imu_spec, config.bias_ekf
    assert p.gyro_noise == pytest.approx(math.radians(spec["gyro_noise_density_dps_per_rt_hz"]))
    assert p.bias_walk == pytest.approx(math.radians(spec["gyro_bias_drift_dps_per_rt_s"]))
    assert p.initial_bias_std == pytest.approx(math.radians(spec["gyro_turn_on_bias_dps"]))
    # the standstill anchor: the mean of white noise of that density over the shortest standstill used
    assert p.standstill_bias_std == pytest.approx(
        math.radians(spec["gyro_noise_density_dps_per_rt_hz"]) / math.sqrt(config.gyro_bias_min_s))
    assert p.gyro_scale_error == pytest.approx(spec["gyro_scale_error_pct"] / 100.0)
    assert p.accel_cross_axis == pytest.approx(math.radians(spec["accel_misalignment_deg"]))
    assert p.accel_bias_std == pytest.approx(spec["accel_bias_mps2"])
    # a 2nd-order Butterworth at 7 Hz delays by sqrt(2) / (2 pi 7 Hz) = 32.2 ms
    assert p.output_lead_s == pytest.approx(imu_delay_s(spec["bandwidth_hz"])) and p.output_lead_s == pytest.approx(
        0.03215, abs=1e-5)
    assert config.monitor.gyro_scale_error == p.gyro_scale_error


def test_imu_spec_is_read_and_refused_with_its_key(tmp_path):
    from motoekf.config import ConfigError

    text = Path(DEFAULT_CONFIG).read_text().replace("gyro_scale_error_pct: 1.0", "gyro_scale_error_pct: 2.5")
    text = text.replace("dbc: motoekf.dbc", f"dbc: {load_config(DEFAULT_CONFIG).dbc_path}")
    good = tmp_path / "good.yaml"
    good.write_text(text)
    assert load_config(good).bias_ekf.gyro_scale_error == pytest.approx(0.025)
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("gyro_scale_error_pct: 2.5", "gyro_scale_error_pct: 50"))
    with pytest.raises(ConfigError, match=r"imu_spec\.gyro_scale_error_pct"):
        load_config(bad)
    bad.write_text(text.replace("bandwidth_hz: 7.0", "bandwdth_hz: 7.0"))
    with pytest.raises(ConfigError, match="bandwdth_hz"):
        load_config(bad)


def _settled_roll_std(rate_hz: float, model_error_time_s: float) -> float:
    """The default filter's roll std after 20 s of a bike riding straight at 10 m/s, level, ideal sensors."""
    from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF, BiasEkfParams

    ekf = AttitudeBiasEKF(BiasEkfParams(model_error_time_s=model_error_time_s, accel_bias_std=0.0))
    ts = 1.0 / rate_hz
    for k in range(int(20.0 * rate_hz)):
        ekf.step(k * ts, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665), 10.0, 0.0)
    return ekf.roll_std


def test_model_error_counts_per_unit_time():
    """A 200 or 400 Hz bus does not claim more certainty than a 100 Hz one: R per sample = model_error^2 *
    max(1, model_error_time_s / Ts). Counted per sample, the settled roll std falls with the rate (measured:
    0.0200, 0.0189, 0.0183 rad at 100, 200, 400 Hz; 0.0200 at all three per unit time)."""
    at_100 = _settled_roll_std(100.0, 0.01)
    for rate in (200.0, 400.0):
        assert _settled_roll_std(rate, 0.01) / at_100 == pytest.approx(1.0, abs=0.002)
    assert _settled_roll_std(200.0, 0.0) / _settled_roll_std(100.0, 0.0) < 0.96
    assert _settled_roll_std(400.0, 0.0) / _settled_roll_std(100.0, 0.0) < 0.93
    assert load_config(DEFAULT_CONFIG).bias_ekf.model_error_time_s == 0.01
