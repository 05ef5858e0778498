"""The default filter's bank (offline/attitude_bias_ekf_bank.py) and ``motoekf tune --model extended``."""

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
from motoekf.estimation.attitude_result import CHECK_GATED_X, CHECK_GATED_Y, CHECK_GATED_Z, CHECK_REPEATED, VALID
from motoekf.estimation.wheel_speed import accel_long_variance, speed_at_lean
from motoekf.offline.attitude_bias_ekf_bank import AttitudeBiasEKFBank
from motoekf.offline.batch_replay import run_log_batch
from motoekf.offline.bias_tuning import (
    TIE_TOLERANCE,
    Score,
    Targets,
    edge_side,
    format_summary,
    pick,
    score_members,
    tune_bias_ekf,
    tune_run,
    widen_edges,
    widened,
)
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.offline.pipeline_bank import PipelineBank, decode_log
from motoekf.offline.tune_command import add_tune_arguments, tune_command
from motoekf.offline.tuning import (
    INPUT_KEYS,
    RunSpec,
    extract_run,
    log_grid,
    record_bias_ekf_inputs,
)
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
             "1:2:2", "--kr-grid", "1:2:2", "--skip", "3", "--no-plots", "--quiet", "--max-widen", "0"]
    assert _cli([f"{log}:{truth}", *small, "-o", str(tmp_path / "a")]) == 0
    picked = yaml.safe_load((tmp_path / "a" / "tune.yaml").read_text())["estimator"]
    assert "gyro_noise_dps_per_rt_s" in picked["extended"] and "q" not in picked
    assert _cli([f"{log}:{truth}", *small, "--model", "paper", "-o", str(tmp_path / "b")]) == 0
    assert "q" in yaml.safe_load((tmp_path / "b" / "tune.yaml").read_text())["estimator"]


# --- the pipeline bank and the rule of tune --model extended ----------------------------------------------


@pytest.fixture(scope="module")
def circuit_log(tmp_path_factory):
    """A 30 s simulated circuit: (log, truth)."""
    d = tmp_path_factory.mktemp("circuit")
    log, truth = d / "circuit.log", d / "circuit.truth.csv"
    ride = simulate("circuit", 30.0, seed=31)
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    return log, truth


@pytest.fixture(scope="module")
def circuit(circuit_log):
    """The 30 s circuit, the default config and the run tune reads from it."""
    log, truth = circuit_log
    config = load_config(DEFAULT_CONFIG)
    return log, truth, config, tune_run(extract_run(RunSpec(log, truth)), log, config)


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


@pytest.fixture(scope="module")
def drift(tmp_path_factory):
    """The circuit with a yaw-rate gyro bias ramp of 4 deg/s from 3 to 20 s: even the configured filter is then
    valid while more than 5 deg wrong for seconds (measured 4.6 s)."""
    d = tmp_path_factory.mktemp("drift")
    log, truth = d / "drift.log", d / "drift.truth.csv"
    ride = simulate("circuit", 30.0, seed=31, gyro_bias_ramp_dps=(0.0, 0.0, 4.0), gyro_bias_ramp_s=(3.0, 20.0))
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    config = load_config(DEFAULT_CONFIG)
    return log, truth, config, tune_run(extract_run(RunSpec(log, truth)), log, config)


