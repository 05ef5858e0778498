"""Tests of the EKF bank and of ``motoekf tune`` (paper section 4, eq. 1, 16-18)."""

from __future__ import annotations

import argparse
import importlib.util
import io
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config
from motoekf.estimation.attitude_ekf import AttitudeEKF, EkfParams
from motoekf.estimation.wheel_speed import speed_at_lean
from motoekf.offline.attitude_ekf_bank import MEMBER_BLOCK, AttitudeEKFBank
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.offline.progress_bar import ProgressBar
from motoekf.offline.tune_command import add_tune_arguments, tune_command
from motoekf.offline.tuning import (
    RunArgumentError,
    RunSpec,
    estimate_imu_delay,
    extract_run,
    log_grid,
    parse_run,
    telemeter_roll,
    tune,
)
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

pytestmark = pytest.mark.numba  # the bank and the tuner run on the numba kernel where it is installed


@pytest.fixture(scope="module")
def ride():
    return simulate("circuit", 45.0, seed=7)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Two short simulated runs: (log, truth) paths."""
    d = tmp_path_factory.mktemp("runs")
    out = []
    for scenario, seed in (("circuit", 11), ("slalom", 12)):
        r = simulate(scenario, 20.0, seed=seed)
        log, truth = d / f"{scenario}.log", d / f"{scenario}.truth.csv"
        write_candump(r, log)
        write_truth_csv(r, truth)
        out.append((log, truth))
    return out


def _scalar_trajectory(params: EkfParams, t, gyro, accel, speed, accel_long, measure, feed=None, crown=None,
                       gravity=9.80665):
    """A scalar AttitudeEKF fed as AttitudePipeline.step feeds it (lean-corrected V when crown is given)."""
    f = AttitudeEKF(params, gravity=gravity)
    n = len(t)
    x = np.empty((n, 2))
    ok = np.zeros(n, bool)
    for i in range(n):
        if feed is None or feed[i]:
            v, vdot = speed[i], accel_long[i]
            if crown is not None and measure[i]:
                v, vdot = speed_at_lean(f.roll, f.pitch, gyro[i], v, vdot, crown[i])
            ok[i] = f.step(t[i], gyro[i], accel[i], v, vdot, bool(measure[i]))
        x[i] = (f.roll, f.pitch)
    return x, ok, f


# --- the bank -------------------------------------------------------------------------------


KERNELS = [
    pytest.param(False, id="python"),
    pytest.param(True, id="numba", marks=pytest.mark.skipif(bool(numba_missing_reason()),
                                                            reason=numba_missing_reason() or "numba")),
]


@pytest.mark.parametrize("compiled", KERNELS)
def test_bank_equals_scalar_filter_per_member(ride, compiled):
    """Every member's roll and pitch equal a scalar AttitudeEKF with its parameters (<= 1e-12 rad),
    with the kernel run as Python and compiled by numba; 35 members (the six parameter sets repeated):
    two whole blocks of the kernel's MEMBER_BLOCK and part of a third."""
    n = len(ride.t)
    t = ride.t.copy()
    t[3000:] += 0.4  # a gap > max_gap_s: re-initialisation
    gyro = ride.gyro.copy()
    gyro[1200, 1] = np.nan  # a rejected sample
    t[2500] = t[2499]  # a time that does not advance: rejected
    measure = np.ones(n, bool)
    measure[800:850] = False  # predict only
    q = np.array([1e-8, 1e-6, 1e-4, 1e-3, 1e-1, 3e-5])
    r = np.array([1.0, 375.0, 30.0, 100.0, 1e4, 5.0])
    kq = np.array([1.0, 0.1, 3.0, 10.0, 1.0, 0.5])
    kr = np.array([1.0, 10.0, 0.3, 0.1, 1.0, 2.0])
    base = EkfParams(initial_roll=0.05, max_abs_roll=math.radians(60.0))
    m = 2 * MEMBER_BLOCK + 3
    bank = AttitudeEKFBank(*(np.resize(p, m) for p in (q, r, kq, kr)), params=base, compiled=compiled)
    assert bank.compiled == compiled
    rec = np.empty((n, 2, m))

    def keep(start, stop, states, accepted):
        rec[start:stop] = states

    crown = np.where(np.arange(n) < 2000, 0.2, 0.0)  # lean correction of V in the first half
    accepted = bank.run(t, gyro, ride.accel_meas, ride.speed, ride.accel, measure, crown=crown, on_chunk=keep)
    for k in range(len(q)):
        params = EkfParams(q=q[k], r=r[k], kq=kq[k], kr=kr[k], initial_roll=0.05, max_abs_roll=math.radians(60.0))
        x, ok, f = _scalar_trajectory(params, t, gyro, ride.accel_meas, ride.speed, ride.accel, measure, crown=crown)
        assert np.array_equal(ok, accepted)
        assert (f.resets, f.rejected) == (bank.resets, bank.rejected) == (1, 2)
        for j in range(k, m, len(q)):
            assert np.max(np.abs(x - rec[:, :, j])) <= 1e-12
            assert abs(f.nis - bank.nis[j]) <= 1e-9 * max(1.0, abs(f.nis))
            assert np.allclose(f.P, [[bank.p11[j], bank.p12[j]], [bank.p12[j], bank.p22[j]]], rtol=1e-12, atol=1e-18)
    assert bank.x.shape == (m, 2)


