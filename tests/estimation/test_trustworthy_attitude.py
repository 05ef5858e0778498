"""The default filter's trust: faults detected, no valid output while wrong, bias steps followed.

Rides come from the simulator (`motoekf simulate`); the numbers in the bounds were measured
with the defaults (seed 11) and carry a margin; each bound is one the paper's filter, or the
default filter without its checks, fails (checked in the same test where cheap).
"""

from __future__ import annotations

import dataclasses
import math

import cantools
import numpy as np
import pytest

from motoekf.attitude_pipeline import DEGRADED, INPUT_REJECTED, VALID, AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF, lever_arm_accel, solve_attitude
from motoekf.estimation.attitude_ekf import body_rates
from motoekf.estimation.input_integrity import FROZEN, OK, OUT_OF_RANGE, SKIP, InputIntegrity
from motoekf.estimation.wheel_speed import speed_at_lean
from motoekf.offline.accuracy import load_csv_columns, match_times
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv


@pytest.fixture(scope="module")
def config():
    return load_config(DEFAULT_CONFIG)


def _ride(tmp_path_factory, scenario, duration, name=None):
    d = tmp_path_factory.mktemp(name or scenario)
    ride = simulate(scenario, duration_s=duration, seed=11)
    log, truth = d / "ride.log", d / "ride.truth.csv"
    write_candump(ride, log, load_config(DEFAULT_CONFIG).dbc_path)
    write_truth_csv(ride, truth)
    return log, truth


def _replay(config, frames):
    p = AttitudePipeline(config)
    res = [r for f in frames if (r := p.process(*f)) is not None]
    return p, res


def _errors(res, truth_path, skip_s=5.0):
    t = np.array([r.t for r in res])
    tr = load_csv_columns(truth_path, ("t", "roll_deg", "pitch_deg"))
    i, j = match_times(t, tr["t"])
    keep = t[i] - t[0] > skip_s
    i, j = i[keep], j[keep]
    roll = np.degrees([res[k].roll for k in i]) - tr["roll_deg"][j]
    paper = np.degrees([res[k].paper_roll for k in i]) - tr["roll_deg"][j]
    status = np.array([res[k].status for k in i])
    std = np.degrees([res[k].roll_std for k in i])
    return t[i] - t[0], roll, paper, status, std


def _with_gyro_step(frames, db, t0, axis="GyroX", step_dps=2.0):
    gyro = db.get_message_by_name("IMU_GYRO")
    first = frames[0][0]
    out = []
    for t, arb, data, ext in frames:
        if arb == gyro.frame_id and t - first > t0:
            v = gyro.decode(data)
            v[axis] += step_dps
            data = gyro.encode(v)
        out.append((t, arb, data, ext))
    return out


def _frozen(frames, db, t0, length_s=2.0):
    ids = {db.get_message_by_name(n).frame_id for n in ("IMU_GYRO", "IMU_ACCEL")}
    first, held, out = frames[0][0], {}, []
    for t, arb, data, ext in frames:
        if arb in ids and t0 < t - first < t0 + length_s:
            data = held.setdefault(arb, data)
        out.append((t, arb, data, ext))
    return out


@pytest.fixture(scope="module")
def circuit(tmp_path_factory):
    return _ride(tmp_path_factory, "circuit", 90.0)


def test_nominal_ride_valid_and_honest(config, circuit):
    log, truth = circuit
    _, res = _replay(config, list(read_log(log)))
    t, roll, paper, status, std = _errors(res, truth)
    valid = status & VALID > 0
    # measured on this ride: roll RMSE 0.45 deg (paper's EKF 1.0), valid 96 %, all valid samples within 3 sigma
    assert np.sqrt(np.mean(roll**2)) < 0.7
    assert np.sqrt(np.mean(roll**2)) < np.sqrt(np.mean(paper**2))
    assert valid.mean() > 0.93
    assert np.mean(np.abs(roll[valid]) <= 3 * std[valid]) >= 0.95
    assert np.median(std[valid]) <= 2 * np.sqrt(np.mean(roll**2)) + 0.1  # a sigma that says something
    assert not (valid & (np.abs(roll) > 5.0)).any()


