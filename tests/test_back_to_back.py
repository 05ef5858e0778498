"""Back to back: a simulated log through the live service on a python-can `virtual` bus gives
attitude frames that decode to exactly what `motoekf replay` computes for the same log."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import can
import numpy as np
import pytest

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.attitude_frames import AttitudeFrameEncoder
from motoekf.bus.can_log import read_log
from motoekf.config import REPO_ROOT, load_config
from motoekf.offline.replay import run_frames
from motoekf.service.live_service import AttitudeService
from motoekf.sim.ride_simulator import simulate, write_candump, write_candump_for_config


def live_frames(config, log, frame_id, totals: dict | None = None) -> list[can.Message]:
    """Play every frame of the log (original timestamps kept) into the service; return what it sent.

    ``totals``, if given, receives the service's counter totals at the end."""
    channel = f"b2b-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel, bus_options={})
    service = AttitudeService(cfg)
    thread = threading.Thread(target=service.run, kwargs={"install_signals": False})
    thread.start()
    player = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        deadline = time.monotonic() + 10
        while service.bus is None and time.monotonic() < deadline:
            time.sleep(0.005)
        n_triggers = 0
        for t, arb, data, ext in read_log(log):
            player.send(can.Message(timestamp=t, arbitration_id=arb, data=data, is_extended_id=ext))
            n_triggers += arb == config.trigger_id
        deadline = time.monotonic() + 60
        while service.pipeline.stats.samples < n_triggers and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        service.request_stop()
        thread.join(10)
    try:
        got = []
        while (m := listener.recv(0.05)) is not None:
            if m.arbitration_id == frame_id:
                got.append(m)
    finally:
        player.shutdown()
        listener.shutdown()
    assert service.pipeline.stats.samples == n_triggers
    if totals is not None:
        totals.update(service.counter_totals())
    return got


def check_back_to_back(config, log, totals: dict | None = None, replay_totals: dict | None = None):
    enc = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals,
                               cycle_s=config.attitude_cycle_s)
    msg = config.db.get_message_by_name(config.attitude_message)
    names = config.attitude_signals  # our quantity -> the message's signal
    signals = [s for q, s in names.items() if q != "counter"]
    valid, imu_stale = names["valid"], names["imu_stale"]
    pipeline = AttitudePipeline(config)
    replayed = list(run_frames(pipeline, read_log(log, ids=frozenset(config.input_ids))))
    if replay_totals is not None:
        replay_totals.update(pipeline.counters())
    # the frames the live service sends for these steps: paced by the encoder (AttitudeFrameEncoder.due, in the
    # steps' bus time); a nominal ride loses none, a step beyond the rate bound would send none
    expected = [msg.decode(enc.encode(r), decode_choices=False) for r in replayed if enc.due(r.t)]
    got = [msg.decode(m.data, decode_choices=False) for m in live_frames(config, log, msg.frame_id, totals)]
    # heartbeat frames ('not valid, IMU stale': no estimator step for 0.1 s, e.g. before the first frame
    # or while this process's player thread is descheduled) may come anywhere; every other frame must
    # be the next step of the replay, in order
    j = heartbeats = 0
    for k, g in enumerate(got):
        if j < len(expected) and {s: g[s] for s in signals} == {s: expected[j][s] for s in signals}:
            j += 1
        elif g[imu_stale] == 1 and g[valid] == 0:
            heartbeats += 1
        else:
            raise AssertionError(f"live frame {k} is neither replay step {j} nor a heartbeat: {g} vs {expected[j]}")
    assert j == len(expected) > 100
    assert heartbeats < 0.05 * len(expected)
    assert sum(e[valid] for e in expected) > 0.7 * len(expected)
    return expected, got


def test_default_bus_back_to_back(tmp_path):
    config = load_config(REPO_ROOT / "config" / "motoekf.yaml")
    log = tmp_path / "ride.log"
    write_candump(simulate("urban", duration_s=25.0, seed=4), log)
    check_back_to_back(config, log)


def test_mm710_abs_bus_back_to_back(tmp_path):
    """A bus motoekf did not define: MM7.10-style IMU (three frames, offsets) and ABS speeds."""
    config = load_config(REPO_ROOT / "config" / "mm710_abs.yaml")
    log = tmp_path / "mm.log"
    write_candump_for_config(simulate("circuit", duration_s=25.0, seed=4), log, config)
    check_back_to_back(config, log)