def test_scores_are_what_replay_reports(circuit, drift):
    """A candidate's Score (pooled sums of the bank's results) against motoekf replay's accuracy with the same
    parameters: roll and pitch RMSE, valid share, share within 3 sigma and the seconds valid while wrong. On the
    circuit the overconfident member is within 3 sigma 99.8 % of the time (the others 100 %), the noisy one valid
    less; on the drift ride both are valid while wrong for seconds."""
    import io

    from motoekf.offline.replay import replay_log

    base = circuit[2].bias_ekf
    sure = dataclasses.replace(base, gyro_noise=math.radians(0.001), roll_bias_walk=math.radians(0.0002),
                               accel_noise=tuple(0.15 * a for a in base.accel_noise))
    noisy = dataclasses.replace(base, gyro_noise=math.radians(1.33), accel_noise=tuple(2 * a for a in
                                                                                       base.accel_noise))
    for (log, truth, config, run), params in ((circuit, [base, sure, noisy]), (drift, [base, sure])):
        scores = score_members(run, config, params, 3.0, compiled=False)
        if len(params) == 3:
            assert scores[1].within_3sigma_pct < 99.9 and scores[2].valid_pct < scores[0].valid_pct - 5.0
        else:
            assert min(s.wrong_s for s in scores) > 1.0
        for p, s in zip(params, scores, strict=True):
            acc = replay_log(str(log), dataclasses.replace(config, bias_ekf=p), io.StringIO(), "-", str(truth),
                             3.0).accuracy
            assert s.n == acc["output_roll"].n
            assert s.roll_rmse_deg == pytest.approx(acc["output_roll"].rmse_deg, rel=1e-9)
            assert s.pitch_rmse_deg == pytest.approx(acc["output_pitch"].rmse_deg, rel=1e-9)
            assert s.valid_pct == pytest.approx(acc["valid_pct"], rel=1e-12)
            assert s.within_3sigma_pct == pytest.approx(acc["within_3sigma_pct"], rel=1e-12)
            assert s.wrong_s == pytest.approx(acc["valid_wrong_s"], abs=1e-9)


def _score(rmse=1.0, valid=95.0, within=99.5, n=1000):
    """A Score with these roll RMSE (deg), valid share (%) and share within 3 sigma (%)."""
    v = int(round(valid * n / 100.0))
    return Score(n=n, sse_roll=rmse * rmse * n, valid=v, within=int(round(within * v / 100.0)), nis=2.0 * v,
                 nis_dof=3.0 * v, nis_n=v)


def test_rule_takes_the_lowest_rmse_that_meets_the_targets_else_the_smallest_miss():
    targets = Targets(min_within_3sigma_pct=99.0, valid_floor_pct=93.0)
    scores = [_score(0.9, 95.0, 99.5), _score(0.7, 60.0, 99.9), _score(0.6, 97.0, 90.0), _score(0.8, 94.0, 99.2)]
    assert pick(scores, targets) == 3  # 0.6 (3 sigma 90 %) and 0.7 (valid 60 %) miss the targets
    assert targets.shortfall(scores[1]) == pytest.approx(33.0) and targets.shortfall(scores[2]) == pytest.approx(9.0)
    assert pick(scores[:3], targets) == 0
    assert pick(scores[1:3], targets) == 1  # none meets them: the smallest miss (9 points), not the lowest RMSE
    # objectives within TIE_TOLERANCE count as equal: the one nearest the configured values
    ties = [_score(0.8, 96.0), _score(0.8 * (1 + TIE_TOLERANCE / 4), 96.0)]
    assert pick(ties, targets, [2.0, 0.5]) == 1 and pick(ties, targets) == 0
    nis = Targets(99.0, 93.0, nis_band=2.0)  # mean NIS 2 of 3 expected: inside [1/2, 2]
    assert nis.nis_miss(scores[0]) == 0.0
    assert Targets(99.0, 93.0, nis_band=1.2).nis_miss(scores[0]) == pytest.approx(100.0 * (1 / 1.2 - 2 / 3) / (1 / 1.2))


def test_rule_does_not_take_a_pick_that_is_best_on_rmse_alone(circuit):
    """On this ride gyro_noise 1.33 deg/sqrt(s) with twice the model error has the lowest roll RMSE of the grid,
    but its larger sigma fails the std gate: it is valid 90 % of the time against the configured 98 %. The rule
    does not take it (the paper's objective would)."""
    _, _, config, run = circuit
    grids = [np.array([0.05, 1.33]), np.array([1.0, 2.0]), np.array([0.02]), np.array([0.003])]
    result = tune_bias_ekf([run], config, grids, skip_s=3.0, max_widen=0, compiled=False, quiet=True)
    alone_point, alone = result.rmse_alone
    assert alone_point[:2] == (1.33, 2.0)  # measured: 0.402 deg, valid 90.0 %
    assert alone.objective() < result.pick.objective()
    assert alone.valid_pct < result.targets.valid_floor_pct and result.targets.shortfall(alone) > 0
    assert result.point != alone_point and result.met
    assert result.pick.valid_pct >= result.configured.valid_pct - 2.0 and result.pick.within_3sigma_pct >= 99.0
    # the paper's rule, RMSE alone, on the same scores: it takes the other point
    stage = result.stage1
    assert np.unravel_index(np.argmin(stage.result.values), stage.result.values.shape) == (1, 1)
    assert stage.pick != (1, 1)


