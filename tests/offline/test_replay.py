"""Offline replay end to end: simulated logs -> motoekf replay -> accuracy against the truth."""

from __future__ import annotations

import subprocess
import sys

import can
import numpy as np
import pytest

from motoekf.cli import main
from motoekf.offline.accuracy import accuracy, load_csv_columns
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

DBC = "dbc/motoekf.dbc"


@pytest.fixture(scope="module")
def rides(tmp_path_factory):
    """Simulated logs with truth, one per scenario (default durations), replayed once."""
    root = tmp_path_factory.mktemp("rides")
    out = {}
    for scenario in ("circuit", "banked", "urban", "slalom"):
        ride = simulate(scenario, seed=11)
        log, truth, est = root / f"{scenario}.log", root / f"{scenario}.truth.csv", root / f"{scenario}.csv"
        write_candump(ride, log)
        write_truth_csv(ride, truth)
        assert main(["replay", str(log), "--out", str(est)]) == 0
        out[scenario] = (ride, log, truth, est)
    return out


def joined(est_path, truth_path, skip_s=5.0):
    e = load_csv_columns(est_path, ("t",))
    t = load_csv_columns(truth_path, ("t",))
    n = min(e["t"].size, t["t"].size)
    np.testing.assert_allclose(e["t"][:n], t["t"][:n], atol=1e-6)  # one estimator step per cycle
    keep = e["t"][:n] >= e["t"][0] + skip_s
    return {k: v[:n][keep] for k, v in e.items()}, {k: v[:n][keep] for k, v in t.items()}


# Measured on seed 11 (2026-12-21, default durations), first 5 s left out, default filter (roll_deg) and the
# paper's (paper_roll_deg, exactly as published):
#   circuit: default roll RMSE 0.51 deg (max 2.4), pitch 0.63; paper roll 0.98 (max 4.2), pitch 0.66; baseline 2.33
#   banked:  default 0.72 (max 1.9), pitch 0.63; paper 0.74 (max 2.6), pitch 0.42; baseline 1.80
#   urban:   default 0.40 (max 0.8), pitch 0.46; paper 0.44 (max 2.3), pitch 0.41; baseline 0.47
#   slalom:  default 0.64 (max 1.4), pitch 0.33; paper 1.43 (max 3.7), pitch 0.63; baseline 0.91
# Bounds are ~1.4x the measured values (a 2x regression fails); the default filter must beat the baseline.
BOUNDS = {  # default roll RMSE, roll max, pitch RMSE; the paper's roll RMSE, pitch RMSE
    "circuit": (0.72, 3.3, 0.88, 1.37, 0.92),
    "banked": (1.0, 2.7, 0.88, 1.04, 0.59),
    "urban": (0.56, 1.1, 0.64, 0.62, 0.58),
    "slalom": (0.9, 1.95, 0.46, 2.0, 0.88),
}


@pytest.mark.parametrize("scenario", sorted(BOUNDS))
def test_ekf_accuracy_on_simulated_rides(rides, scenario):
    _, _, truth, est = rides[scenario]
    e, t = joined(est, truth)
    roll = accuracy(e["roll_deg"], t["roll_deg"])
    pitch = accuracy(e["pitch_deg"], t["pitch_deg"])
    base = accuracy(e["baseline_roll_deg"], t["roll_deg"])
    rmse_max, max_max, pitch_max, paper_roll_max, paper_pitch_max = BOUNDS[scenario]
    assert roll.rmse_deg < rmse_max, roll
    assert roll.max_abs_deg < max_max, roll
    assert pitch.rmse_deg < pitch_max, pitch
    assert roll.rmse_deg < base.rmse_deg, (roll, base)
    paper_roll = accuracy(e["paper_roll_deg"], t["roll_deg"])
    paper_pitch = accuracy(e["paper_pitch_deg"], t["pitch_deg"])
    assert paper_roll.rmse_deg < paper_roll_max, paper_roll
    assert paper_pitch.rmse_deg < paper_pitch_max, paper_pitch


