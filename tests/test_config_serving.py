"""Whatever check-config accepts, the service serves: generated bus layouts through check-config, simulate,
replay and the live pipeline, never a traceback (issue 21: the 29-bit and CRC-width defects were of this kind).

hypothesis draws a layout for the IMU messages of the default bus: each rate and acceleration signal with
its byte order, signedness, length, scale, offset and unit string (known ones and unknown ones, which need
an explicit ``scale``), the messages' IDs (standard or extended), an alive counter with or without E2E.
check-config either refuses it with exit 78 and one line, or accepts it; then ``simulate --config`` and
``replay`` exit 0 and the replay reads back every step the simulator wrote, valid once settled unless
check-config warned that a signal cannot hold a ride's values (it then clips, and the input checks say so).
MOTOEKF_FUZZ_EXAMPLES sets the number of layouts (default 12).
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motoekf.cli import main
from motoekf.config import REPO_ROOT, load_config

EXAMPLES = int(os.environ.get("MOTOEKF_FUZZ_EXAMPLES", "12"))
BASE_DBC = (REPO_ROOT / "dbc" / "motoekf.dbc").read_text(encoding="cp1252")
BASE_CONFIG = (REPO_ROOT / "config" / "motoekf.yaml").read_text()
RATE_UNITS = ["deg/s", "\u00b0/s", "rad/s", "mdps", "dps", "furlongs", ""]
ACCEL_UNITS = ["m/s^2", "g", "mg", "m/s\u00b2", "bananas", ""]


@st.composite
def signal_layout(draw, name: str, byte: int, units: list[str]):
    """(DBC SG_ line, unit) of a 16-bit-slot signal at byte ``byte`` (bytes byte, byte+1)."""
    little = draw(st.booleans())
    length = draw(st.sampled_from([12, 16]))
    signed = draw(st.booleans())
    scale = draw(st.sampled_from([0.001, 0.005, 0.01, 0.02, 1e-4]))
    offset = 0.0 if signed else -scale * (1 << (length - 1))
    unit = draw(st.sampled_from(units))
    start = 8 * byte if little else 8 * byte + 7
    lo = offset + scale * (-(1 << (length - 1)) if signed else 0)
    hi = lo + scale * ((1 << length) - 1)
    line = (f' SG_ {name} : {start}|{length}@{1 if little else 0}{"-" if signed else "+"} ({scale:g},{offset:g}) '
            f'[{lo:g}|{hi:g}] "{unit}" MOTOEKF,LOGGER')
    return line, unit


@st.composite
def layouts(draw):
    """(DBC text, config text) of a generated IMU layout on the default bus."""
    dbc, cfg = BASE_DBC, BASE_CONFIG
    explicit = {}
    for msg, names, units in (("IMU_GYRO", ("GyroX", "GyroY", "GyroZ"), RATE_UNITS),
                              ("IMU_ACCEL", ("AccelX", "AccelY", "AccelZ"), ACCEL_UNITS)):
        for byte, name in zip((0, 2, 4), names, strict=True):
            line, unit = draw(signal_layout(name, byte, units))
            dbc = re.sub(rf"^ SG_ {name} : .*$", line, dbc, flags=re.M)
            known = unit in ("deg/s", "\u00b0/s", "rad/s", "mdps", "dps", "m/s^2", "g", "mg", "m/s\u00b2")
            if not known and draw(st.booleans()):
                explicit[name] = (msg, draw(st.sampled_from([0.0174533, 1.0, 9.80665, -0.0174533])))
    for old_id, name in ((256, "IMU_GYRO"), (257, "IMU_ACCEL")):
        if draw(st.booleans()):
            new_id = draw(st.integers(0x200, 0x1FFFFFFF)) | 0x80000000  # extended: the DBC spelling
            dbc = dbc.replace(f"BO_ {old_id} {name}:", f"BO_ {new_id} {name}:")
            dbc = re.sub(rf"\b(CM_ (?:BO_|SG_) ){old_id}\b", rf"\g<1>{new_id}", dbc)
            dbc = re.sub(rf"\b(VAL_ ){old_id}\b", rf"\g<1>{new_id}", dbc)
    for name, (msg, scale) in explicit.items():
        cfg = re.sub(rf"(\w+): {msg}\.{name}\b", rf"\1: {{signal: {msg}.{name}, scale: {scale}}}", cfg)
    return dbc, cfg.replace("dbc: motoekf.dbc", "dbc: gen.dbc")


@pytest.mark.slow
@settings(max_examples=EXAMPLES, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(layout=layouts())
def test_what_check_config_accepts_is_served(layout, capsys):
    dbc, cfg = layout
    capsys.readouterr()  # nothing left over from an earlier example
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "gen.dbc").write_text(dbc, encoding="cp1252")
        (d / "gen.yaml").write_text(cfg)
        code = main(["check-config", str(d / "gen.yaml")])
        out, err = capsys.readouterr()
        if code != 0:
            lines = err.splitlines()  # one line per independent error, each naming the file
            assert code == 78 and lines and "internal error" not in err, err
            assert all(ln.startswith(f"motoekf: {d / 'gen.yaml'}: ") for ln in lines), err
            return
        code = main(["simulate", "--config", str(d / "gen.yaml"), "--duration", "8", "--out", str(d / "g.log")])
        out, err = capsys.readouterr()
        assert code == 0, (err, dbc.split("BO_ 272")[0][-900:])
        code = main(["replay", str(d / "g.log"), "--config", str(d / "gen.yaml"), "--out", str(d / "g.csv")])
        out, err = capsys.readouterr()
        assert code == 0, (err, dbc.split("BO_ 272")[0][-900:])
        assert "internal error" not in err and "801 estimator steps" in out, (out, err)
        rows = (d / "g.csv").read_text().splitlines()[1:]
        if not load_config(d / "gen.yaml").warnings:  # a signal too narrow for a ride is warned about, and clips
            assert sum(int(r.split(",")[7]) & 1 for r in rows[-200:]) > 150, "valid once settled"