def _summary_rows(out: str) -> dict[str, list[float]]:
    """The numbers of the summary lines configured / pick (roll, pitch RMSE, NIS, expected, 3 sigma, valid, s)."""
    rows = {}
    for line in out.splitlines():
        words = line.split()
        if words and words[0] in ("configured", "pick") and len(words) == 8:
            rows[words[0]] = [float(w) for w in words[1:]]
    return rows


def _replay_scores(log, truth, config_path, tmp_path, skip_s):
    """roll RMSE, pitch RMSE, valid %, within 3 sigma %, valid-while-wrong s from motoekf replay's accuracy table,
    and mean NIS and its expectation from its CSV: the independent recomputation of a summary line."""
    import contextlib
    import io

    from motoekf.cli import main
    from motoekf.offline.accuracy import load_csv_columns

    csv = tmp_path / f"replay-{config_path.stem}.csv"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["replay", str(log), "--config", str(config_path), "--truth", str(truth), "--skip", str(skip_s),
                     "--out", str(csv)]) == 0
    text = buf.getvalue()
    table = next(line for line in text.splitlines() if line.startswith("EKF (motoekf default)")).split()
    roll, pitch = float(table[3]), float(table[6])
    tail = text.split("output valid ")[1]
    valid = float(tail.split(" %")[0])
    wrong = float(tail.split("> 5 deg ")[1].split(" s")[0])
    within = float(tail.split("within 3 sigma ")[1].split(" %")[0])
    c = load_csv_columns(csv, ("t", "nis", "status", "checks"))
    status, checks = c["status"].astype(int), c["checks"].astype(int)
    use = (c["t"] >= c["t"][0] + skip_s) & (status & VALID != 0) & (checks & CHECK_REPEATED == 0)
    gated = sum((checks[use] & bit != 0).astype(int) for bit in (CHECK_GATED_X, CHECK_GATED_Y, CHECK_GATED_Z))
    return [roll, pitch, float(c["nis"][use].mean()), float((3 - gated).mean()), within, valid, wrong]