def test_speed_follows_the_truth_through_both_counter_wraps(rides):
    ride, _, truth, est = rides["circuit"]
    fc = ride.front_count.astype(np.int64)
    fe = ride.front_edge_us.astype(np.int64)
    count_wraps = ride.t[1:][np.diff(fc) < -(1 << 15)]
    clock_wraps = ride.t[1:][np.diff(fe) < -(1 << 31)]
    assert count_wraps.size >= 1 and clock_wraps.size >= 1  # both happen mid-run
    e, t = joined(est, truth, skip_s=3.0)
    moving = t["speed_mps"] > 2.0
    err = e["speed_mps"][moving] - t["speed_mps"][moving]
    assert np.all(np.isfinite(err))
    # measured: max 2.0 m/s (front lock under the hardest braking), RMS 0.21 m/s
    assert np.max(np.abs(err)) < 3.0 and np.sqrt(np.mean(err**2)) < 0.35
    rel = t["t"] - t["t"][0] + 3.0
    for wrap in np.concatenate([count_wraps, clock_wraps]):
        near = (np.abs(rel - wrap) < 1.0) & (t["speed_mps"] > 2.0)
        # within tyre slip (rear +3 %, front lock under hard braking) of the truth: measured 1.2 m/s at 38 m/s
        assert np.all(np.abs(e["speed_mps"][near] - t["speed_mps"][near]) < 0.05 * t["speed_mps"][near] + 0.2)


def test_replay_is_deterministic(rides, tmp_path):
    _, log, _, est = rides["urban"]
    again = tmp_path / "again.csv"
    assert main(["replay", str(log), "--out", str(again)]) == 0
    assert again.read_bytes() == est.read_bytes()


def test_accuracy_table_with_truth(rides, capsys):
    _, log, truth, _ = rides["banked"]
    assert main(["replay", str(log), "--out", str(log.with_suffix(".t.csv")), "--truth", str(truth),
                 "--skip", "5"]) == 0
    out = capsys.readouterr().out
    assert "EKF (motoekf default)" in out and "EKF (the paper's)" in out
    assert "frequency separation" in out and "roll ESR" in out


def test_python_can_log_formats_replay_to_the_same_estimates(rides, tmp_path):
    """The same frames as .asc give the same estimates (timestamps kept to the format's precision)."""
    _, log, _, est = rides["urban"]
    asc = tmp_path / "urban.asc"
    frames = []
    with can.LogReader(str(log)) as reader, can.Logger(str(asc)) as writer:
        for i, msg in enumerate(reader):
            if i >= 20_000:
                break
            writer.on_message_received(msg)
            frames.append(msg)
    out = tmp_path / "asc.csv"
    assert main(["replay", str(asc), "--out", str(out)]) == 0
    a = load_csv_columns(out, ("roll_deg",))
    b = load_csv_columns(est, ("roll_deg",))
    n = a["roll_deg"].size
    assert n == 4000
    np.testing.assert_allclose(a["roll_deg"], b["roll_deg"][:n], atol=1e-3)


def log_with_bad_lines(path, bad: dict[int, str]):
    """A short simulated candump log with the given lines inserted (0-based positions)."""
    write_candump(simulate("urban", duration_s=6.0, seed=2), path)
    lines = path.read_text().splitlines()
    for pos, text in sorted(bad.items()):
        lines.insert(pos, text)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_malformed_log_lines_are_skipped_and_reported(tmp_path, capsys):
    log = log_with_bad_lines(tmp_path / "m.log", {100: "this is not candump", 200: "(1700000000.5) can0 101#ZZ"})
    assert main(["replay", str(log), "--out", str(tmp_path / "m.csv")]) == 0
    err = capsys.readouterr().err
    assert "skipped 2 malformed line(s)" in err and f"{log}:101" in err
    assert main(["replay", str(log), "--out", str(tmp_path / "m.csv"), "--strict"]) == 65


def test_bad_truth_file_is_a_clear_error(rides, tmp_path, capsys):
    _, log, _, _ = rides["urban"]
    bad = tmp_path / "bad.csv"
    bad.write_text("t,roll_deg,pitch_deg\n1.0,2.0,x\n")
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv"), "--truth", str(bad)]) == 65
    assert f"{bad}:2: not a number" in capsys.readouterr().err
    bad.write_text("time,roll\n1,2\n")
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv"), "--truth", str(bad)]) == 65
    assert "missing column(s) t, roll_deg, pitch_deg" in capsys.readouterr().err


def test_missing_log_and_bad_config(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "none.log")]) == 66
    bad = tmp_path / "c.yaml"
    bad.write_text("estimator: {preset: nope}\n")
    assert main(["replay", str(tmp_path / "none.log"), "--config", str(bad)]) == 78