@pytest.mark.parametrize("axis", ["GyroX", "GyroY"])
def test_gyro_bias_step_never_valid_while_wrong_and_followed(config, circuit, axis):
    log, truth = circuit
    frames = _with_gyro_step(list(read_log(log)), config.db, 40.0, axis)
    p, res = _replay(config, frames)
    t, roll, paper, status, std = _errors(res, truth)
    valid = status & VALID > 0
    assert not (valid & (np.abs(roll) > 5.0)).any()  # measured: at most 4.1-5.0 deg while valid
    # the paper's filter has no bias state: far off for the rest of the ride (measured 10-30 deg)
    assert np.abs(paper[t > 45]).max() > 8.0
    # the bias is followed: 30 s after the step the estimate is good and valid again
    late = t > 70
    assert np.sqrt(np.mean(roll[late] ** 2)) < 1.5
    assert valid[late].mean() > 0.8
    b = np.degrees(res[-1].gyro_bias)
    truth_bias = np.degrees(simulate("circuit", duration_s=1.0, seed=11).gyro_bias)
    i = 0 if axis == "GyroX" else 1
    assert abs(b[i] - truth_bias[i] - 2.0) < 0.3


def test_frozen_imu_rejected_counted_and_recovered(config, circuit):
    log, truth = circuit
    p, res = _replay(config, _frozen(list(read_log(log)), config.db, 40.0))
    t, roll, paper, status, std = _errors(res, truth)
    valid = status & VALID > 0
    frozen = (t > 40.05) & (t < 42.0)
    assert not valid[frozen].any()
    assert (status[frozen] & INPUT_REJECTED > 0).mean() > 0.95
    assert p.counters()["ImuFrozen"] >= 190  # 2 s at 100 Hz, the first repeat only skipped
    assert not (valid & (np.abs(roll) > 5.0)).any()
    after = (t > 46.0) & (t < 60.0)  # re-initialised from the measurements, settled, valid again
    # measured: valid 80 % of 46-60 s (the rest: monitor alarms in the hard braking zones, as without the fault)
    assert valid[after].mean() > 0.7 and np.abs(roll[after]).max() < 3.0


def test_accelerometer_spike_gated(config, circuit):
    log, truth = circuit
    frames = list(read_log(log))
    accel = config.db.get_message_by_name("IMU_ACCEL")
    first = frames[0][0]
    out = []
    for t, arb, data, ext in frames:
        if arb == accel.frame_id and 50.0 < t - first < 50.025:  # a kerb strike: 2 samples of +30 m/s^2 on z
            v = accel.decode(data)
            v["AccelZ"] = 30.0
            v["AccelY"] += 15.0
            data = accel.encode(v)
        out.append((t, arb, data, ext))
    p, res = _replay(config, out)
    t, roll, _, status, _ = _errors(res, truth)
    assert p.counters()["InnovationGated"] >= 2
    near = (t > 49.0) & (t < 53.0)
    assert np.abs(roll[near]).max() < 2.5  # measured 1.3 (the spike leaves no trace)
    assert not (status & DEGRADED)[near].any()


def test_paper_mode_is_the_published_filter(config, circuit):
    """estimator.model: paper drives the outputs with the paper's EKF, exactly as run beside the default."""
    log, _ = circuit
    frames = list(read_log(log))[:30000]
    _, default = _replay(config, frames)
    _, paper = _replay(dataclasses.replace(config, model="paper"), frames)
    assert [r.roll for r in paper] == [r.paper_roll for r in default]
    assert [r.pitch for r in paper] == [r.paper_pitch for r in default]


def test_lever_arm_is_the_rigid_body_formula():
    rng = np.random.default_rng(3)
    for _ in range(20):
        w, wd, r = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        expected = np.cross(wd, r) + np.cross(w, np.cross(w, r))
        np.testing.assert_allclose(lever_arm_accel(w, wd, r), expected, atol=1e-12)


