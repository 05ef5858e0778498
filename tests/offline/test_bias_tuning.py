"""The default filter's bank (estimation/attitude_bias_ekf_bank.py) and ``motoekf tune --model extended``."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.attitude_pipeline_step import R_CHECKS, R_STATUS
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config
from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF
from motoekf.estimation.attitude_bias_ekf_bank import AttitudeBiasEKFBank
from motoekf.estimation.attitude_result import VALID
from motoekf.estimation.jit_compiler import numba_missing_reason
from motoekf.estimation.wheel_speed import accel_long_variance, speed_at_lean
from motoekf.offline.batch_replay import run_log_batch
from motoekf.offline.bias_tuning import INPUT_KEYS, record_bias_ekf_inputs
from motoekf.offline.pipeline_bank import PipelineBank, decode_log
from motoekf.offline.tuning import add_tune_arguments, tune_command
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

pytestmark = pytest.mark.numba  # the bank runs compiled where numba is installed

KERNELS = [
    pytest.param(False, id="python"),
    pytest.param(True, id="numba", marks=pytest.mark.skipif(bool(numba_missing_reason()),
                                                            reason=numba_missing_reason() or "numba")),
]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A faults ride through the pipeline, with the default filter's inputs and outputs recorded."""
    d = tmp_path_factory.mktemp("bias_bank")
    log = d / "faults.log"
    config = load_config(DEFAULT_CONFIG)
    write_candump(simulate("faults", duration_s=70.0, seed=11), log, config.dbc_path)
    pipeline = AttitudePipeline(config)
    rows = record_bias_ekf_inputs(pipeline)
    for f in read_log(log):
        pipeline.process(*f)
    arrays = {k: np.array(v, dtype=bool if k in ("measure", "restart") else float) for k, v in rows.items()}
    return config, arrays, pipeline


def _run(bank, arrays):
    outs = []
    accepted = bank.run(**{k: arrays[k] for k in INPUT_KEYS}, on_chunk=lambda a, b, o, acc: outs.append(o.copy()),
                        chunk=700)
    return np.concatenate(outs), accepted


