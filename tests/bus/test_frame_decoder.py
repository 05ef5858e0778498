"""Decoding and output encoding at the bus edge: SI values out, every bad frame counted."""

import math
import random

import cantools
import pytest

from motoekf.attitude_pipeline import CONVERGING, IMU_STALE, VALID, AttitudeResult
from motoekf.bus.attitude_frames import AttitudeFrameEncoder, DiagnosticsFrameEncoder
from motoekf.bus.frame_decoder import FrameDecoder, compile_struct
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config


@pytest.fixture(scope="module")
def config():
    return load_config(DEFAULT_CONFIG)


def test_decodes_to_si(config):
    dec = FrameDecoder(config)
    gyro = config.db.get_message_by_name("IMU_GYRO")
    data = gyro.encode({"GyroX": 10.0, "GyroY": -20.0, "GyroZ": 30.0, "GyroCounter": 3})
    values = dict(zip(dec.keys(0x100), dec.decode(0x100, data), strict=True))
    assert values["gyro_x"] == pytest.approx(math.radians(10.0))
    assert values["gyro_z"] == pytest.approx(math.radians(30.0))
    wheel = config.db.get_message_by_name("WHEEL_FRONT")
    data = wheel.encode({"FrontToothCount": 65535, "FrontEdgeTime": 2**32 - 1, "FrontCounter": 0})
    assert dec.keys(0x110) == ("front.tooth_count", "front.edge_time")
    assert dec.decode(0x110, data) == (65535, 2**32 - 1)


@pytest.mark.parametrize("config_name", ["motoekf.yaml", "mm710_abs.yaml"])
def test_compiled_decoding_equals_cantools_on_random_payloads(config_name):
    """The struct fast path gives exactly cantools' values (then x SI factor) for every input message."""
    cfg = load_config(REPO_ROOT / "config" / config_name)
    dec = FrameDecoder(cfg)
    rnd = random.Random(5)
    for frame_id in dec.frame_ids:
        plan = dec._plans[frame_id]
        assert plan.fast is not None or not plan.names  # the shipped layouts are all byte-aligned
        message = cfg.db.get_message_by_frame_id(frame_id)
        for _ in range(2000):
            data = bytes(rnd.randrange(256) for _ in range(message.length))
            ref = message.decode(data, decode_choices=False)
            got = dec.decode(frame_id, data)
            factors = [s[2] for s in plan.scaling]
            expected = tuple(ref[n] * f if f != 1.0 else ref[n] for n, f in zip(plan.names, factors, strict=True))
            in_range = all(
                lo <= ref[n] <= hi for n, (_, _, _, lo, hi) in zip(plan.names, plan.scaling, strict=True)
            )
            assert got == (expected if in_range else None)


def test_compile_struct_layouts():
    db = cantools.database.load_string(
        """VERSION ""
BU_: A
BO_ 1 M: 8 A
 SG_ a : 8|16@1- (1,0) [0|0] "" A
 SG_ b : 32|8@1+ (1,0) [0|0] "" A
 SG_ c : 3|4@1+ (1,0) [0|0] "" A
 SG_ d : 55|16@0+ (1,0) [0|0] "" A
""",
        database_format="dbc",
    )
    m = db.get_message_by_name("M")
    s = compile_struct(m, ["b", "a"])  # out of order, with gaps
    data = bytes([0xFF, 0x34, 0x12, 0x00, 0x7F, 0, 0, 0])
    assert s.unpack_from(data) == (0x7F, 0x1234)
    assert compile_struct(m, ["c"]) is None  # not byte-aligned: cantools decodes it
    assert compile_struct(m, ["d"]).unpack_from(bytes([0, 0, 0, 0, 0, 0, 0xAB, 0xCD])) == (0xABCD,)


def test_bad_frames_are_counted_by_kind(config):
    dec = FrameDecoder(config)
    assert dec.decode(0x555, b"\x00" * 8) is None  # not an input
    assert dec.decode(0x100, b"\x00" * 7) is None  # wrong length
    assert dec.decode(0x100, b"\x00" * 8, is_extended=True) is None  # same number, 29-bit
    assert dec.decode(0x100, b"\x00" * 8) is not None
    c = dec.counters
    assert (c.received, c.ignored, c.wrong_length, c.decoded) == (4, 2, 1, 1)
    assert c.decode_errors == 1
    assert "expected 8" in dec.last_error


def test_attitude_frame_round_trip_and_saturation(config):
    enc = AttitudeFrameEncoder(config.db, "MOTOEKF_ATTITUDE")
    msg = config.db.get_message_by_name("MOTOEKF_ATTITUDE")
    r = AttitudeResult(0.0, math.radians(-47.123), math.radians(2.5), math.radians(0.4), math.radians(9.0),
                       20.0, 1.0, 0.0, VALID, 1.0)
    d = msg.decode(enc.encode(r), decode_choices=False)
    assert d["Roll"] == pytest.approx(-47.12, abs=0.005)
    assert d["Pitch"] == pytest.approx(2.5, abs=0.005)
    assert d["RollStd"] == pytest.approx(0.4, abs=0.01)
    assert d["PitchStd"] == pytest.approx(5.1)  # saturated
    assert (d["Valid"], d["ImuStale"], d["AttitudeCounter"]) == (1, 0, 0)
    r2 = AttitudeResult(0.0, math.radians(120), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, IMU_STALE | CONVERGING, 0.0)
    d = msg.decode(enc.encode(r2), decode_choices=False)
    assert d["Roll"] == 90 and d["Valid"] == 0 and d["ImuStale"] == 1 and d["Converging"] == 1
    assert d["AttitudeCounter"] == 1


def test_non_finite_result_is_never_sent_as_valid(config):
    enc = AttitudeFrameEncoder(config.db, "MOTOEKF_ATTITUDE")
    msg = config.db.get_message_by_name("MOTOEKF_ATTITUDE")
    r = AttitudeResult(0.0, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, VALID, 0.0)
    d = msg.decode(enc.encode(r), decode_choices=False)
    assert d["Valid"] == 0 and math.isfinite(d["Roll"])


def test_diagnostics_frame(config):
    enc = DiagnosticsFrameEncoder(config.db, "MOTOEKF_DIAG")
    msg = config.db.get_message_by_name("MOTOEKF_DIAG")
    d = msg.decode(enc.encode({"FramesReceived": 2**32 + 5, "DecodeErrors": 10**6, "StaleEvents": 3,
                               "Resets": 1}))
    assert d == {"FramesReceived": 5, "DecodeErrors": 65535, "StaleEvents": 3, "Resets": 1}