def test_summary_matches_replays_of_the_configured_values_and_the_pick(circuit, tmp_path, capsys):
    """The printed lines for the configured values and for the pick are what motoekf replay (accuracy table and
    CSV) gives with the default config and with the printed snippet pasted into it."""
    log, truth, _, _ = circuit
    out = tmp_path / "out"
    rc = _cli([f"{log}:{truth}", "--model", "extended", "--gyro-noise-grid", "0.05:1.33:2", "--accel-scale-grid",
               "1:2:2", "--roll-bias-walk-grid", "0.02:0.02:1", "--bias-walk-grid", "0.003:0.003:1", "--skip", "3",
               "--max-widen", "0", "-o", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    if importlib.util.find_spec("matplotlib") is not None:
        for name in ("tune_noise.png", "tune_bias_walk.png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "rule: the lowest roll RMSE among the candidates with >= 99 % of the valid samples within 3 sigma" in (
        captured.out)
    rows = _summary_rows(captured.out)
    snippet = (out / "tune.yaml").read_text()
    ext = yaml.safe_load(snippet)["estimator"]["extended"]
    assert set(ext) == {"gyro_noise_dps_per_rt_s", "model_error_mps2", "roll_bias_walk_dps_per_rt_s",
                        "bias_walk_dps_per_rt_s", "imu_delay_s"}
    data = yaml.safe_load(Path(DEFAULT_CONFIG).read_text())
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    configured_path, tuned_path = tmp_path / "configured.yaml", tmp_path / "tuned.yaml"
    configured_path.write_text(yaml.safe_dump(data))
    data["estimator"].setdefault("extended", {}).update(ext)
    tuned_path.write_text(yaml.safe_dump(data))
    tolerances = [0.0015, 0.0015, 0.015, 0.015, 0.15, 0.15, 0.015]  # half a printed digit, and a hair
    for label, path in (("configured", configured_path), ("pick", tuned_path)):
        expected = _replay_scores(log, truth, path, tmp_path, 3.0)
        for got, want, tol, what in zip(rows[label], expected, tolerances, ("roll RMSE", "pitch RMSE", "mean NIS",
                                        "NIS expected", "within 3 sigma", "valid", "valid while wrong"),
                                        strict=True):
            assert abs(got - want) <= tol, f"{label} {what}: printed {got}, replay {want}"
    assert rows["pick"][5] >= rows["configured"][5] - 2.0 and rows["pick"][4] >= 99.0
    lines = (out / "tune_results.csv").read_text().splitlines()
    assert len(lines) == 1 + 4 + 1 and lines[0].split(",")[6:14] == [
        "roll_rmse_deg", "pitch_rmse_deg", "mean_nis", "nis_expected", "within_3sigma_pct", "valid_pct", "wrong_s",
        "meets"]


def test_edge_of_a_grid_is_widened_and_searched_again(circuit):
    """The accel-scale grid 3..4 lies above this ride's optimum (near 1): its pick 3 is on the bottom edge; the
    grid is widened down at its own step (x 3/4) and searched again, until the pick is inside or --max-widen."""
    _, _, config, run = circuit
    grids = [np.array([0.05]), np.array([3.0, 4.0]), np.array([0.02]), np.array([0.003])]
    result = tune_bias_ekf([run], config, grids, skip_s=3.0, max_widen=2, compiled=False, quiet=True)
    edges = [(w.name, w.side, w.before, w.after) for w in result.widenings]
    assert edges[0] == ("accel_scale", "low", (3.0, 4.0), (1.6875, 4.0))
    assert edges[1][:3] == ("accel_scale", "low", (1.6875, 4.0))
    assert result.point[1] < 3.0 and list(result.grids[1][:3]) == [0.949219, 1.26562, 1.6875]
    # without widening the pick stays on the edge, and the summary says so
    kept = tune_bias_ekf([run], config, grids, skip_s=3.0, max_widen=0, compiled=False, quiet=True)
    assert kept.point[1] == 3.0 and kept.pick.objective() > result.pick.objective()
    summary = format_summary(kept, 2.0, True)
    assert "edge: accel_scale: the pick 3 lies on the bottom edge of [3, 4]; not widened: --max-widen 0 reached" in (
        summary)
    assert "grid widened to [1.688, 4] and searched again" in format_summary(result, 2.0, True)


def test_widened_grid_keeps_its_step_and_the_filters_range():
    grid = np.array([0.01, 0.1, 1.0])
    assert list(widened(grid, "high", lambda v: True)) == [0.01, 0.1, 1.0, 10.0, 100.0]
    assert list(widened(grid, "low", lambda v: v >= 0.001)) == [0.001, 0.01, 0.1, 1.0]
    assert widened(grid, "low", lambda v: False) is None
    assert list(widened(log_grid(0.25, 4.0, 9), "high", lambda v: True))[-3:] == [5.65685, 8.0, 11.3137]
    assert edge_side(grid, 0.01) == "low" and edge_side(grid, 1.0) == "high" and edge_side(grid, 0.1) is None
    assert edge_side(np.array([0.5]), 0.5) is None and edge_side(np.array([0.5, 0.5]), 0.5) is None
    base = load_config(DEFAULT_CONFIG).bias_ekf  # roll_bias_walk >= 1e-8 rad/s/sqrt(s): 5.7e-7 deg/s/sqrt(s)
    new, notes = widen_edges([np.array([0.05]), np.array([1.0]), np.array([6e-7, 1e-3]), np.array([0.003])],
                             (0.05, 1.0, 6e-7, 0.003), base)
    assert notes[0].after is None and "the filter's range ends there" in notes[0].line()
