"""The attitude encoder's own packing gives cantools' bytes; other layouts still go through cantools."""

from __future__ import annotations

import math
import random

import cantools
import pytest

from motoekf.bus.attitude_frames import AttitudeFrameEncoder
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config
from motoekf.estimation.attitude_result import AttitudeResult

CONFIGS = [DEFAULT_CONFIG, REPO_ROOT / "config" / "mm710_abs.yaml", REPO_ROOT / "tests" / "vendor" / "bike.yaml"]


def random_results(n: int, seed: int) -> list[AttitudeResult]:
    rng = random.Random(seed)
    special = [0.0, -0.0, 1e-9, math.radians(90.0), -math.radians(90.0), math.radians(200.0), -math.radians(200.0),
               math.radians(0.005), math.radians(-0.005), math.radians(0.015), 0.1 + 0.2]
    out = []
    for _ in range(n):
        angles = [rng.choice(special) if rng.random() < 0.2 else rng.uniform(-2.0, 2.0) for _ in range(2)]
        stds = [rng.choice([0.0, 1e-12, math.radians(5.1), math.radians(20.0), math.radians(0.01)])
                if rng.random() < 0.2 else rng.uniform(0.0, 0.2) for _ in range(2)]
        out.append(AttitudeResult(rng.uniform(0, 100), *angles, *stds, 10.0, 0.5, 0.1, rng.randrange(256), 1.0))
    return out


def cantools_encoder(config) -> AttitudeFrameEncoder:
    enc = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals)
    enc._packed = None  # every frame through cantools' Message.encode, as before the packer existed
    return enc


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_packed_frames_are_cantools_frames(path):
    config = load_config(path)
    fast = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals)
    assert fast._packed is not None  # the shipped and the vendor's attitude messages are packed here
    slow = cantools_encoder(config)
    for r in random_results(3000, seed=len(str(path))):  # 3000 frames: the 4- and 8-bit counters wrap
        assert fast.encode(r) == slow.encode(r), r
    assert fast.counter == slow.counter


def test_non_finite_result_is_the_same_not_valid_frame():
    config = load_config(DEFAULT_CONFIG)
    fast, slow = AttitudeFrameEncoder(config.db, config.attitude_message), cantools_encoder(config)
    r = AttitudeResult(1.0, math.nan, 0.1, 0.01, 0.01, 1.0, 0.0, 0.0, 1 | 8, 0.0)
    assert fast.encode(r) == slow.encode(r)
    assert fast.encode_not_valid() == slow.encode_not_valid()


DBC = """VERSION ""
BU_: A
BO_ 512 BE_ATTITUDE: 8 A
 SG_ Roll : 7|16@0- (0.01,0) [-90|90] "deg" A
 SG_ Pitch : 23|16@0- (0.01,0) [-90|90] "deg" A
 SG_ RollStd : 39|8@0+ (0.02,0) [0|5.1] "deg" A
 SG_ PitchStd : 47|8@0+ (0.02,0) [0|5.1] "deg" A
 SG_ Valid : 48|1@1+ (1,0) [0|1] "" A
BO_ 513 WIDE_ATTITUDE: 8 A
 SG_ Roll : 0|16@1- (0.001,0) [-90|90] "deg" A
 SG_ Pitch : 16|16@1- (0.01,0) [-90|90] "deg" A
 SG_ RollStd : 32|8@1+ (0.02,0) [0|5.1] "deg" A
 SG_ PitchStd : 40|8@1+ (0.02,0) [0|5.1] "deg" A
"""


def test_other_layouts_go_through_cantools():
    db = cantools.database.load_string(DBC, "dbc")
    big = AttitudeFrameEncoder(db, "BE_ATTITUDE")
    assert big._packed is None  # big-endian signals: cantools packs them
    r = AttitudeResult(1.0, 0.3, -0.1, 0.01, 0.02, 1.0, 0.0, 0.0, 1, 0.0)
    assert big.encode(r) == db.get_message_by_name("BE_ATTITUDE").encode(
        {"Roll": math.degrees(0.3), "Pitch": math.degrees(-0.1), "RollStd": math.degrees(0.01),
         "PitchStd": math.degrees(0.02), "Valid": 1}, strict=False)
    # Roll's range (+-90 deg at 0.001) is beyond its 16 bits: packed like the others until it does not fit,
    # then cantools' own error, as before
    wide = AttitudeFrameEncoder(db, "WIDE_ATTITUDE")
    assert wide._packed is not None
    small = r._replace(roll=math.radians(10.0))
    assert wide.encode(small) == db.get_message_by_name("WIDE_ATTITUDE").encode(
        {"Roll": 10.0, "Pitch": math.degrees(-0.1), "RollStd": math.degrees(0.01), "PitchStd": math.degrees(0.02)},
        strict=False)
    with pytest.raises(Exception) as fast_error:
        wide.encode(r._replace(roll=math.radians(40.0)))
    with pytest.raises(Exception) as cantools_error:
        db.get_message_by_name("WIDE_ATTITUDE").encode({"Roll": 40.0, "Pitch": 0.0, "RollStd": 0.0, "PitchStd": 0.0},
                                                       strict=False)
    assert type(fast_error.value) is type(cantools_error.value)
