"""The `mountain` scenario: road pace, long grades, camber, crests and dips, stops."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from motoekf.offline.accuracy import load_csv_columns
from motoekf.sim.ride_simulator import DEFAULT_DURATION_S, G, simulate, write_candump, write_truth_csv


@pytest.fixture(scope="module")
def mountain():
    return simulate("mountain", seed=11, noise=False, lowpass=False)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0], strict=True))


def test_road_pace_stops_and_braking(mountain):
    r = mountain
    assert DEFAULT_DURATION_S["mountain"] == 180.0 and r.t[-1] == pytest.approx(180.0)
    assert 20.0 < r.speed.max() <= 25.0 + 1e-6  # seed 11: 23.7
    moving = r.speed > 1.0
    assert 12.0 < np.median(r.speed[moving]) < 25.0
    stops = [(a, b) for a, b in _runs(r.speed == 0.0) if a > 300 and b - a > 200]  # > 2 s, after the start
    assert len(stops) >= 2
    # braking before corners (road pace: ~5 m/s^2), and hairpins taken slowly
    assert -5.5 < r.accel.min() < -4.5 and 2.5 < r.accel.max() < 3.5
    assert np.any(moving & (r.speed < 9.0) & (np.abs(r.roll) > math.radians(20)))


def test_long_grades_up_to_nine_percent(mountain):
    r = mountain
    assert r.grade.max() == pytest.approx(0.09, abs=0.002) and r.grade.min() == pytest.approx(-0.09, abs=0.002)
    climbs = [(b - a) / 100 for a, b in _runs(r.grade > 0.06)]
    descents = [(b - a) / 100 for a, b in _runs(r.grade < -0.06)]
    assert any(30 <= c <= 60 for c in climbs) and any(30 <= d <= 60 for d in descents)
    # the truth pitch is gravity-referenced: it includes the grade (nose up uphill), plus the
    # suspension's response to the longitudinal tyre force m (dV/dt + g sin(grade angle)), 0.4 deg
    # per m/s^2 (SimOptions.pitch_per_accel): a steady climb squats. Upright, near-constant speed:
    steady = (np.abs(r.accel) < 1.0) & (np.abs(r.roll) < math.radians(3)) & (r.speed > 10)
    err = np.degrees(r.pitch + np.arctan(r.grade))
    quasi_static = err + 0.4 * (r.accel + G * r.grade / np.sqrt(1 + r.grade**2))
    for part in (r.grade > 0.08, r.grade < -0.08, np.abs(r.grade) < 0.005):
        sel = steady & part
        # seed 11: > 400 samples each, mean residual within 0.03 deg (filter lag, 0.15 deg road excitation)
        assert sel.sum() > 300 and abs(quasi_static[sel].mean()) < 0.1 and np.abs(quasi_static[sel]).max() < 1.0
    assert err[steady & (r.grade > 0.08)].mean() < -0.3  # seed 11: -0.66 deg nose up beyond the grade
    assert np.degrees(r.pitch).min() < -5.0 and np.degrees(r.pitch).max() > 5.0


def test_crests_and_dips(mountain):
    r = mountain
    upright = (np.abs(r.roll) < math.radians(2)) & (r.speed > 10)
    az = r.accel_true[upright, 2]
    # vertical curvature: less than g over a crest, more in a dip (heave adds a few 0.1 m/s^2)
    assert az.min() < G - 1.0 and az.max() > G + 1.0


def test_camber_with_and_against_the_turn(mountain):
    r = mountain
    assert np.degrees(np.abs(r.bank)).max() == pytest.approx(6.0, abs=0.2)
    leaned = np.abs(r.roll) > math.radians(10)
    big_bank = np.abs(r.bank) > math.radians(2.5)
    into = leaned & big_bank & (np.sign(r.bank) == np.sign(r.roll))  # banked into the turn
    adverse = leaned & big_bank & (np.sign(r.bank) == -np.sign(r.roll))
    assert into.sum() > 300 and adverse.sum() > 300
    # lean relative to the road = gravity roll - bank (to the small couplings with grade and sideslip)
    diff = np.degrees(r.roll - r.roll_road - r.bank)
    assert np.max(np.abs(diff[leaned])) < 1.0
    # adverse camber: the bike leans further relative to the road than relative to gravity
    assert np.all(np.abs(r.roll_road[adverse]) > np.abs(r.roll[adverse]))
    # crowned straights: 2.5 % cross-fall, the bike upright to gravity, leaned 1.4 deg to the road
    straight = (np.abs(r.yaw_rate) < 1e-3) & (r.speed > 10)
    assert np.median(np.degrees(r.bank[straight])) == pytest.approx(math.degrees(math.atan(0.025)), abs=0.01)
    assert np.median(np.abs(np.degrees(r.roll[straight]))) < 0.3


def test_wheels_roll_on_the_road_lean(mountain):
    """The rolling radius follows the lean relative to the road, not to gravity (adverse camber)."""
    r = mountain
    adverse = (np.abs(r.roll) > math.radians(15)) & (np.sign(r.bank) == -np.sign(r.roll)) & \
        (np.abs(r.bank) > math.radians(2.5))
    assert adverse.sum() > 100
    rho, r0 = r.options["front_tyre_t"], r.options["front_radius"]
    # ABS-style wheel speed at the nominal radius = true front path speed * r0 / r_eff (no slip near constant speed)
    calm = adverse & (r.accel >= 0) & (r.accel < 0.3)  # the front tyre slips only when braking
    ratio = r.front_wheel_mps[calm] / (r.speed[calm] * np.sqrt(1 + (r.yaw_rate[calm] / r.speed[calm] * 1.42) ** 2))
    road = r0 / (r0 - rho * (1 - np.cos(r.roll_road[calm])))
    gravity = r0 / (r0 - rho * (1 - np.cos(r.roll[calm])))
    assert calm.sum() > 20
    assert np.max(np.abs(ratio - road)) < 3e-4 < np.min(np.abs(ratio - gravity))


def test_truth_csv_has_bank_and_grade(tmp_path: Path):
    r = simulate("mountain", 60.0, seed=2)
    write_truth_csv(r, tmp_path / "m.truth.csv")
    truth = load_csv_columns(tmp_path / "m.truth.csv", ("t", "roll_deg", "pitch_deg", "bank_deg", "grade_pct",
                                                         "fault"))
    np.testing.assert_allclose(truth["bank_deg"], np.degrees(r.bank), atol=1e-5)
    np.testing.assert_allclose(truth["grade_pct"], 100 * r.grade, atol=1e-5)
    assert np.all(truth["fault"] == 0)
    assert truth["grade_pct"].max() > 8.5


def test_deterministic_by_seed(tmp_path: Path):
    a, b, c = (simulate("mountain", 30.0, seed=s) for s in (5, 5, 6))
    for ride, name in ((a, "a"), (b, "b"), (c, "c")):
        write_candump(ride, tmp_path / f"{name}.log")
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    assert (tmp_path / "a.log").read_bytes() != (tmp_path / "c.log").read_bytes()
    np.testing.assert_array_equal(a.roll, c.roll)  # the road is the same; the sensors differ


def test_balanced_on_grades_while_accelerating():
    """Thin tyre, IMU at the contact point, quick lean: the specific force stays in the bike's plane.

    The lean is about the road's inclined x axis, so the balance resolves the force on the road's
    normal (the along-road acceleration on a grade lifts nothing). Seed 11, steady roll: 0.011 m/s^2
    at most (numerical derivatives); resolving (g + a_z) on the vertical instead gave 0.064.
    """
    r = simulate("mountain", 180.0, seed=11, noise=False, lowpass=False, tyre_t=0.0, imu_pos=(0.0, 0.0, 0.0),
                 lean_hz=25.0, heave_m=0.0, sideslip_per_alat=0.0, pitch_per_accel=0.0)
    calm = (r.speed > 3) & (np.abs(r.gyro_true[:, 0]) < math.radians(3))
    on_grade = calm & (np.abs(r.grade) > 0.05) & (np.abs(r.roll) > math.radians(10)) & (np.abs(r.accel) > 1.0)
    assert on_grade.sum() > 20
    assert np.abs(r.accel_true[calm, 1]).max() < 0.025