@pytest.mark.parametrize("compiled", KERNELS)
def test_bank_step_api_and_validation(compiled):
    bank = AttitudeEKFBank([1e-6, 1e-3], 100.0, compiled=compiled)
    assert len(bank) == 2 and bank.r.tolist() == [100.0, 100.0]
    assert bank.step(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665), 10.0, 0.0)
    assert not bank.step(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665), 10.0, 0.0)  # time does not advance
    assert not bank.step(0.01, (math.inf, 0.0, 0.0), (0.0, 0.0, 9.80665), 10.0, 0.0)
    assert bank.rejected == 2
    with pytest.raises(ValueError, match="common length"):
        AttitudeEKFBank([1e-6, 1e-3], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="positive"):
        AttitudeEKFBank([1e-6, -1.0], 1.0)


# --- samples and references -----------------------------------------------------------------


def _paper_roll_of_replay(log):
    """(t, paper roll, paper pitch, status) of every result of the pipeline over log, and the pipeline."""
    pipe = AttitudePipeline(load_config(DEFAULT_CONFIG))
    rows = [(r.t, r.paper_roll, r.paper_pitch, r.status) for r in (pipe.process(*f) for f in read_log(log))
            if r is not None]
    return np.array(rows), pipe


def _bank_roll(run):
    config = load_config(DEFAULT_CONFIG)
    e = config.ekf
    bank = AttitudeEKFBank([e.q], [e.r], [e.kq], [e.kr], params=e, gravity=config.gravity)
    rec = np.empty((run.n, 2))

    def keep(start, stop, states, accepted):
        rec[start:stop] = states[:, :, 0]

    bank.run(run.t, run.gyro, run.accel, run.speed, run.accel_long, run.measured, run.fed, run.crown, keep,
             restart=run.restart)
    return rec


def test_samples_are_the_live_pipelines(logs):
    """The bank on the extracted samples reproduces `motoekf replay`'s pipeline roll exactly."""
    log, truth = logs[0]
    run = extract_run(RunSpec(log, truth))
    ref, _ = _paper_roll_of_replay(log)  # the paper's EKF, which tune tunes
    assert run.n == len(ref) and np.array_equal(run.t, ref[:, 0])
    assert np.max(np.abs(_bank_roll(run) - ref[:, 1:3])) <= 1e-12
    assert run.reference == "truth" and np.isfinite(run.ref_roll).all() and run.ref_pitch is not None


