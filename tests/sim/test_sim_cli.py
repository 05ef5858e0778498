"""`motoekf simulate` and `motoekf demo` on the command line: errors are one line with a sysexits code."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motoekf.cli import main
from motoekf.config import REPO_ROOT
from motoekf.offline.accuracy import load_csv_columns

MM710 = str(REPO_ROOT / "config" / "mm710_abs.yaml")


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("motoekf: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize(("argv", "code", "needles"), [
    (["--dbc", str(REPO_ROOT / "dbc" / "mm710_abs.dbc")], 78, ("mm710_abs.dbc", "WHEEL_FRONT", "--config")),
    (["--dbc", "no/such.dbc"], 78, ("no/such.dbc", "not found")),
    (["--duration", "0"], 64, ("--duration",)),
    (["--duration", "nan"], 64, ("--duration",)),
    (["--faults", "imu-frozen,frozen-wheel"], 64, ("frozen-wheel", "imu-frozen")),
    (["--config", "no/such.yaml"], 78, ("no/such.yaml",)),
])
def test_simulate_errors(tmp_path: Path, capsys, argv, code, needles):
    out = tmp_path / "x.log"
    assert main(["simulate", "--duration", "2", "--out", str(out), *argv]) == code
    _one_line_error(capsys, *needles)
    assert not out.exists()


def test_simulate_bad_dbc_file(tmp_path: Path, capsys):
    bad = tmp_path / "bad.dbc"
    bad.write_text("not a dbc\n")
    assert main(["simulate", "--duration", "2", "--out", str(tmp_path / "x.log"), "--dbc", str(bad)]) == 78
    _one_line_error(capsys, "bad.dbc", "cannot load")


def test_simulate_faults_scenario_and_list(tmp_path: Path, capsys):
    out = tmp_path / "f.log"
    assert main(["simulate", "--scenario", "faults", "--duration", "40", "--seed", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("faults: ")
    assert sum(line.startswith("  fault ") for line in printed) == 19  # 13 faults, some several times
    truth = load_csv_columns(tmp_path / "f.truth.csv", ("t", "fault"))
    assert int(truth["fault"].max()) > 0
    assert main(["simulate", "--faults", "wheel-lost-rear", "--duration", "20", "--out", str(out),
                 "--config", MM710]) == 0
    assert "fault wheel-lost-rear (bit 4096)" in capsys.readouterr().out


def test_demo_errors(tmp_path: Path, capsys):
    base = ["demo", "--out-dir", str(tmp_path / "d")]
    assert main([*base, "--duration", "2"]) == 64
    _one_line_error(capsys, "--duration", "5 s")
    assert main([*base, "--speedup", "0"]) == 64
    _one_line_error(capsys, "--speedup")
    assert main([*base, "--faults", "everything"]) == 64
    _one_line_error(capsys, "everything")
    assert main([*base, "--config", str(tmp_path / "none.yaml")]) == 78
    _one_line_error(capsys, "none.yaml")
    assert not (tmp_path / "d").exists()


def test_demo_with_the_mm710_layout(tmp_path: Path, capsys):
    """demo --config writes the ride in that config's bus layout, and the service reads it."""
    out = tmp_path / "d"
    assert main(["demo", "--config", MM710, "--duration", "8", "--speedup", "10", "--out-dir", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0 decode errors" in text and "EKF (motoekf default)" in text and "EKF (the paper's)" in text
    ids = {line.split(" ")[2].split("#")[0] for line in (out / "circuit.log").read_text().splitlines()}
    assert ids == {"174", "178", "17C", "1A0"}  # MM7_TX1..3, ABS_WHEEL_SPEED
    live = load_csv_columns(out / "circuit.live.csv", ("t", "roll_deg", "speed_mps"))
    assert live["speed_mps"].max() > 10.0  # the wheel speeds were understood


def test_simulate_writes_big_endian_inputs_and_replay_reads_them_alike(tmp_path):
    """A layout with a big-endian (Motorola) input signal, which check-config accepts: simulate --config died
    with NotImplementedError; now it writes it (through cantools), and the replay equals the little-endian one."""
    from motoekf.config import REPO_ROOT

    dbc = (REPO_ROOT / "dbc" / "motoekf.dbc").read_text(encoding="cp1252")
    assert " SG_ GyroX : 0|16@1- " in dbc
    (tmp_path / "be.dbc").write_text(dbc.replace(" SG_ GyroX : 0|16@1- ", " SG_ GyroX : 7|16@0- "),
                                     encoding="cp1252")
    cfg = (REPO_ROOT / "config" / "motoekf.yaml").read_text().replace("dbc: motoekf.dbc", "dbc: be.dbc")
    (tmp_path / "be.yaml").write_text(cfg)
    csv = {}
    for name, config in (("be", tmp_path / "be.yaml"), ("le", REPO_ROOT / "config" / "motoekf.yaml")):
        log = tmp_path / f"{name}.log"
        assert main(["check-config", str(config)]) == 0
        assert main(["simulate", "--config", str(config), "--duration", "8", "--out", str(log)]) == 0
        assert main(["replay", str(log), "--config", str(config), "--out", str(tmp_path / f"{name}.csv")]) == 0
        csv[name] = (tmp_path / f"{name}.csv").read_text()
    assert csv["be"] == csv["le"] and csv["be"].count("\n") > 700


def test_demo_never_overwrites_a_file_it_did_not_write(tmp_path: Path, capsys):
    """--out-dir pointing at a folder of the user's with a circuit.log in it: refused, one line, exit 73, the file
    as it was; the demo's own folder is rewritten by the next demo; the config itself as an output is refused."""
    mine = tmp_path / "rides"
    mine.mkdir()
    (mine / "circuit.log").write_text("my ride\n")
    fast = ["--duration", "6", "--speedup", "1000"]
    assert main(["demo", *fast, "--out-dir", str(mine)]) == 73
    _one_line_error(capsys, "circuit.log", "not a folder the demo wrote")
    assert (mine / "circuit.log").read_text() == "my ride\n"
    assert sorted(p.name for p in mine.iterdir()) == ["circuit.log"]
    own = tmp_path / "demo"
    assert main(["demo", *fast, "--out-dir", str(own)]) == 0
    assert main(["demo", *fast, "--out-dir", str(own)]) == 0  # its own files: rewritten
    capsys.readouterr()
    config = tmp_path / "cfg"
    config.mkdir()
    (config / "circuit.log").write_text((REPO_ROOT / "config" / "motoekf.yaml").read_text().replace(
        "dbc: motoekf.dbc", f"dbc: {REPO_ROOT / 'dbc' / 'motoekf.dbc'}"))
    (config / ".motoekf-demo").write_text("")
    assert main(["demo", *fast, "--config", str(config / "circuit.log"), "--out-dir", str(config)]) == 73
    _one_line_error(capsys, "is the input")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(duration=st.sampled_from([0.01, 0.05, 0.1, 0.5, 2.0]),
       rate=st.one_of(st.sampled_from([1e-300, 1e-9, 0.5, 5.0, 10.0, 20.0, 50.0, 100.0, 1000.0, 2000.0, 3.0]),
                      st.floats(1e-300, 1e4)))
def test_any_duration_and_rate_simulate_or_give_one_usage_line(tmp_path: Path, capsys, duration, rate):
    """`simulate --duration D --rate R`: a ride, or exit 64 and one line (a rate of 1e-300 Hz left fewer than two
    samples and died in numpy's gradient, exit 70; found by the argument fuzz test at 1000 examples)."""
    code = main(["simulate", "--duration", str(duration), "--rate", repr(rate), "--out", str(tmp_path / "r.log")])
    err = capsys.readouterr().err
    assert code in (0, 64), (code, err)
    if code:
        assert len(err.strip().splitlines()) == 1 and "internal error" not in err, err