def test_solve_attitude_inverts_the_model():
    g = 9.80665
    for phi, theta, psi_dot, v, vdot in ((0.5, 0.05, -0.3, 20.0, 1.0), (-0.7, -0.08, 0.4, 30.0, -6.0),
                                         (0.0, 0.1, 0.0, 0.0, 0.0)):
        w = body_rates(phi, theta, 0.0, 0.0, psi_dot)
        ekf = AttitudeBiasEKF()
        from motoekf.estimation.attitude_bias_ekf import measurement_model
        y, _ = measurement_model(phi, theta, w, v, vdot, g)
        assert ekf is not None
        est = solve_attitude(y, w, v, vdot, g)
        assert abs(est[0] - phi) < 1e-6 and abs(est[1] - theta) < 1e-6


def test_input_integrity_verdicts():
    ii = InputIntegrity()
    g, a = (0.1, 0.0, 0.2), (0.0, 0.0, 9.8)
    assert ii.check_imu(0.00, g, a, 20.0) == OK
    assert ii.check_imu(0.01, g, (0.1, 0.0, 9.8), 20.0, updated=False) == SKIP  # a frame lost: no new data
    assert ii.check_imu(0.02, g, (0.2, 0.0, 9.8), 20.0) == FROZEN  # received again, bit-identical: frozen
    assert ii.check_imu(0.03, (0.11, 0.01, 0.2), (0.3, 0.1, 9.7), 20.0) == OK
    assert ii.check_imu(0.04, (math.radians(400), 0.0, 0.0), a, 20.0) == OUT_OF_RANGE
    assert ii.check_imu(0.05, (3.0, 0.0, 0.2), (0.4, 0.1, 9.7), 20.0) == OUT_OF_RANGE  # 3 rad/s in 20 ms
    assert (ii.frozen, ii.out_of_range) == (1, 2)
    assert ii.speed_ok(0.0, 30.0) and not ii.speed_ok(0.01, 0.75) and ii.speed_ok(0.02, 30.1)
    assert ii.speed_jumps == 1


def test_dvdt_lean_rate_term(config):
    """Leaning 0 -> 45 deg in 1 s at constant 30 m/s: the wheel-derived dV/dt must stay near 0."""
    assert config.lean_rate_term  # the default
    ratio = config.wheels["front"].crown_radius_m / config.wheels["front"].radius_m
    worst = 0.0
    for k in range(101):
        roll = math.radians(45.0) * k / 100
        k_roll = 1.0 - ratio * (1.0 - math.cos(roll))
        v_wheel = 30.0 / k_roll
        dk = -ratio * math.sin(roll) * math.radians(45.0)
        vdot_wheel = -30.0 * dk / k_roll**2  # the wheel turns faster as the radius shrinks
        gyro = (math.radians(45.0), 0.0, 0.0)
        v, vdot = speed_at_lean(roll, 0.0, gyro, v_wheel, vdot_wheel, ratio, config.lean_rate_term)
        worst = max(worst, abs(vdot))
        assert abs(v - 30.0) < 1e-9
    assert worst < 1e-9
    _, vdot = speed_at_lean(math.radians(40), 0.0, (math.radians(45.0), 0, 0), 31.0, 1.5, ratio, False)
    assert abs(vdot) > 1.0  # without the term the artefact of the issue (+3.7 m/s^2 peak) is back


def test_cantools_loads_degraded_bit(config):
    msg = config.db.get_message_by_name("MOTOEKF_ATTITUDE")
    assert "Degraded" in {s.name for s in msg.signals}
    assert isinstance(config.db, cantools.database.can.Database)