def test_mm510_five_axis_bus_back_to_back(tmp_path):
    """A 5-axis IMU (cantools' MM5.10 + ABS test DBC, no pitch-rate gyro): live on virtual = replay."""
    config = load_config(REPO_ROOT / "config" / "mm510_abs.yaml")
    log = tmp_path / "mm510.log"
    write_candump_for_config(simulate("circuit", duration_s=25.0, seed=4), log, config)
    check_back_to_back(config, log)


def test_mm710_e2e_faults_back_to_back(tmp_path):
    """E2E faults (random payloads, a lost, a duplicated and a corrupted frame) are dropped alike."""
    import numpy as np

    config = load_config(REPO_ROOT / "config" / "mm710_abs.yaml")
    clean = tmp_path / "clean.log"
    write_candump_for_config(simulate("circuit", duration_s=25.0, seed=4), clean, config)
    frames = list(read_log(clean))
    t0 = frames[0][0]
    imu = {r.frame_id for r in config.imu.values()}
    rng = np.random.default_rng(3)
    lines = []
    for t, arb, data, _ in frames:
        dt = t - t0
        if arb in imu and 12.0 <= dt < 12.3:
            data = bytes(rng.integers(0, 256, len(data), dtype=np.uint8))
        elif arb in imu and 15.0 <= dt < 15.01:
            continue  # lost
        elif arb in imu and 16.0 <= dt < 16.01:
            data = data[:3] + bytes([data[3] ^ 0x40]) + data[4:]  # bad CRC
        lines.append(f"({t:.6f}) can0 {arb:03X}#{data.hex().upper()}\n")
        if arb in imu and 17.0 <= dt < 17.01:
            lines.append(lines[-1])  # duplicated
    log = tmp_path / "faults.log"
    log.write_text("".join(lines))
    live, replay = {}, {}
    check_back_to_back(config, log, live, replay)
    keys = ("E2eCounterErrors", "E2eCrcErrors", "E2eStatusErrors", "FramesReceived")
    assert {k: live[k] for k in keys} == {k: replay[k] for k in keys}
    assert replay["E2eCrcErrors"] > 80 and replay["E2eCounterErrors"] >= 2


VENDOR = REPO_ROOT / "tests" / "vendor" / "bike.yaml"


def test_vendor_bus_with_our_dbc_back_to_back(tmp_path):
    """Two DBCs merged (a vendor's with IMU, ABS and its own attitude message, plus ours for the
    diagnostics); the attitude goes out in the vendor's message under its signal names."""
    config = load_config(VENDOR)
    assert [p.name for p in config.dbc_paths] == ["bike.dbc", "motoekf.dbc"]
    log = tmp_path / "bike.log"
    write_candump_for_config(simulate("circuit", duration_s=25.0, seed=4), log, config)
    expected, got = check_back_to_back(config, log)
    # what the mapping lacks is not sent: the unmapped signals keep their DBC start values
    assert {g["AttSource"] for g in got} == {5} and {g["AttSpare"] for g in got} == {0}
    assert {g["AttAlive"] for g in got} == set(range(16))  # the rolling counter, 4 bits


def test_vendor_bus_accuracy_with_a_negated_roll_rate(tmp_path):
    """The vendor's roll rate has the opposite sign (scale < 0 in the config): replayed, roll is as
    accurate as on our own bus, in the vendor's attitude message (pitch in rad)."""
    from motoekf.cli import main
    from motoekf.offline.accuracy import accuracy
    from motoekf.sim.ride_simulator import write_truth_csv
    from offline.test_replay import joined

    config = load_config(VENDOR)
    ride = simulate("banked", duration_s=60.0, seed=6)
    log, truth, out = tmp_path / "bike.log", tmp_path / "bike.truth.csv", tmp_path / "bike.csv"
    write_candump_for_config(ride, log, config)
    write_truth_csv(ride, truth)
    assert main(["replay", str(log), "--config", str(VENDOR), "--out", str(out)]) == 0
    e, t = joined(out, truth)
    roll = accuracy(e["roll_deg"], t["roll_deg"])
    # measured (seed 6, 60 s): roll RMSE 0.74 deg; with the scale's sign dropped (the vendor's rate
    # taken as ours) it is 35.7 deg
    assert roll.rmse_deg < 1.2, roll
    # the frame: the same replay encoded into BIKE_ATTITUDE, pitch in rad
    enc = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals)
    msg = config.db.get_message_by_name("BIKE_ATTITUDE")
    results = list(run_frames(AttitudePipeline(config), read_log(log, ids=frozenset(config.input_ids))))
    last = msg.decode(enc.encode(results[-1]))
    assert last["PitchAngle"] == pytest.approx(results[-1].pitch, abs=1e-4)
    assert last["LeanAngle"] == pytest.approx(math.degrees(results[-1].roll), abs=0.01)