def test_samples_are_the_pipelines_on_a_faults_ride(tmp_path):
    """A ride with frozen and out-of-range IMU values, gaps and lost wheels, and the host clock stepped back
    5 s halfway: the bank gets what the pipeline's paper filter got after its input checks and restarts
    (the extraction used to skip the checks: frozen samples reached the bank; and the bank did not restart)."""
    import re

    from motoekf.attitude_pipeline import IMU_STALE

    ride = simulate("faults", duration_s=120.0, seed=3)
    log, stepped, truth = tmp_path / "f.log", tmp_path / "s.log", tmp_path / "f.truth.csv"
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    lines = log.read_text().splitlines()
    half = len(lines) // 2
    out = []
    for i, line in enumerate(lines):
        m = re.match(r"\((\d+\.\d+)\)(.*)", line)
        out.append(f"({float(m.group(1)) - (5.0 if i >= half else 0.0):.6f}){m.group(2)}")
    stepped.write_text("\n".join(out) + "\n")
    for path, steps in ((log, 0), (stepped, 1)):
        run = extract_run(RunSpec(path, truth))
        ref, pipe = _paper_roll_of_replay(path)
        assert pipe.stats.clock_steps == steps == int(run.restart.sum())
        assert pipe.integrity.frozen > 0 and pipe.stats.rejected_samples > 0  # the ride has what the checks refuse
        assert run.n == len(ref) and np.array_equal(run.t, ref[:, 0])
        assert np.max(np.abs(_bank_roll(run) - ref[:, 1:3])) <= 1e-12
        stale = (ref[:, 3].astype(int) & IMU_STALE) != 0
        assert (~run.fed & ~stale).sum() > 0  # samples the old extraction fed and the pipeline's checks did not


def test_telemeter_reference_geometry():
    """Distances along body -z to a flat road from telemeters L apart at a known roll give it back (eq. 1)."""
    phi = np.radians(np.linspace(-60.0, 60.0, 241))
    for spacing, height in ((0.40, 0.30), (0.25, 0.18)):
        # left sensor at body y = +L/2, right at -L/2; roll > 0 lowers the right side
        d1 = height + 0.5 * spacing * np.tan(phi)
        d2 = height - 0.5 * spacing * np.tan(phi)
        assert np.max(np.abs(telemeter_roll(d1, d2, spacing) - phi)) < 1e-12
    assert telemeter_roll(0.31, 0.29, 0.40) > 0  # right side down -> positive roll
    with pytest.raises(ValueError):
        telemeter_roll(0.3, 0.3, 0.0)


def test_telemeter_reference_from_log(tmp_path):
    """Without a truth CSV the reference is eq. (1) on the decoded telemeters: the simulator's road roll."""
    r = simulate("banked", 15.0, seed=3, noise=False)
    log, truth = tmp_path / "b.log", tmp_path / "b.truth.csv"
    write_candump(r, log)
    write_truth_csv(r, truth)
    run = extract_run(parse_run(str(log)))
    with_truth = extract_run(parse_run(f"{log}:{truth}"))
    assert run.reference == "telemeter" and run.ref_pitch is None
    assert np.array_equal(run.t, with_truth.t)
    ok = np.isfinite(run.ref_roll)
    assert ok.mean() > 0.99
    expected = np.radians(np.interp(run.t, with_truth.t, np.degrees(r.roll_road[: run.n])))
    err = np.degrees(np.abs(run.ref_roll[ok] - expected[ok]))
    assert np.percentile(err, 99) < 0.5


# --- the tuner ------------------------------------------------------------------------------


