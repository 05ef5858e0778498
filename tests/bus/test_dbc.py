"""The shipped DBC files: strict load, `cantools dump` without warnings, self-explanatory outputs."""

from __future__ import annotations

import subprocess
import sys
import warnings

import cantools
import pytest

from motoekf.config import REPO_ROOT

VENDOR_DBCS = ("mm510_abs.dbc",)  # shipped as their vendors wrote them (our messages come from motoekf.dbc)
DBCS = sorted(p for p in (REPO_ROOT / "dbc").glob("*.dbc") if p.name not in VENDOR_DBCS)


@pytest.mark.parametrize("path", DBCS, ids=lambda p: p.name)
def test_loads_strictly_without_warnings(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = cantools.database.load_file(str(path), strict=True)
    att = db.get_message_by_name("MOTOEKF_ATTITUDE")
    roll = att.get_signal_by_name("Roll")
    assert roll.scale <= 0.01 and roll.minimum == -90 and roll.maximum == 90 and roll.unit == "deg"
    assert att.get_signal_by_name("Valid").choices is not None
    assert db.get_message_by_name("MOTOEKF_DIAG").length == 8


@pytest.mark.parametrize("path", DBCS, ids=lambda p: p.name)
def test_cantools_dump_prints_no_warning(path):
    r = subprocess.run([sys.executable, "-W", "error", "-m", "cantools", "dump", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "warning" not in (r.stdout + r.stderr).lower()
    assert "MOTOEKF_ATTITUDE" in r.stdout


@pytest.mark.parametrize("name", VENDOR_DBCS)
def test_vendor_dbcs_load_strictly(name):
    db = cantools.database.load_file(str(REPO_ROOT / "dbc" / name), strict=True)
    assert db.messages and not any(m.name.startswith("MOTOEKF") for m in db.messages)


def test_candump_lines_decode_with_the_cantools_cli(tmp_path):
    """What a user pipes: `candump can0 | python -m cantools decode dbc/motoekf.dbc`."""
    db = cantools.database.load_file(str(REPO_ROOT / "dbc" / "motoekf.dbc"))
    att = db.get_message_by_name("MOTOEKF_ATTITUDE")
    data = att.encode({"Roll": -31.25, "Pitch": 1.5, "RollStd": 0.4, "PitchStd": 0.2, "Valid": 1, "ImuStale": 0,
                       "SpeedStale": 0, "Converging": 0, "WheelDisagree": 0, "Standstill": 0, "InputRejected": 0,
                       "Degraded": 0, "AttitudeCounter": 7})
    line = f"  vcan0  300   [8]  {' '.join(f'{b:02X}' for b in data)}\n"
    r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(REPO_ROOT / "dbc" / "motoekf.dbc")],
                       input=line, capture_output=True, text=True, timeout=120)
    assert "MOTOEKF_ATTITUDE" in r.stdout and "Roll: -31.25 deg" in r.stdout and "Valid: valid" in r.stdout, r.stdout


def test_checks_messages_are_as_allocated():
    """MOTOEKF_INPUT_CHECKS 0x302 and MOTOEKF_BUS_CHECKS 0x303: the fixed allocation of CONVENTIONS.md."""
    db = cantools.database.load_file(str(REPO_ROOT / "dbc" / "motoekf.dbc"), strict=True)
    allocation = {
        ("MOTOEKF_INPUT_CHECKS", 0x302): {"ImuFrozen": (0, 16), "InnovationGated": (16, 16), "InputOutOfRange": (32, 8),
                                          "EncoderResets": (40, 8), "SpeedJumps": (48, 8), "BadTimestamps": (56, 8)},
        ("MOTOEKF_BUS_CHECKS", 0x303): {"E2eCounterErrors": (0, 16), "E2eCrcErrors": (16, 16),
                                        "E2eStatusErrors": (32, 16), "ForeignOutputFrames": (48, 16)},
    }
    for (name, frame_id), signals in allocation.items():
        m = db.get_message_by_name(name)
        assert m.frame_id == frame_id and m.length == 8 and m.comment
        got = {s.name: (s.start, s.length) for s in m.signals}
        assert got == signals
        for s in m.signals:
            assert s.byte_order == "little_endian" and not s.is_signed and s.scale == 1 and s.comment, s.name


def test_our_dbc_gives_every_periodic_message_its_cycle_time():
    """GenMsgCycleTime (ms) for the 100 Hz inputs and the 1 Hz diagnostics; none for the attitude message, which
    goes out at the IMU's rate, paced by outputs.attitude_cycle_s (a DBC cycle would override the config's)."""
    from motoekf.bus.attitude_frames import AttitudeFrameEncoder
    from motoekf.config import DEFAULT_CONFIG, load_config

    db = cantools.database.load_file(str(REPO_ROOT / "dbc" / "motoekf.dbc"))
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert {n: cycles[n] for n in ("IMU_GYRO", "IMU_ACCEL", "WHEEL_FRONT", "WHEEL_REAR")} == dict.fromkeys(
        ("IMU_GYRO", "IMU_ACCEL", "WHEEL_FRONT", "WHEEL_REAR"), 10)
    assert all(cycles[n] == 1000 for n in ("MOTOEKF_DIAG", "MOTOEKF_INPUT_CHECKS", "MOTOEKF_BUS_CHECKS"))
    assert not cycles["MOTOEKF_ATTITUDE"]
    config = load_config(DEFAULT_CONFIG)
    assert AttitudeFrameEncoder(config.db, config.attitude_message, cycle_s=0.005).cycle_s == 0.005


@pytest.mark.parametrize("path", DBCS, ids=lambda p: p.name)
def test_no_line_of_our_dbcs_is_there_twice(path):
    """cantools loads a definition given twice without a word (the GenMsgCycleTime block once went in twice)."""
    lines = [ln for ln in path.read_text(encoding="cp1252").splitlines() if ln.strip()]
    twice = sorted({ln for ln in lines if lines.count(ln) > 1})
    assert not twice, twice[:5]