def test_mm710_abs_bus_accuracy(tmp_path):
    """End to end on the foreign bus layout: replay accuracy against the truth."""
    from motoekf.cli import main
    from motoekf.sim.ride_simulator import write_truth_csv

    config_path = REPO_ROOT / "config" / "mm710_abs.yaml"
    ride = simulate("banked", seed=6)
    log, truth = tmp_path / "mm.log", tmp_path / "mm.truth.csv"
    write_candump_for_config(ride, log, load_config(config_path))
    write_truth_csv(ride, truth)
    out = tmp_path / "mm.csv"
    assert main(["replay", str(log), "--config", str(config_path), "--out", str(out)]) == 0
    from motoekf.offline.accuracy import accuracy
    from offline.test_replay import joined

    e, t = joined(out, truth)
    roll = accuracy(e["roll_deg"], t["roll_deg"])
    base = accuracy(e["baseline_roll_deg"], t["roll_deg"])
    # measured (seed 6): default filter roll RMSE 0.68 deg (paper's EKF 0.78), baseline 1.6
    assert roll.rmse_deg < 1.3 and roll.rmse_deg < base.rmse_deg
    valid = (e["status"].astype(int) & 1) > 0
    # measured 0.89: degraded in the braking zones, where the ABS speed's derivative sits at its clip (unknown
    # dV/dt), and in banked roll-ins; never valid while more than 5 deg wrong
    assert valid.mean() > 0.85
    assert np.abs(e["roll_deg"] - t["roll_deg"])[valid].max() < 5.0


@pytest.mark.parametrize("name", ["motoekf.yaml", "mm710_abs.yaml", "mm510_abs.yaml"])
def test_check_config_accepts_shipped_configs(name, capsys):
    from motoekf.cli import main

    assert main(["check-config", str(REPO_ROOT / "config" / name)]) == 0
    assert ": OK" in capsys.readouterr().out


def test_misaligned_imu_is_corrected_by_the_config(tmp_path):
    """An IMU mounted 4 deg nose-down and 2 deg yawed: with the misalignment configured, the estimate
    is as good as for an aligned IMU; without it, pitch is off by about the misalignment."""
    import yaml

    from motoekf.cli import main
    from motoekf.offline.accuracy import accuracy
    from motoekf.sim.ride_simulator import write_truth_csv
    from offline.test_replay import joined

    default = REPO_ROOT / "config" / "motoekf.yaml"
    data = yaml.safe_load(default.read_text())
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    data["imu_misalignment_deg"] = {"pitch": 4.0, "yaw": 2.0}
    tilted = tmp_path / "tilted.yaml"
    tilted.write_text(yaml.safe_dump(data))
    ride = simulate("banked", duration_s=60.0, seed=8)
    truth = tmp_path / "t.truth.csv"
    write_truth_csv(ride, truth)
    aligned_log, tilted_log = tmp_path / "aligned.log", tmp_path / "tilted.log"
    write_candump_for_config(ride, aligned_log, load_config(default))
    write_candump_for_config(ride, tilted_log, load_config(tilted))
    results = {}
    for name, log, cfg in (("reference", aligned_log, default), ("configured", tilted_log, tilted),
                           ("ignored", tilted_log, default)):
        out = tmp_path / f"{name}.csv"
        assert main(["replay", str(log), "--config", str(cfg), "--out", str(out)]) == 0
        e, t = joined(out, truth)
        results[name] = (accuracy(e["roll_deg"], t["roll_deg"]).rmse_deg,
                         accuracy(e["pitch_deg"], t["pitch_deg"]).rmse_deg, e["pitch_deg"])
    # measured (seed 8): reference roll 0.99 / pitch 1.31 deg, configured the same to 0.005 deg
    # (sensor quantisation differs); ignored: pitch 3.9 deg higher on average
    ref, ok, bad = results["reference"], results["configured"], results["ignored"]
    assert abs(ok[0] - ref[0]) < 0.05 and abs(ok[1] - ref[1]) < 0.05, results
    assert 3.0 < float((bad[2] - ref[2]).mean()) < 5.0