def test_paper_mode_reproduces_the_replay_before_the_default_filter(tmp_path):
    """estimator.model: paper with estimator.lean_rate_term: false (and estimator.gyro_bias_motion_s: 0, the
    standstill test of then) gives, byte for byte, the replay CSV
    that motoekf wrote before the default filter and the input checks existed (reference made with 9d29fd3 on
    `motoekf simulate --scenario circuit --duration 12 --seed 3`; re-made with 9d29fd3 on 2026-12-21: the
    same bytes)."""
    import gzip

    from motoekf.cli import main
    from motoekf.config import REPO_ROOT

    log = tmp_path / "ride.log"
    assert main(["simulate", "--scenario", "circuit", "--duration", "12", "--seed", "3", "--out", str(log)]) == 0
    text = (REPO_ROOT / "config" / "motoekf.yaml").read_text()
    assert "  preset: experimental" in text
    cfg = tmp_path / "paper.yaml"
    assert "  gyro_bias_motion_s: 0.1" in text  # the previous release told rest from motion by each sample
    text = text.replace("  gyro_bias_motion_s: 0.1", "  gyro_bias_motion_s: 0.0", 1)
    cfg.write_text(text.replace("  preset: experimental", "  preset: experimental\n  model: paper\n"
                                "  lean_rate_term: false", 1).replace("dbc: ", f"dbc: {REPO_ROOT / 'dbc'}/", 1))
    out = tmp_path / "est.csv"
    assert main(["replay", str(log), "--config", str(cfg), "--out", str(out)]) == 0
    before = gzip.decompress((REPO_ROOT / "tests" / "data" / "paper_circuit_12s_seed3_before.csv.gz").read_bytes())
    old_rows = before.decode().splitlines()
    new_rows = out.read_text().splitlines()
    assert len(new_rows) == len(old_rows) == 1202
    n_old = old_rows[0].count(",") + 1  # the columns of then; the ones added since follow them
    assert [",".join(r.split(",")[:n_old]) for r in new_rows] == old_rows


def test_yaw_rate_bias_step_is_not_valid_while_wrong(config, circuit):
    """A yaw-rate bias looks like a steady turn (on a straight: a lean of atan(b V / g)); the filter settles
    in a wrong but consistent state that the innovation monitor does not see. The sustained corrections
    on the way there degrade the output (estimation/correction_monitor.py)."""
    log, truth = circuit
    frames = _with_gyro_step(list(read_log(log)), config.db, 40.0, "GyroZ", 3.0)
    _, res = _replay(config, frames)
    t, roll, _, status, _ = _errors(res, truth)
    valid = status & VALID > 0
    assert np.abs(roll[t > 45]).max() > 8.0  # the phantom lean is there (measured 9.6 deg; 14 before the yaw-rate
    # bias walk went from 0.003 to 0.02 deg/s/sqrt(s))
    assert not (valid & (np.abs(roll) > 5.0)).any()  # measured: max 2.7 deg while valid
    # without the correction monitor the same ride is valid while 10-14 deg off (measured 6.0 s)
    p = AttitudePipeline(config)
    p.corrections.params = dataclasses.replace(p.corrections.params, sigmas=math.inf)
    res = [r for f in frames if (r := p.process(*f)) is not None]
    t, roll, _, status, _ = _errors(res, truth)
    assert ((status & VALID > 0) & (np.abs(roll) > 5.0)).sum() > 100


def test_reload_with_new_gyro_bias_settings_keeps_anchoring(config, tmp_path_factory):
    """The anchor count goes with the standstill estimator it counts: a reload that builds a new one
    (another gyro_bias_motion_s) but keeps the default filter must anchor at the next standstill."""
    log, _ = _ride(tmp_path_factory, "urban", 60.0, "urban_reload")
    frames = list(read_log(log))
    old = AttitudePipeline(config)
    for f in frames:
        old.process(*f)
    assert old.gyro_bias.updates >= 2  # the urban ride stops
    new = AttitudePipeline(dataclasses.replace(config, gyro_bias_motion_s=0.2))
    taken = new.adopt_state(old)
    assert "bias_ekf" in taken and "gyro_bias" not in taken and "_anchored" not in taken
    assert new._anchored == new.gyro_bias.updates == 0


def test_an_object_assigned_to_the_pipeline_is_the_one_stepped(config, tmp_path_factory):
    """The pipeline's step runs on its objects' state vectors: assigning an object (as adopt_state does on a
    reload) rebinds them, so the new object is the one that moves, and the old one stands still."""
    from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF

    log, _ = _ride(tmp_path_factory, "urban", 60.0, "urban_reload")
    frames = list(read_log(log))
    p = AttitudePipeline(config)
    half = len(frames) // 2
    for f in frames[:half]:
        p.process(*f)
    old, new = p.bias_ekf, AttitudeBiasEKF(config.bias_ekf, gravity=config.gravity)
    before = list(old.s)
    p.bias_ekf = new
    assert p.state_vectors[2] is new.s and p.constant_vectors[2] is new.prm
    results = [r for f in frames[half:] if (r := p.process(*f)) is not None]
    assert old.s == before and new.start_time is not None
    assert results[-1].roll == new.roll