def _brute_force(runs, q, r, kq, kr, params, gravity, skip_s):
    """Objective per grid point with one scalar filter per point (roll MSE in deg^2, mean over runs)."""
    out = []
    for qi, ri, kqi, kri in zip(q, r, kq, kr, strict=True):
        p = EkfParams(q=qi, r=ri, kq=kqi, kr=kri, initial_roll=params.initial_roll,
                      initial_pitch=params.initial_pitch, initial_roll_std=params.initial_roll_std,
                      initial_pitch_std=params.initial_pitch_std, max_gap_s=params.max_gap_s,
                      max_abs_roll=params.max_abs_roll, max_abs_pitch=params.max_abs_pitch)
        mses = []
        for run in runs:
            x, ok, _ = _scalar_trajectory(p, run.t, run.gyro, run.accel, run.speed, run.accel_long,
                                          run.measured, run.fed, run.crown, gravity)
            sel = ok & (run.t >= run.t[0] + skip_s) & np.isfinite(run.ref_roll)
            mses.append(np.mean(np.degrees(x[sel, 0] - run.ref_roll[sel]) ** 2))
        out.append(np.mean(mses))
    return np.array(out)


@pytest.mark.parametrize("jobs", [1, 2])
def test_tuner_optimum_is_the_brute_force_argmin(logs, jobs):
    config = load_config(DEFAULT_CONFIG)
    runs = [extract_run(RunSpec(log, truth)) for log, truth in logs]
    qg, rg = log_grid(1e-7, 1e-2, 4), log_grid(3.0, 3e3, 3)
    kg = log_grid(0.3, 3.0, 2)
    res = tune(runs, qg, rg, kg, kg, params=config.ekf, gravity=config.gravity, skip_s=3.0, jobs=jobs, quiet=True)
    qq, rr = np.meshgrid(qg, rg, indexing="ij")
    brute1 = _brute_force(runs, qq.ravel(), rr.ravel(), np.ones(qq.size), np.ones(qq.size), config.ekf,
                          config.gravity, 3.0).reshape(qq.shape)
    assert np.max(np.abs(brute1 - res.stage1.values)) <= 1e-9
    i, j = np.unravel_index(np.argmin(brute1), brute1.shape)
    assert (res.q, res.r) == (qg[i], rg[j])
    kk, ll = np.meshgrid(kg, kg, indexing="ij")
    brute2 = _brute_force(runs, np.full(kk.size, res.q), np.full(kk.size, res.r), kk.ravel(), ll.ravel(),
                          config.ekf, config.gravity, 3.0).reshape(kk.shape)
    assert np.max(np.abs(brute2 - res.stage2.values)) <= 1e-9
    i, j = np.unravel_index(np.argmin(brute2), brute2.shape)
    assert (res.kq, res.kr) == (kg[i], kg[j])
    assert res.objective == pytest.approx(brute2.min(), abs=1e-9)


# --- the command line -----------------------------------------------------------------------


def _cli(argv):
    """tune of the paper's filter (the default is the config's estimator.model, extended)."""
    parser = argparse.ArgumentParser(prog="motoekf tune")
    add_tune_arguments(parser)
    return tune_command(parser.parse_args([*argv, "--model", "paper"] if "--model" not in argv else argv))