def test_console_script_runs_as_a_module():
    r = subprocess.run([sys.executable, "-m", "motoekf", "--version"], capture_output=True, text=True, check=True)
    assert r.stdout.startswith("motoekf ")


def test_strict_replay_stops_at_the_first_malformed_line(tmp_path, capsys):
    log = log_with_bad_lines(tmp_path / "s.log", {50: "garbage"})
    out = tmp_path / "s.csv"
    assert main(["replay", str(log), "--out", str(out), "--strict"]) == 65
    err = capsys.readouterr().err
    assert f"{log}:51" in err
    partial = tmp_path / "s.partial.csv"
    assert not out.exists() and f"in {partial}" in err  # a partial result is never taken for a whole one
    assert 1 < len(partial.read_text().splitlines()) < 20  # stopped there, did not replay the rest


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 200.0])
def test_valid_while_wrong_seconds_count_each_sample_s_interval(tmp_path, rate_hz):
    """A sample flagged valid while 6 deg wrong counts for the interval it stands for, at any rate (it was
    always 0.01 s a sample)."""
    from motoekf.attitude_pipeline import VALID
    from motoekf.offline.replay import TruthComparison

    dt = 1.0 / rate_hz
    n = int(round(2.0 * rate_hz))
    truth = tmp_path / "truth.csv"
    truth.write_text("t,roll_deg,pitch_deg\n" + "".join(f"{k * dt:.6f},0.0,0.0\n" for k in range(n)))
    comparison = TruthComparison(truth)
    for k in range(n):
        wrong = rate_hz / 2 <= k < rate_hz  # half a second, from 0.5 s to 1 s
        comparison.add(k * dt, 6.0 if wrong else 0.0, 6.0 if wrong else 0.0, 0.0, 0.0, 0.0, VALID, 1.0)
    result = comparison.result()
    assert result["valid_wrong_s"] == pytest.approx(0.5, abs=1e-9)
    assert result["valid_wrong_pitch_s"] == pytest.approx(0.5, abs=1e-9)


def test_the_summary_gives_every_step_a_fate_and_warns_when_none_was_valid(tmp_path, capsys):
    """A replay whose steps were all not valid says so on stderr (it exited 0 saying 'rejected samples 0');
    --strict makes it exit 65. The fates add up to the steps."""
    import re

    log = tmp_path / "r.log"
    assert main(["simulate", "--duration", "2", "--out", str(log)]) == 0  # the first seconds: converging
    capsys.readouterr()
    for strict, code in ((False, 0), (True, 65)):
        assert main(["replay", str(log), "--out", str(tmp_path / "r.csv"), *(["--strict"] if strict else [])]) == code
        out, err = capsys.readouterr()
        steps, valid, rejected, degraded, other = map(int, re.search(
            r"(\d+) estimator steps .*valid (\d+) .*input rejected (\d+), degraded (\d+), otherwise not valid (\d+)",
            out).groups())
        assert steps == valid + rejected + degraded + other and valid == 0
        assert f"warning: none of {steps} estimator steps was valid" in err and ("exit 65" in err) == strict


def test_step_fates_take_the_first_reason_that_applies():
    from motoekf.estimation.attitude_result import DEGRADED, INPUT_REJECTED, VALID
    from motoekf.offline.replay import StepFates

    fates = StepFates()
    for status in (VALID, VALID | DEGRADED, INPUT_REJECTED | DEGRADED, DEGRADED, 0):
        fates.add(status)
    assert (fates.valid, fates.input_rejected, fates.degraded, fates.other) == (2, 1, 1, 1)
    fates.add(INPUT_REJECTED)
    assert fates.main_cause().startswith("the input or E2E checks")