@pytest.mark.parametrize("compiled", KERNELS)
def test_configured_member_reproduces_the_pipeline(recorded, compiled):
    """The member with the configured parameters gives exactly the pipeline's default-filter output, every step."""
    config, arrays, pipeline = recorded
    assert arrays["measure"].sum() > 5000 and np.isfinite(arrays["anchor_bias"]).all(axis=1).sum() >= 1
    assert np.isfinite(arrays["open_until"]).any()  # the bias steps opened the bias walk
    other = dataclasses.replace(config.bias_ekf, gyro_noise=config.bias_ekf.gyro_noise * 3)
    bank = AttitudeBiasEKFBank([config.bias_ekf, other], config.gravity, compiled=compiled)
    assert bank.compiled == compiled
    out, accepted = _run(bank, arrays)
    np.testing.assert_allclose(out[:, 0, 0], arrays["roll"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[:, 1, 0], arrays["pitch"], rtol=0, atol=1e-12)
    assert np.abs(out[:, 0, 1] - arrays["roll"]).max() > 1e-4  # another member is another filter
    assert accepted.all()  # the pipeline only reports the samples the filter took
    np.testing.assert_allclose(bank.bias[0], pipeline.bias_ekf.bias, atol=1e-12)


@pytest.mark.parametrize("compiled", KERNELS)
def test_each_member_equals_a_scalar_filter_with_its_parameters(recorded, compiled):
    """Members with other noise levels = a scalar AttitudeBiasEKF fed as the pipeline feeds it (same windows)."""
    config, arrays, _ = recorded
    base = config.bias_ekf
    params = [dataclasses.replace(base, gyro_noise=base.gyro_noise * k, roll_bias_walk=base.roll_bias_walk * b,
                                  accel_noise=tuple(v * a for v in base.accel_noise))
              for k, a, b in ((0.3, 1.0, 1.0), (2.0, 0.5, 3.0), (1.0, 2.0, 0.2))]
    out, _ = _run(AttitudeBiasEKFBank(params, config.gravity, compiled=compiled), arrays)
    n = len(arrays["t"])
    for j, p in enumerate(params):
        f = AttitudeBiasEKF(p, config.gravity)
        roll = np.empty(n)
        for i in range(n):
            b = arrays["anchor_bias"][i]
            if np.isfinite(b).all():
                f.anchor_bias(b)
            g, s = arrays["gyro"][i], f.s
            v, vd = speed_at_lean(s[0], s[1], (g[0] - s[2], g[1] - s[3], g[2] - s[4]), arrays["v_wheel"][i],
                                  arrays["vdot_wheel"][i], arrays["crown"][i])
            if f.step(arrays["t"][i], g, arrays["accel"][i], v, vd, bool(arrays["measure"][i]),
                      accel_long_variance(vd, arrays["vdot_wheel"][i])):
                f.open_bias(True, False, arrays["open_until"][i][0])
                f.open_bias(False, True, arrays["open_until"][i][1])
            roll[i] = f.roll
        np.testing.assert_allclose(out[:, 0, j], roll, rtol=0, atol=1e-12)


def test_bank_refuses_no_parameters():
    with pytest.raises(ValueError, match="at least one"):
        AttitudeBiasEKFBank([])


def _cli(argv):
    parser = argparse.ArgumentParser(prog="motoekf tune")
    add_tune_arguments(parser)
    return tune_command(parser.parse_args(argv))


def test_cli_extended_end_to_end(tmp_path, capsys):
    runs = []
    for scenario, seed in (("circuit", 21), ("slalom", 22)):
        r = simulate(scenario, 25.0, seed=seed)
        log, truth = tmp_path / f"{scenario}.log", tmp_path / f"{scenario}.truth.csv"
        write_candump(r, log)
        write_truth_csv(r, truth)
        runs.append(f"{log}:{truth}")
    out = tmp_path / "out"
    rc = _cli([*runs, "--model", "extended", "--gyro-noise-grid", "0.01:0.25:3", "--accel-scale-grid", "0.5:2:3",
               "--roll-bias-walk-grid", "0.005:0.08:3", "--bias-walk-grid", "0.001:0.01:2", "--skip", "3",
               "-o", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    snippet = (out / "tune.yaml").read_text()
    assert snippet in captured.out
    ext = yaml.safe_load(snippet)["estimator"]["extended"]
    assert set(ext) == {"gyro_noise_dps_per_rt_s", "model_error_mps2", "roll_bias_walk_dps_per_rt_s",
                        "bias_walk_dps_per_rt_s", "imu_delay_s"}
    assert any(math.isclose(ext["gyro_noise_dps_per_rt_s"], g, rel_tol=1e-5) for g in (0.01, 0.05, 0.25))
    # the best is no worse than the configured filter (the configured point lies on the stage-1 grid)
    best = float(captured.out.split("objective ")[1].split(" deg^2")[0])
    configured = float(captured.out.split("configured ")[1].split(" deg")[0])
    assert math.sqrt(best) <= configured + 1e-3
    lines = (out / "tune_results.csv").read_text().splitlines()
    assert len(lines) == 1 + 9 + 6
    # the pick and the configured values through the whole pipeline: accuracy, valid share, honesty
    table = captured.out.split("through the whole pipeline")[1].splitlines()
    rows = {line.split()[0]: line.split() for line in table[2:4]}
    assert set(rows) == {"configured", "pick"}
    for row in rows.values():
        rmse, valid, within = (float(v.rstrip("°%")) for v in row[1:4])
        assert 0.0 < rmse < 2.0 and 50.0 < valid <= 100.0 and 90.0 <= within <= 100.0
    # the snippet pastes into the config format, and the filter takes those values
    data = yaml.safe_load(Path(DEFAULT_CONFIG).read_text())
    data["estimator"].setdefault("extended", {}).update(ext)
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    cfg_path = tmp_path / "tuned.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    tuned = load_config(cfg_path).bias_ekf
    assert math.isclose(math.degrees(tuned.gyro_noise), ext["gyro_noise_dps_per_rt_s"], rel_tol=1e-12)
    assert tuned.accel_noise == tuple(ext["model_error_mps2"])
    if importlib.util.find_spec("matplotlib") is not None:
        for name in ("tune_noise.png", "tune_bias_walk.png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pick_check_warns_when_the_pick_is_less_available_or_less_honest():
    from motoekf.offline.bias_tuning import PickCheck, format_pick_checks

    configured = PickCheck("configured", 0.9, 95.0, 99.5, 0.0)
    assert "note:" not in format_pick_checks([configured, PickCheck("pick", 0.8, 94.0, 99.0, 0.0)])
    for pick in (PickCheck("pick", 0.7, 60.0, 99.0, 0.0), PickCheck("pick", 0.7, 95.0, 80.0, 0.0),
                 PickCheck("pick", 0.7, 95.0, 99.0, 0.5)):
        assert "note: the pick is more accurate but less available or less honest" in format_pick_checks(
            [configured, pick])


def test_configured_member_follows_a_pipeline_restart(tmp_path):
    """A host clock stepped back restarts the pipeline (and the filter) between two steps; the bank does too."""
    config = load_config(DEFAULT_CONFIG)
    log, stepped = tmp_path / "a.log", tmp_path / "b.log"
    write_candump(simulate("circuit", duration_s=40.0, seed=3), log, config.dbc_path)
    lines = log.read_text().splitlines()
    t0 = float(lines[0].split(")")[0][1:])
    out = []
    for line in lines:
        stamp, rest = line.split(")", 1)
        t = float(stamp[1:])
        out.append(f"({t - 5.0 if t - t0 > 20.0 else t:.6f}){rest}")  # the clock steps back 5 s at 20 s
    stepped.write_text("\n".join(out) + "\n")
    pipeline = AttitudePipeline(config)
    rows = record_bias_ekf_inputs(pipeline)
    for f in read_log(stepped):
        pipeline.process(*f)
    assert pipeline.stats.clock_steps == 1
    arrays = {k: np.array(v, dtype=bool if k in ("measure", "restart") else float) for k, v in rows.items()}
    assert arrays["restart"].sum() == 1
    got, accepted = _run(AttitudeBiasEKFBank([config.bias_ekf], config.gravity, compiled=False), arrays)
    assert accepted.all()
    np.testing.assert_allclose(got[:, 0, 0], arrays["roll"], rtol=0, atol=1e-12)  # before the fix: 40 deg off


def test_cli_refuses_a_grid_outside_the_filter_and_an_unwritable_out_dir(tmp_path, capsys):
    r = simulate("circuit", 12.0, seed=5)
    log, truth = tmp_path / "c.log", tmp_path / "c.truth.csv"
    write_candump(r, log)
    write_truth_csv(r, truth)
    out = str(tmp_path / "o")
    assert _cli([f"{log}:{truth}", "--model", "extended", "--gyro-noise-grid", "1e-5:1:3", "-o", out]) == 64
    err = capsys.readouterr().err
    assert "--gyro-noise-grid: 1e-05 is outside the filter's range" in err and "Traceback" not in err
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert _cli([f"{log}:{truth}", "--model", "extended", "-o", str(blocker / "sub")]) == 73
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out-dir" in err and "cannot write there" in err


def test_tune_defaults_to_the_filter_that_drives_the_outputs(tmp_path, capsys):
    """Without --model, tune tunes the config's estimator.model (it tuned the paper's filter while the
    frames came from the extended one); --model paper still gives the paper's q, r."""
    r = simulate("circuit", 20.0, seed=23)
    log, truth = tmp_path / "c.log", tmp_path / "c.truth.csv"
    write_candump(r, log)
    write_truth_csv(r, truth)
    small = ["--gyro-noise-grid", "0.05:0.1:2", "--accel-scale-grid", "1:2:2", "--roll-bias-walk-grid", "0.02:0.04:2",
             "--bias-walk-grid", "0.003:0.006:2", "--q-grid", "1e-7:1e-5:2", "--r-grid", "10:100:2", "--kq-grid",
             "1:2:2", "--kr-grid", "1:2:2", "--skip", "3", "--no-plots", "--quiet"]
    assert _cli([f"{log}:{truth}", *small, "-o", str(tmp_path / "a")]) == 0
    picked = yaml.safe_load((tmp_path / "a" / "tune.yaml").read_text())["estimator"]
    assert "gyro_noise_dps_per_rt_s" in picked["extended"] and "q" not in picked
    assert _cli([f"{log}:{truth}", *small, "--model", "paper", "-o", str(tmp_path / "b")]) == 0
    assert "q" in yaml.safe_load((tmp_path / "b" / "tune.yaml").read_text())["estimator"]


# --- the pipeline bank ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def circuit_log(tmp_path_factory):
    """A 30 s simulated circuit: (log, truth)."""
    d = tmp_path_factory.mktemp("circuit")
    log, truth = d / "circuit.log", d / "circuit.truth.csv"
    ride = simulate("circuit", 30.0, seed=31)
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    return log, truth


@pytest.mark.parametrize("compiled", KERNELS)
def test_pipeline_bank_members_are_replays_with_their_parameters(circuit_log, compiled):
    """Every member of the bank gives, sample for sample, what motoekf replay gives with its parameters: the whole
    pipeline (monitors, std gate, status bits), not the filter alone."""
    log, _ = circuit_log
    config = load_config(DEFAULT_CONFIG)
    base = config.bias_ekf
    params = [base, dataclasses.replace(base, gyro_noise=math.radians(1.33),
                                        accel_noise=tuple(2 * a for a in base.accel_noise))]
    outs = []
    decoded = decode_log(config, log)
    n = PipelineBank(config, params, compiled=compiled).run(decoded, lambda first, res: outs.append(res.copy()))
    got = np.concatenate(outs, axis=1)
    assert n == decoded.samples == got.shape[1]
    for j, p in enumerate(params):
        replay = np.array([list(r[:10]) + [r.checks] for r in
                           run_log_batch(AttitudePipeline(dataclasses.replace(config, bias_ekf=p)), log)])
        assert np.array_equal(got[j][:, list(range(10)) + [R_CHECKS]], replay, equal_nan=True)
    status = got[:, :, R_STATUS].astype(int)
    assert (status[0] & VALID != 0).sum() != (status[1] & VALID != 0).sum()  # another member, another Valid


def test_pipeline_bank_on_a_layout_with_e2e_checks_and_faults(tmp_path):
    """config/mm710_abs.yaml (CRC, alive counters, status signals on the IMU frames) on a ride with IMU gaps,
    frozen values and time jitter: the E2E verdicts are worked out once (decode_log) and every member still
    gives replay's results (it overran its result rows where a chunk ended between a trigger and the next)."""
    from motoekf.sim.ride_simulator import write_candump_for_config

    config = load_config(REPO_ROOT / "config" / "mm710_abs.yaml")
    assert config.e2e
    log = tmp_path / "mm710.log"
    write_candump_for_config(simulate("circuit", 20.0, seed=5, faults="imu-gap,time-jitter,imu-frozen"), log, config)
    decoded = decode_log(config, log)
    assert (decoded.codes != 0).any()
    params = [config.bias_ekf, dataclasses.replace(config.bias_ekf, gyro_noise=math.radians(1.0))]
    outs = []
    n = PipelineBank(config, params, compiled=False).run(decoded, lambda first, res: outs.append(res.copy()),
                                                         chunk=1001)
    got = np.concatenate(outs, axis=1)
    for j, p in enumerate(params):
        replay = np.array([list(r[:10]) for r in
                           run_log_batch(AttitudePipeline(dataclasses.replace(config, bias_ekf=p)), log)])
        assert n == len(replay) and np.array_equal(got[j][:, :10], replay, equal_nan=True)