def test_cli_end_to_end(logs, tmp_path, capsys):
    (log, truth), (log2, _) = logs
    out = tmp_path / "out"
    rc = _cli([f"{log}:{truth}", str(log2), "--q-grid", "1e-7:1e-2:3", "--r-grid", "10:1000:3",
               "--kq-grid", "0.5:2:2", "--kr-grid", "0.5:2:2", "--skip", "2", "-o", str(out), "--pitch"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    # stderr is no TTY here: no progress bar
    assert "stage 1 (q, r)" not in captured.err and "\r" not in captured.err and "100.0%" not in captured.err
    assert "vs telemeter" in captured.err and "vs truth" in captured.err
    snippet = (out / "tune.yaml").read_text()
    assert snippet in captured.out
    est = yaml.safe_load(snippet)["estimator"]
    ext = est.pop("extended")
    assert set(est) == {"q", "r", "kq", "kr"} and all(isinstance(v, float) for v in est.values())
    assert set(ext) == {"imu_delay_s"} and isinstance(ext["imu_delay_s"], float)
    assert f"IMU delay: {ext['imu_delay_s']:.3f} s (best-fit lag of the default filter" in captured.out
    assert est["q"] in log_grid(1e-7, 1e-2, 3) and est["r"] in log_grid(10.0, 1000.0, 3)
    # the snippet pastes into the config format
    data = yaml.safe_load(Path(DEFAULT_CONFIG).read_text())
    data["estimator"].update(est)
    data["estimator"].setdefault("extended", {}).update(ext)
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    cfg_path = tmp_path / "tuned.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    tuned = load_config(cfg_path)
    ekf = tuned.ekf
    assert (ekf.q, ekf.r, ekf.kq, ekf.kr) == (est["q"], est["r"], est["kq"], est["kr"])
    assert tuned.bias_ekf.output_lead_s == ext["imu_delay_s"]
    assert len((out / "tune_results.csv").read_text().splitlines()) == 1 + 9 + 4
    if importlib.util.find_spec("matplotlib") is not None:
        for name in ("tune_q_r.png", "tune_kq_kr.png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    else:
        assert "heat maps: skipped" in captured.out


# --- the IMU delay --------------------------------------------------------------------------


def _paste_estimator_block(config_text: str, snippet: str) -> str:
    """config_text with its top-level ``estimator:`` block replaced by the snippet, as a user pastes it."""
    lines = config_text.splitlines(True)
    start = next(i for i, line in enumerate(lines) if line.startswith("estimator:"))
    stop = next(i for i in range(start + 1, len(lines)) if lines[i][:1].isalpha())
    return "".join(lines[:start]) + snippet + "".join(lines[stop:])


def test_cli_imu_delay_on_a_simulated_circuit(tmp_path, capsys):
    """``motoekf simulate --scenario circuit --duration 40``, then tune: the IMU delay of the 7 Hz filter."""
    from motoekf.cli import main

    log = tmp_path / "circuit.log"
    assert main(["simulate", "--scenario", "circuit", "--duration", "40", "--out", str(log)]) == 0
    out = tmp_path / "out"
    rc = _cli([f"{log}:{log.with_suffix('.truth.csv')}", "--q-grid", "1e-7:1e-3:2", "--r-grid", "10:1000:2",
               "--kq-grid", "1:1:1", "--kr-grid", "1:1:1", "-q", "--no-plots", "-o", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    snippet = (out / "tune.yaml").read_text()
    delay = yaml.safe_load(snippet)["estimator"]["extended"]["imu_delay_s"]
    # measured 0.030 s (seed 1; seeds 1-6 of the 40 s circuit: 25.5-33.1 ms, without sensor noise 32.9 ms):
    # the 7 Hz Butterworth's group delay is 32 ms
    assert 0.022 <= delay <= 0.038
    line = next(x for x in captured.out.splitlines() if x.startswith("IMU delay: "))
    before, after = (float(v) for v in line.split("roll RMSE ")[1].split(" deg")[0].split(" -> "))
    assert after < 0.85 * before  # measured 0.69 -> 0.47 deg
    assert "edge of its grid [0, 0.15]" not in captured.err
    # the snippet pasted over the config's estimator block passes check-config and sets the lead
    cfg = tmp_path / "tuned.yaml"
    cfg.write_text(_paste_estimator_block(Path(DEFAULT_CONFIG).read_text(), snippet))
    assert "  extended:\n    imu_delay_s: " in cfg.read_text()
    assert main(["check-config", str(cfg)]) == 0
    assert load_config(cfg).bias_ekf.output_lead_s == delay


def test_imu_delay_comes_from_the_imu_filter(tmp_path):
    """Without the simulator's IMU low-pass the best-fit lag is 0 (the edge); at half the cut-off, twice 7 Hz's."""
    lags = []
    for name, options in (("none", {"lowpass": False}), ("7hz", {}), ("3.5hz", {"lowpass_hz": 3.5})):
        ride = simulate("circuit", 40.0, seed=1, **options)
        log, truth = tmp_path / f"{name}.log", tmp_path / f"{name}.truth.csv"
        write_candump(ride, log)
        write_truth_csv(ride, truth)
        lags.append(estimate_imu_delay([extract_run(RunSpec(log, truth))], [log]))
    none, f7, f35 = lags
    # no IMU filter: no lag to speak of (measured 1.8 ms: the 20 ms low-pass of the lever arm's rate derivative;
    # 0 with the raw difference)
    assert none.lag_s < 0.005 and none.rmse_at_lag <= none.rmse_at_0
    assert not f7.on_edge and not f35.on_edge
    assert 1.5 < f35.lag_s / f7.lag_s < 2.5  # measured 54.2 / 29.9 ms = 1.8 (group delay ~ 1 / cut-off)


def test_bad_run_arguments(logs, tmp_path, capsys):
    log, truth = logs[0]
    cases = [
        ([str(tmp_path / "missing.log")], 66, "no such log file"),
        ([f"{log}:"], 64, "expected LOG or LOG:TRUTH.csv"),
        ([f"{log}:{tmp_path / 'nope.csv'}"], 66, "no such truth CSV"),
    ]
    no_tel = tmp_path / "no_telemeter.log"
    no_tel.write_text("".join(line for line in log.read_text().splitlines(True) if " 120#" not in line))
    cases.append(([str(no_tel)], 65, "no truth CSV given"))
    bad_truth = tmp_path / "bad.csv"
    bad_truth.write_text("time,roll\n1,2\n")
    cases.append(([f"{log}:{bad_truth}"], 65, "missing column"))
    for argv, code, message in cases:
        rc = _cli([*argv, "--q-grid", "1e-6:1e-4:2", "--r-grid", "10:100:2", "-q", "-o", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == code, (argv, err)
        assert message in err and err.startswith("motoekf tune: ")
    with pytest.raises(RunArgumentError):
        parse_run("")
    with pytest.raises(SystemExit):
        _cli([str(log), "--q-grid", "1e-6:1e-4"])


def test_progress_bar_only_on_a_terminal():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    for stream, shown in ((Terminal(), True), (io.StringIO(), False)):
        bar = ProgressBar("stage", 10, stream)
        bar.update(5, force=True)
        bar.close()
        text = stream.getvalue()
        assert ("\r" in text and "100.0%" in text and text.endswith("\n")) == shown, text
        assert shown or text == ""


def test_tune_refuses_runs_with_nothing_to_tune_on(tmp_path, capsys):
    """A log standing still (or without wheel speed) gave a confident snippet; now one line, exit 65."""
    log = tmp_path / "still.log"
    assert main(["simulate", "--duration", "4", "--out", str(log)]) == 0
    capsys.readouterr()
    truth = log.with_suffix(".truth.csv")
    assert _cli([f"{log}:{truth}", "-o", str(tmp_path / "t"), "--no-plots", "--quiet"]) == 65
    err = capsys.readouterr().err
    assert "nothing to tune on" in err and "riding" in err and not (tmp_path / "t" / "tune.yaml").exists()


@pytest.mark.parametrize("model", ["paper", "extended"])
def test_a_truth_file_with_a_header_and_no_rows_is_refused_in_one_line(tmp_path, capsys, model):
    """A run whose truth CSV has its header but no row gives nothing to tune on: exit 65 and one line (it was an
    IndexError from matching against an empty reference, exit 70)."""
    log = tmp_path / "r.log"
    write_candump(simulate("circuit", duration_s=4.0, seed=2), log)
    truth = tmp_path / "header.csv"
    truth.write_text("t,roll_deg,pitch_deg\n")
    assert _cli([f"{log}:{truth}", "--out-dir", str(tmp_path / "out"), "--model", model]) == 65
    err = capsys.readouterr().err
    assert "no truth sample matches" in err and "internal error" not in err and len(err.splitlines()) == 1, err


def test_matching_against_an_empty_reference_gives_no_pairs():
    from motoekf.offline.accuracy import match_times

    i, j = match_times(np.array([0.0, 0.01]), np.array([]))
    assert i.size == 0 and j.size == 0