def test_frames_out_of_a_log_that_holds_our_output_replaces_it_not_doubles_it(tmp_path, capsys):
    """A log recorded beside the service already has MOTOEKF_* frames: --frames-out wrote them twice
    (6002 attitude frames for 3001 steps); now the log's own are left out, counted, and ours written."""
    log, once, twice = tmp_path / "r.log", tmp_path / "once.log", tmp_path / "twice.log"
    assert main(["simulate", "--duration", "3", "--out", str(log)]) == 0
    assert main(["replay", str(log), "--out", str(tmp_path / "a.csv"), "--frames-out", str(once)]) == 0
    assert main(["replay", str(once), "--out", str(tmp_path / "b.csv"), "--frames-out", str(twice)]) == 0
    out = capsys.readouterr().out
    assert twice.read_text().count(" 300#") == once.read_text().count(" 300#") > 250
    assert sorted(twice.read_text().split("\n")) == sorted(once.read_text().split("\n"))
    assert "the log's own" in out and (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_frames_out_paces_our_attitude_frames_like_the_live_service(tmp_path, capsys):
    """A babbling trigger (2000 IMU_ACCEL frames in 0.2 s) is not mirrored into --frames-out: at most
    0.2 s / 5 ms + 2 attitude frames for it, as the live service sends (bus/attitude_frames.OutputPacer)."""
    import re

    log = tmp_path / "r.log"
    assert main(["simulate", "--duration", "3", "--out", str(log)]) == 0
    lines = log.read_text().splitlines()
    accel = [ln for ln in lines if " 101#" in ln]
    t_end = float(re.match(r"\((\d+\.\d+)\)", lines[-1]).group(1))
    payload = accel[-1].split("#")[1]
    flood = [f"({t_end + 0.0001 * (k + 1):.6f}) can0 101#{payload}" for k in range(2000)]
    (tmp_path / "flood.log").write_text("\n".join(lines + flood) + "\n")
    out = tmp_path / "f.log"
    flood_log = tmp_path / "flood.log"
    assert main(["replay", str(flood_log), "--out", str(tmp_path / "f.csv"), "--frames-out", str(out)]) == 0
    sent = [float(re.match(r"\((\d+\.\d+)\)", ln).group(1)) for ln in out.read_text().splitlines() if " 300#" in ln]
    in_flood = [t for t in sent if t > t_end]
    assert len(sent) - len(in_flood) >= 295  # the ride before it: one a step (301 steps)
    assert len(in_flood) <= 0.2 / 0.005 + 2


@pytest.mark.parametrize("stamp", ["nan", "inf", "-inf", "1e12"])
def test_a_log_without_one_usable_timestamp_says_so(tmp_path, capsys, stamp):
    """Every frame's time unusable: the one line names that, not the IDs (which are all there)."""
    from motoekf.cli import main
    from motoekf.sim.ride_simulator import simulate, write_candump

    log = tmp_path / "ride.log"
    write_candump(simulate("urban", 1.0, seed=2), log)
    lines = [f"({stamp}) " + line.split(") ", 1)[1] for line in log.read_text().splitlines()]
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n")
    assert main(["replay", str(bad), "--out", str(tmp_path / "out.csv")]) == 65
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "has a usable timestamp" in err and "BadTimestamps" in err, err


class _Terminal:
    """stdout and stderr in one, as a terminal shows them (isatty True)."""

    def __init__(self):
        self.text = []

    def write(self, s):
        self.text.append(s)
        return len(s)

    def flush(self):
        pass

    def isatty(self):
        return True


def test_a_replay_on_a_terminal_shows_its_progress_and_clears_it(rides, tmp_path, monkeypatch):
    """One log: a bar of the file's bytes on stderr, blanked before the summary line; several: the logs' bar is
    blanked before each log's lines, which start a line of their own. The CSVs are the same as off a terminal."""
    log = rides["circuit"][1]
    quiet = tmp_path / "quiet.csv"
    assert main(["replay", str(log), "--out", str(quiet), "--engine", "python"]) == 0
    term = _Terminal()
    monkeypatch.setattr(sys, "stdout", term)
    monkeypatch.setattr(sys, "stderr", term)
    out = tmp_path / "shown.csv"
    assert main(["replay", str(log), "--out", str(out), "--engine", "python"]) == 0
    text = "".join(term.text)
    assert f"\rreplay {log.name} [" in text and "%" in text
    summary = text.index(f"{log}: ")
    assert text[:summary].rstrip(" ").endswith("\r")  # the bar's line blanked, the cursor at its start
    assert out.read_bytes() == quiet.read_bytes()
    term.text.clear()
    other = tmp_path / "other.log"
    other.write_bytes(log.read_bytes())
    assert main(["replay", str(log), str(other), "--out-dir", str(tmp_path / "many"), "--engine", "python"]) == 0
    text = "".join(term.text)
    for path in (log, other):
        before = text[:text.index(f"{path}: ")]
        assert before == "" or before.rstrip(" ").endswith("\r") or before.endswith("\n"), repr(before[-80:])
    assert "replay 2 logs [" in text
