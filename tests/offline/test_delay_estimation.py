"""Best-fit lag between an estimate and a reference (offline/delay_estimation.py)."""

import math

import numpy as np
import pytest

from motoekf.offline.delay_estimation import best_fit_lag, pooled_best_fit_lag, shifted


def _sine(delay_s, duration_s=30.0, rate_hz=100.0, noise=0.0, seed=0, t0=0.0):
    """Reference: a roll-like sum of sines (rad); estimate: the same delayed by delay_s, plus noise."""
    t = t0 + np.arange(int(duration_s * rate_hz)) / rate_hz

    def roll(x):
        return 0.5 * np.sin(2 * math.pi * 0.3 * x) + 0.1 * np.sin(2 * math.pi * 1.1 * x + 0.4)

    rng = np.random.default_rng(seed)
    return t, roll(t - delay_s) + noise * rng.standard_normal(len(t)), t, roll(t)


def test_shifted_interpolates_and_keeps_nans_out():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    x = np.array([0.0, 10.0, math.nan, 30.0])
    got = shifted(t, x, np.array([-0.1, 0.0, 0.5, 1.0, 1.5, 3.0, 3.1]))
    assert got[1] == 0.0 and got[2] == 5.0 and got[3] == 10.0 and got[5] == 30.0
    assert np.isnan(got[[0, 4, 6]]).all()  # outside, next to the NaN, outside


def test_known_delay_is_recovered_to_1_ms():
    fit = best_fit_lag(*_sine(0.035))
    assert abs(fit.lag_s - 0.035) < 0.001
    assert not fit.on_edge
    assert fit.rmse_at_lag < 0.01 * fit.rmse_at_0
    # off the grid points (35 ms is 14 steps of 2.5 ms): 36.2 ms, found by the parabolic refinement
    fit = best_fit_lag(*_sine(0.0362))
    assert abs(fit.lag_s - 0.0362) < 0.001
    assert abs(fit.lag_s - 0.0375) > 0.0005 and abs(fit.lag_s - 0.035) > 0.0005  # not a grid point


def test_noise_costs_little():
    fit = best_fit_lag(*_sine(0.035, noise=math.radians(0.5), seed=1))
    assert abs(fit.lag_s - 0.035) < 0.001
    # what is left is the noise, halfway between two samples (3.5 samples shift): std sqrt(0.5^2 + 0.5^2)
    assert fit.rmse_at_lag == pytest.approx(math.radians(0.5) * math.sqrt(0.5), rel=0.05)
    assert fit.rmse_at_0 > fit.rmse_at_lag


def test_optimum_on_the_edge_is_reported():
    fit = best_fit_lag(*_sine(0.3))  # beyond the 0.15 s grid
    assert fit.on_edge and fit.lag_s == pytest.approx(0.15)
    fit = best_fit_lag(*_sine(-0.02))  # the estimate leads: 0 is the edge
    assert fit.on_edge and fit.lag_s == 0.0
    assert fit.rmse_at_lag == fit.rmse_at_0


def test_runs_are_pooled():
    a = _sine(0.030, duration_s=20.0)
    b = _sine(0.040, duration_s=20.0, t0=100.0)
    pooled = pooled_best_fit_lag([a, b])
    assert pooled.n_samples == best_fit_lag(*a).n_samples + best_fit_lag(*b).n_samples
    assert abs(pooled.lag_s - 0.035) < 0.001  # equal weights: the middle
    # a gap (NaN estimates) takes those samples out, not the run
    t, est, tr, ref = a
    est = est.copy()
    est[500:600] = math.nan
    fit = best_fit_lag(t, est, tr, ref)
    assert abs(fit.lag_s - 0.030) < 0.001 and fit.n_samples < best_fit_lag(*a).n_samples - 100


def test_bad_input_is_refused():
    t, est, tr, ref = _sine(0.035, duration_s=2.0)
    with pytest.raises(ValueError, match="equal length"):
        best_fit_lag(t, est[:-1], tr, ref)
    with pytest.raises(ValueError, match="lag grid"):
        best_fit_lag(t, est, tr, ref, step_s=0.0)
    with pytest.raises(ValueError, match="no reference sample"):
        best_fit_lag(t, np.full_like(est, math.nan), tr, ref)
