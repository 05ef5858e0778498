"""The sample-assembly functions compiled by numba give exactly the samples SampleAssembler gives.

SampleAssembler runs bus/sample_assembler.py's functions as Python (the decoded values a tuple,
integers as the decoder gives them); a batch kernel runs the same functions compiled (the values
a float64 row). Fed the frames of simulated rides with faults, odd values, out-of-order times,
resets and trigger frames whose values are dropped, both must give bit-identical samples and states.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from motoekf.bus.can_log import LogStats, read_log
from motoekf.bus.frame_decoder import FrameDecoder
from motoekf.bus.sample_assembler import (
    AP_PERMUTED,
    KERNEL_FUNCTIONS,
    SAMPLE_SIZE,
    Sample,
    SampleAssembler,
)
from motoekf.config import REPO_ROOT, load_config
from motoekf.estimation.wheel_speed import SOURCE_NAMES
from motoekf.offline import jit_compiler
from motoekf.sim.ride_simulator import simulate, write_candump_for_config

pytestmark = [pytest.mark.numba,  # .ci/run runs these again with the fast extra installed
              pytest.mark.skipif(bool(jit_compiler.numba_missing_reason()), reason=jit_compiler.numba_missing_reason()
                                 or "numba is installed")]

ODD_VALUES = (math.nan, math.inf, -math.inf, -1.0, 1e20, 3.7, -0.5)
DEFAULT = (REPO_ROOT / "config" / "motoekf.yaml").read_text()
# config variants: (name, text)
VARIANTS = {
    "encoders": DEFAULT,
    "speed signals": (REPO_ROOT / "config" / "mm710_abs.yaml").read_text(),
    "rotated, rear preferred": DEFAULT.replace("{x: +x, y: +y, z: +z}", "{x: -y, y: +x, z: +z}")
    .replace("{roll: 0.0, pitch: 0.0, yaw: 0.0}", "{roll: 2.0, pitch: -3.0, yaw: 1.5}")
    .replace("speed_source: front", "speed_source: rear"),
    "front wheel only": DEFAULT.replace("  rear_wheel:\n    tooth_count: WHEEL_REAR.RearToothCount\n"
                                        "    edge_time: WHEEL_REAR.RearEdgeTime\n", ""),
}


@pytest.fixture(scope="module")
def kernel():
    import numba

    return jit_compiler.jit_functions(lambda f: numba.njit(cache=False)(f), KERNEL_FUNCTIONS)


def bits(x) -> bytes:
    """The exact bytes of a vector of floats (so -0.0 != 0.0 and NaN == NaN)."""
    return np.asarray(x, dtype=np.float64).tobytes()


def flat(s: Sample) -> list[float]:
    """A Sample as the compiled functions write it (sample_assembler.Q_* order)."""
    e = s.speed
    return [s.t, *s.gyro, *s.accel, e.speed_mps, e.accel_mps2, e.front_mps, e.rear_mps,
            float(SOURCE_NAMES.index(e.source)), float(e.wheel_disagree), float(e.standstill),
            float(s.imu_stale), float(s.speed_stale), float(s.imu_updated)]


@pytest.mark.parametrize("variant", VARIANTS)
def test_compiled_assembly_matches_the_holder(tmp_path, kernel, variant):
    path = tmp_path / "config.yaml"
    path.write_text(VARIANTS[variant])
    assert VARIANTS[variant] != DEFAULT or variant == "encoders"
    config = load_config(path)
    log = tmp_path / "ride.log"
    write_candump_for_config(simulate("faults", duration_s=30.0, seed=3), log, config)
    decoder = FrameDecoder(config)
    asm = SampleAssembler(config, {i: decoder.keys(i) for i in decoder.frame_ids})
    assert (asm.ap[AP_PERMUTED] == 0.0) == (variant == "rotated, rear preferred")
    v = asm.vehicle_speed
    a, ap = np.array(asm.a), np.array(asm.ap)
    vectors = [np.array(x) for x in (v.fw, v.fp, v.rw, v.rp, v.vs, v.vp)]
    table = np.array(asm.action_rows)
    row_of = {fid: k for k, fid in enumerate(asm.action_ids)}
    out = np.zeros(SAMPLE_SIZE)
    rnd = random.Random(variant)
    seen = {"samples": 0, "speed_stale": 0, "imu_stale": 0, "dropped triggers": 0, "resets": 0}
    for t, fid, data, ext in read_log(log, LogStats(), frozenset(config.input_ids)):
        values = decoder.decode(fid, data, ext)
        if values is None:
            continue
        r = rnd.random()
        if r < 0.01:  # an odd value the decoder would not give, the same to both
            values = list(values)
            values[rnd.randrange(len(values))] = rnd.choice(ODD_VALUES)
            values = tuple(values)
        elif r < 0.02:
            t -= rnd.choice((0.03, 0.3))  # out of order
        elif r < 0.022:
            asm.reset()
            kernel["assembler_reset"](a, *vectors)
            seen["resets"] += 1
        if fid == asm.trigger_id and rnd.random() < 0.02:  # the E2E checks dropped its values
            got = asm.sample(t)
            kernel["assembler_sample"](a, ap, *vectors, t, out)
            seen["dropped triggers"] += 1
        else:
            got = asm.add(t, fid, values)
            taken = kernel["assembler_add"](a, ap, table[row_of[fid]], *vectors, t, np.array(values, dtype=np.float64),
                                            out)
            assert taken == (got is not None)
        if got is not None:
            assert bits(flat(got)) == bits(out), (t, got, out)
            seen["samples"] += 1
            seen["speed_stale"] += got.speed_stale
            seen["imu_stale"] += got.imu_stale
        assert bits(asm.a) == bits(a), t
        for held, compiled in zip((v.fw, v.rw, v.vs), (vectors[0], vectors[2], vectors[4]), strict=True):
            assert bits(held) == bits(compiled), t
    # measured: ~3000 samples of a 30 s ride, of them some stale (the faults and the odd frames)
    assert seen["samples"] > 2500 and seen["speed_stale"] > 0 and seen["imu_stale"] > 0, seen
    assert seen["dropped triggers"] > 10 and seen["resets"] > 10, seen
