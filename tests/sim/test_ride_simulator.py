"""Tests of the ride simulator (physics, sensor chain, encoders, candump log, truth CSV)."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

import cantools
import numpy as np
import pytest

from motoekf.sim.ride_simulator import (
    DEFAULT_DBC,
    FRAME_ORDER,
    SCENARIOS,
    G,
    add_simulate_arguments,
    euler_zxy_rates_to_body,
    simulate,
    simulate_command,
    write_candump,
    write_truth_csv,
)

LINE_RE = re.compile(r"^\(\d+\.\d{6}\) can0 [0-9A-F]{3}#[0-9A-F]*$")
DT = 0.01


@pytest.fixture(scope="module")
def ideal_circuit():
    """3-minute circuit, no noise, no low-pass: the true body quantities at 100 Hz."""
    return simulate("circuit", 180.0, seed=2, noise=False, lowpass=False)


@pytest.fixture(scope="module")
def circuit():
    return simulate("circuit", 180.0, seed=5)


def _steady(ride, min_rate=0.2):
    """Samples in a steady arc: roll, yaw rate and speed constant for +-0.5 s, level road."""
    w = 50
    ok = np.ones(len(ride.t), bool)
    for x, tol in ((ride.roll, math.radians(0.3)), (ride.yaw_rate, 0.01), (ride.speed, 0.2)):
        pad = np.pad(x, w, mode="edge")
        win = np.lib.stride_tricks.sliding_window_view(pad, 2 * w + 1)
        ok &= (win.max(axis=1) - win.min(axis=1)) < tol
    return ok & (np.abs(ride.yaw_rate) > min_rate) & (np.abs(ride.grade) < 1e-6) & (np.abs(ride.bank) < 1e-6)


def test_unknown_scenario_raises():
    with pytest.raises(ValueError, match="circuit"):
        simulate("moon")
    with pytest.raises(ValueError):
        simulate("circuit", 5.0, not_an_option=1)
    assert SCENARIOS == ("circuit", "banked", "slalom", "urban", "mountain", "race", "faults")


def test_deterministic_for_a_seed(tmp_path: Path):
    a = simulate("slalom", 15.0, seed=3)
    b = simulate("slalom", 15.0, seed=3)
    c = simulate("slalom", 15.0, seed=4)
    for name in ("roll", "pitch", "gyro", "accel_meas", "front_count", "rear_edge_us", "dist_left"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.gyro, c.gyro)
    assert not np.array_equal(a.front_count, c.front_count)
    write_candump(a, tmp_path / "a.log", DEFAULT_DBC)
    write_candump(b, tmp_path / "b.log", DEFAULT_DBC)
    write_candump(c, tmp_path / "c.log", DEFAULT_DBC)
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    assert (tmp_path / "a.log").read_bytes() != (tmp_path / "c.log").read_bytes()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_any_duration(scenario):
    ride = simulate(scenario, 12.34, seed=1)
    n = int(round(12.34 * 100)) + 1
    assert len(ride.t) == n and ride.gyro.shape == (n, 3) and ride.accel_meas.shape == (n, 3)
    assert ride.t[0] == 0.0 and np.allclose(np.diff(ride.t), DT)
    for x in (ride.roll, ride.pitch, ride.speed, ride.gyro, ride.accel_meas, ride.dist_left):
        assert np.all(np.isfinite(x))
    assert ride.front_count.dtype == np.uint16 and ride.front_edge_us.dtype == np.uint32


def test_left_turn_negative_roll_positive_yaw_rate(ideal_circuit):
    r = ideal_circuit
    st = _steady(r)
    left, right = st & (r.yaw_rate > 0), st & (r.yaw_rate < 0)
    assert left.sum() > 100 and right.sum() > 100
    assert np.all(r.roll[left] < math.radians(-10)) and np.all(r.roll[right] > math.radians(10))
    assert np.all(r.gyro_true[left, 2] > 0) and np.all(r.gyro_true[right, 2] < 0)


def test_steady_arc_lean_includes_tyre_width(ideal_circuit):
    r = ideal_circuit
    st = _steady(r)
    thin = -np.arctan(r.yaw_rate * r.speed / G)[st]
    t_tyre, h = r.options["tyre_t"], r.options["cog_h"]
    real = thin + np.arcsin(t_tyre * np.sin(thin) / (h - t_tyre))
    roll = r.roll[st]
    big = np.abs(thin) > math.radians(30)
    assert big.sum() > 50
    # real lean is larger than the thin-tyre lean, by the tyre-width term
    assert np.all(np.abs(roll[big]) > np.abs(thin[big]) + math.radians(3))
    assert np.max(np.abs(roll - real)) < math.radians(0.5)
    # balanced turn: a_y small compared with the centripetal term, and it is the tyre-width residual
    centripetal = np.abs(r.yaw_rate * r.speed)[st]
    ay = r.accel_true[st, 1]
    assert np.all(np.abs(ay) < 0.25 * centripetal + 0.3)
    assert np.mean(np.sign(ay[big]) == -np.sign(r.yaw_rate[st][big])) > 0.8


def test_at_rest_and_level_accel_reads_plus_g(circuit):
    r = circuit
    rest = r.t < 1.5
    assert np.all(r.speed[rest] == 0.0)
    ideal = simulate("circuit", 3.0, seed=5, noise=False, lowpass=False)
    at_rest = ideal.accel_true[ideal.t < 1.5]
    np.testing.assert_allclose(at_rest, np.broadcast_to([0.0, 0.0, G], at_rest.shape), atol=1e-6)
    np.testing.assert_allclose(ideal.gyro_true[ideal.t < 1.5], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.accel_meas[rest].mean(axis=0), [0.0, 0.0, G], atol=0.2)
    # measured = filtered truth + bias + noise: bias is visible at rest
    np.testing.assert_allclose(r.gyro[rest].mean(axis=0), r.gyro_bias, atol=math.radians(0.15))
    assert np.all(np.abs(np.degrees(r.gyro_bias)) >= 0.2) and np.all(np.abs(np.degrees(r.gyro_bias)) <= 0.5)


def test_body_rates_satisfy_eq3(ideal_circuit):
    r = ideal_circuit
    psi = np.unwrap(r.yaw)
    d = [np.gradient(x, DT) for x in (r.roll, r.pitch, psi)]
    w = euler_zxy_rates_to_body(r.roll, r.pitch, *d)
    np.testing.assert_allclose(r.gyro[2:-2], w[2:-2], atol=6e-3)
    np.testing.assert_array_equal(r.gyro, r.gyro_true)  # ideal option: no noise, no filter
    assert np.abs(r.gyro[:, 0]).max() > 1.0  # roll rates exist (rad/s)
    assert np.abs(r.gyro[:, 1]).max() > 0.05  # pitch rates exist


def test_model_neglected_terms_present(ideal_circuit):
    r = ideal_circuit
    phi, th, v, vd, pd = r.roll, r.pitch, r.speed, r.accel, r.yaw_rate
    ay6 = np.sin(phi) * G + np.cos(phi) * pd * v
    az6 = np.cos(phi) * np.cos(th) * G + np.sin(th) * vd - np.sin(phi) * np.cos(th) * pd * v
    res_y = r.accel_true[:, 1] - ay6
    res_z = r.accel_true[:, 2] - az6
    transient = np.abs(r.gyro_true[:, 0]) > math.radians(25)
    assert transient.sum() > 200
    rms_t = float(np.sqrt(np.mean(res_y[transient] ** 2)))
    assert 0.5 < rms_t < 6.0
    # heave: vertical residual on straights at speed
    straight = (np.abs(r.yaw_rate) < 0.005) & (r.speed > 20)
    assert np.std(res_z[straight]) > 0.2
    # the measured (filtered) chain differs from the ideal one only by filter, noise and bias
    assert np.sqrt(np.mean(res_y**2)) > 0.3


def test_banked_road_roll_differs_from_road_lean():
    r = simulate("banked", 150.0, seed=1, noise=False)
    diff = np.degrees(np.abs(r.roll - r.roll_road))
    assert diff.max() > 3.0 and diff.max() < 7.0
    assert np.abs(r.grade).max() == pytest.approx(0.06, abs=0.002)
    assert np.degrees(np.abs(r.bank)).max() == pytest.approx(5.0, abs=0.2)
    assert np.degrees(r.pitch).min() < -2.5  # uphill: nose up


def test_speed_profile_braking_and_accel(circuit):
    assert circuit.accel.min() < -8.5 and circuit.accel.min() > -9.5
    assert circuit.accel.max() > 4.5 and circuit.accel.max() < 5.5
    assert circuit.speed.max() > 55
    # pitch nose down when braking
    brake = circuit.accel < -7
    assert np.all(circuit.pitch[brake] > 0)


def test_urban_full_stops():
    r = simulate("urban", 180.0, seed=1)
    still = r.speed == 0.0
    runs, cur = [], 0
    for s in still[200:]:
        cur = cur + 1 if s else 0
        runs.append(cur)
    assert max(runs) * DT > 2.5  # a stop of more than 2.5 s after the start
    stop = np.where(still)[0]
    stop = stop[stop > 300]
    assert np.all(np.diff(r.rear_count[stop].astype(int)[:50]) == 0)


def test_wheel_encoders_wrap_and_measure_speed(circuit):
    r = circuit
    for cnt, edge, radius in ((r.front_count, r.front_edge_us, 0.30), (r.rear_count, r.rear_edge_us, 0.31)):
        c = cnt.astype(np.int64)
        e = edge.astype(np.int64)
        assert np.any(np.diff(c) < 0), "tooth count must wrap at 2^16"
        assert np.any(np.diff(e) < 0), "edge time must wrap at 2^32"
        dc = np.diff(c) % 2**16
        de = np.diff(e) % 2**32
        assert dc.max() < 48  # < one revolution per 10 ms
        # speed from edges over 0.5 s windows vs truth, where moving fast
        w = 50
        k = np.arange(200, len(c) - w, 10)
        teeth = (c[k + w] - c[k]) % 2**16
        span = ((e[k + w] - e[k]) % 2**32) * 1e-6
        v_est = teeth * (2 * math.pi * radius / 48) / np.maximum(span, 1e-9)
        v_true = 0.5 * (r.speed[k] + r.speed[k + w])
        upright = (r.speed[k] > 15) & (np.abs(r.accel[k]) < 1.5) & (np.abs(r.roll_road[k]) < 0.05)
        upright &= np.abs(r.roll_road[k + w]) < 0.05
        assert upright.sum() > 5
        assert np.median(np.abs(v_est[upright] / v_true[upright] - 1)) < 0.01
        # leaned: the contact point moves round the tyre profile, the rolling radius shrinks
        leaned = (r.speed[k] > 15) & (np.abs(r.roll_road[k]) > 0.7) & (np.abs(r.roll_road[k + w]) > 0.7)
        assert leaned.sum() > 3
        assert np.all(v_est[leaned] > 1.02 * v_true[leaned])
        # edge times never lie after the sample instant (encoder clock starts at 2^32 - 60 s)
        assert np.all(de < 2**31)


def test_telemeters_give_road_roll(circuit):
    r = circuit
    est = np.arctan((r.dist_left - r.dist_right) / 0.40)
    err = est - r.roll_road
    assert np.sqrt(np.mean(err**2)) < math.radians(0.6)
    assert abs(err.mean()) < math.radians(0.05)
    ideal = simulate("banked", 30.0, noise=False)
    np.testing.assert_allclose(np.arctan((ideal.dist_left - ideal.dist_right) / 0.40), ideal.roll_road,
                               atol=1e-9)
    lean_right = r.roll_road > math.radians(20)
    assert np.all(r.dist_left[lean_right] > r.dist_right[lean_right])


def test_candump_log_format_and_decode(tmp_path: Path):
    ride = simulate("slalom", 8.0, seed=7)
    path = tmp_path / "ride.log"
    frames = write_candump(ride, path, DEFAULT_DBC)
    lines = path.read_text().splitlines()
    assert frames == len(lines) == 5 * len(ride.t)
    db = cantools.database.load_file(str(DEFAULT_DBC))
    ids = [db.get_message_by_name(n).frame_id for n in FRAME_ORDER]
    stamps = []
    got = {n: [] for n in FRAME_ORDER}
    for i, line in enumerate(lines):
        assert LINE_RE.match(line), line
        ts, chan, frame = line.split(" ")
        fid, data = frame.split("#")
        assert int(fid, 16) == ids[i % 5]
        stamps.append(float(ts[1:-1]))
        msg = db.get_message_by_frame_id(int(fid, 16))
        got[msg.name].append(msg.decode(bytes.fromhex(data)))
    stamps = np.array(stamps) - 1_700_000_000.0
    assert np.all(np.diff(stamps) > 0)
    lat = stamps.reshape(-1, 5) - ride.t[:, None]
    assert np.all(lat > 0.0001) and np.all(lat < 0.0012)
    res = {"deg": 0.005 + 1e-9, "acc": 0.0005 + 1e-9, "dist": 0.00005 + 1e-9}
    gyro = np.degrees(ride.gyro)
    for k in range(len(ride.t)):
        g, a = got["IMU_GYRO"][k], got["IMU_ACCEL"][k]
        assert max(abs(g["GyroX"] - gyro[k, 0]), abs(g["GyroY"] - gyro[k, 1]),
                   abs(g["GyroZ"] - gyro[k, 2])) <= res["deg"]
        assert max(abs(a["AccelX"] - ride.accel_meas[k, 0]), abs(a["AccelY"] - ride.accel_meas[k, 1]),
                   abs(a["AccelZ"] - ride.accel_meas[k, 2])) <= res["acc"]
        assert g["GyroCounter"] == a["AccelCounter"] == k % 16
        f, rr, o = got["WHEEL_FRONT"][k], got["WHEEL_REAR"][k], got["OPTICAL_TELEMETER"][k]
        assert f["FrontToothCount"] == ride.front_count[k] and f["FrontEdgeTime"] == ride.front_edge_us[k]
        assert rr["RearToothCount"] == ride.rear_count[k] and rr["RearEdgeTime"] == ride.rear_edge_us[k]
        assert f["FrontCounter"] == rr["RearCounter"] == k % 16
        assert abs(o["DistLeft"] - ride.dist_left[k]) <= res["dist"]
        assert abs(o["DistRight"] - ride.dist_right[k]) <= res["dist"]
    # byte-identical to cantools' own encoder on a sample of frames
    for k in range(0, len(ride.t), 97):
        msg = db.get_message_by_name("IMU_ACCEL")
        enc = msg.encode({"AccelX": ride.accel_meas[k, 0], "AccelY": ride.accel_meas[k, 1],
                          "AccelZ": ride.accel_meas[k, 2], "AccelCounter": k % 16})
        assert lines[5 * k + 4].split("#")[1] == enc.hex().upper()


def test_candump_clips_to_signal_ranges(tmp_path: Path):
    ride = simulate("slalom", 1.0, seed=1)
    ride.accel_meas[3] = [100.0, -100.0, 0.0]
    write_candump(ride, tmp_path / "clip.log", DEFAULT_DBC)
    db = cantools.database.load_file(str(DEFAULT_DBC))
    line = (tmp_path / "clip.log").read_text().splitlines()[5 * 3 + 4]
    dec = db.decode_message(0x101, bytes.fromhex(line.split("#")[1]))
    assert dec["AccelX"] == pytest.approx(32.767) and dec["AccelY"] == pytest.approx(-32.768)


def test_truth_csv_joins_on_imu_accel_timestamp(tmp_path: Path):
    ride = simulate("urban", 6.0, seed=2)
    write_candump(ride, tmp_path / "r.log", DEFAULT_DBC, t0=1_700_000_123.5)
    write_truth_csv(ride, tmp_path / "r.truth.csv", t0=1_700_000_123.5)
    accel_ts = [ln.split(" ")[0][1:-1] for ln in (tmp_path / "r.log").read_text().splitlines()
                if " 101#" in ln]
    rows = (tmp_path / "r.truth.csv").read_text().splitlines()
    assert rows[0] == "t,roll_deg,pitch_deg,yaw_deg,roll_road_deg,speed_mps,accel_mps2,bank_deg,grade_pct,fault"
    assert [r.split(",")[0] for r in rows[1:]] == accel_ts
    roll = np.array([float(r.split(",")[1]) for r in rows[1:]])
    np.testing.assert_allclose(roll, np.degrees(ride.roll), atol=1e-4)


def test_cli(tmp_path: Path, capsys):
    parser = argparse.ArgumentParser()
    add_simulate_arguments(parser)
    out = tmp_path / "x.log"
    args = parser.parse_args(["--scenario", "slalom", "--duration", "3", "--seed", "2", "--out", str(out)])
    assert simulate_command(args) == 0
    assert out.exists() and (tmp_path / "x.truth.csv").exists()
    assert "frames" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["--scenario", "moon"])
