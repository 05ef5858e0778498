"""The per-sample objects' plain functions compiled by numba = the Python their holders run, bit for bit.

input_integrity, gyro_bias, innovation_monitor, correction_monitor and frequency_separation keep
their state in a flat float vector ``s`` with constants ``prm``; the live service runs those
functions as Python (through the holder classes), the replay kernel runs them compiled. Here
randomized sequences (NaN and inf inputs, repeated values, gaps, backward and standing time,
standstills, gated axes, resets) go through both, and every output and the whole state must agree
exactly after every call.
"""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from motoekf.estimation import correction_monitor as cm
from motoekf.estimation import frequency_separation as fsep
from motoekf.estimation import gyro_bias as gb
from motoekf.estimation import innovation_monitor as im
from motoekf.estimation import input_integrity as ii
from motoekf.offline.jit_compiler import jit_functions, numba_missing_reason

MODULES = (ii, gb, im, cm, fsep)


def _times(rng: random.Random, n: int, dt: float = 0.01) -> list[float]:
    """n sample times (s): steps of dt with gaps, backward steps, repeats and the odd NaN or inf."""
    t, out = 100.0, []
    for _ in range(n):
        r = rng.random()
        t += (rng.choice((0.2, 1.5, -0.05, 0.0, 0.5 * dt)) if r < 0.03 else dt)
        out.append(rng.choice((math.nan, math.inf, -math.inf)) if rng.random() < 0.004 else t)
    return out


def _odd(rng: random.Random, x: float, p: float = 0.01) -> float:
    """x, or with probability p a NaN or an infinity."""
    return rng.choice((math.nan, math.inf, -math.inf)) if rng.random() < p else x


def _integrity_ops(rng: random.Random) -> list[tuple]:
    ops: list[tuple] = []
    base, g, a, v, mode, left = [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 9.8], 10.0, "noise", 0
    for t in _times(rng, 6000):
        if left <= 0:
            mode, left = rng.choice(("noise", "noise", "frozen", "stuck", "jumpy")), rng.randint(5, 80)
        left -= 1
        if mode != "frozen":  # frozen: the very same values again
            base = [0.9 * x + rng.gauss(0.0, 0.05) for x in base]
            g = list(base)
            a = [rng.gauss(0.0, 1.0), rng.gauss(0.0, 1.0), 9.8 + rng.gauss(0.0, 1.0)]
            if mode == "stuck":
                g[1] = 0.25  # one channel dead while the others move
            r = rng.random()
            if r < 0.01:
                g[rng.randrange(3)] = rng.choice((6.0, -7.5))  # beyond max_rate
            elif r < 0.02:
                a[rng.randrange(3)] = 95.0  # beyond max_accel
            elif r < 0.04:
                g[0] += 2.0  # a rate step beyond max_rate_change
            g = [_odd(rng, x, 0.003) for x in g]
            a = [_odd(rng, x, 0.002) for x in a]
        v = max(0.0, v + rng.gauss(0.0, 0.3)) if mode != "jumpy" else v + rng.choice((0.0, 8.0, -8.0))
        speed = _odd(rng, v, 0.005)
        ops.append(("check_imu", t, tuple(g), tuple(a), speed, rng.random() < 0.9))
        if rng.random() < 0.8:
            ops.append(("speed_ok", t, speed))
        if rng.random() < 0.002:
            ops.append(("reset",))
    return ops


def _gyro_bias_ops(rng: random.Random, fast_dt: float = 0.00025, frozen_n: int = 1500) -> list[tuple]:
    """Rides and standstills; ``fast_dt`` (s) and ``frozen_n`` (samples) fill the ring buffer by default."""
    ops: list[tuple] = []
    bias, t = (0.01, -0.02, 0.005), 0.0
    kinds = [rng.choice(("ride", "stop", "stop", "odd")) for _ in range(36)] + ["fast stop", "frozen clock"] * 2
    rng.shuffle(kinds)
    for kind in kinds:
        n, dt, glitches = rng.randint(50, 400), 0.01, 0.02
        if kind == "fast stop":
            n, dt, glitches = 2400, fast_dt, 0.0  # 4 kHz: more samples within tail_s than the ring holds
        elif kind == "frozen clock":
            n, glitches = 2000, 0.0
        for k in range(n):
            if kind == "frozen clock" and k > 10:
                dt = 0.0 if k < frozen_n else 0.01  # a clock standing still through a standstill
            t += dt if rng.random() >= glitches else rng.choice((-0.03, 0.0, 0.3))
            scale = 0.5 if kind == "ride" else 0.01
            gyro = tuple(b + rng.gauss(0.0, scale) for b in bias)
            if kind == "odd":
                gyro = tuple(_odd(rng, x, 0.05) for x in gyro)
            standstill = kind != "ride" and (glitches == 0.0 or rng.random() > 0.01)
            ops.append(("update", _odd(rng, t, 0.002 if glitches else 0.0), gyro, standstill))
        if rng.random() < 0.2:
            ops.append(("reset",))
    return ops


def _monitor_ops(rng: random.Random) -> list[tuple]:
    ops: list[tuple] = []
    offset, left = [0.0, 0.0, 0.0], 0
    for t in _times(rng, 6000):
        if left <= 0:
            offset = rng.choice(([0.0, 0.0, 0.0], [0.0, 0.6, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 2.0], [0.8, 0.35, 0]))
            left = rng.randint(20, 600)
        left -= 1
        e = tuple(_odd(rng, o + rng.gauss(0.0, 0.3), 0.003) for o in offset)
        gated = tuple(rng.random() < 0.05 for _ in range(3))
        sensor = tuple(abs(rng.gauss(0.0, 0.1)) for _ in range(3))
        ops.append(("update", t, e, gated, rng.uniform(0.0, 40.0), rng.gauss(0.0, 0.3), 9.80665,
                    abs(rng.gauss(0.0, 0.5)), sensor))
        if rng.random() < 0.002:
            ops.append(("reset",))
        ops.append(("degraded", t + rng.choice((0.0, 1.0, 3.0))))
    return ops


def _corrections_ops(rng: random.Random) -> list[tuple]:
    ops: list[tuple] = []
    rate, left, since, restart_in = 0.0, 0, 0.0, -1
    for t in _times(rng, 12000):
        if left <= 0:
            rate, left = rng.choice((0.0, 0.0, 0.05, -0.08)), rng.randint(50, 800)
        left -= 1
        since += 0.01
        d_roll = rate * 0.01 + rng.gauss(0.0, 1e-3)
        if rng.random() < 0.001:
            d_roll, restart_in = rng.choice((math.nan, math.inf)), rng.randint(1, 50)  # NaN sums until a restart
        var, q = _odd(rng, rng.uniform(1e-5, 4e-4), 0.002), rng.choice((0.0, rng.uniform(0.0, 1e-5)))
        drift = rng.choice((0.0, 0.0, 0.0, abs(rng.gauss(0.0, 0.005))))
        ops.append(("update", t, d_roll, rng.gauss(0.0, 1e-3), _odd(rng, since, 0.002), var, var * 1.3, q, q, drift,
                    drift * 0.5))
        restart_in -= 1
        r = rng.random()
        if r < 0.0005 or restart_in == 0:
            ops.append(("restart",))
            since = 0.0
        elif r < 0.0008:
            ops.append(("reset",))
        ops.append(("degraded", t + rng.choice((0.0, 5.0, 20.0))))
    return ops


def _baseline_ops(rng: random.Random) -> list[tuple]:
    ops: list[tuple] = []
    for t in _times(rng, 4000):
        ops.append(("step", t, _odd(rng, rng.gauss(0.0, 0.5)), _odd(rng, rng.gauss(0.0, 0.4)),
                    _odd(rng, rng.uniform(0.0, 60.0))))
        if rng.random() < 0.003:
            ops.append(("reset",))
    return ops


# holder class, its constructor arguments, the op generator, and per holder method:
# (compiled function, whether it takes prm, how the holder's arguments flatten)
CASES = {
    "integrity": (ii.InputIntegrity, (), _integrity_ops, {
        "check_imu": ("integrity_check_imu", True, lambda t, g, a, v, u: (t, *g, *a, v, u)),
        "speed_ok": ("integrity_speed_ok", True, lambda *a: a),
        "reset": ("integrity_reset", False, lambda: ())}),
    "gyro_bias": (gb.StandstillGyroBias, ((0.0, 0.0, 0.0),), _gyro_bias_ops, {
        "update": ("gyro_bias_step", True, lambda t, g, st: (t, *g, st)),
        "reset": ("gyro_bias_reset", False, lambda: ())}),
    "gyro_bias_each_sample": (gb.StandstillGyroBias, ((0.1, 0.0, -0.1), 0.2, 0.3, 0.2, 0.05, True, 0.0),
                              _gyro_bias_ops, {
        "update": ("gyro_bias_step", True, lambda t, g, st: (t, *g, st)),
        "reset": ("gyro_bias_reset", False, lambda: ())}),
    "monitor": (im.InnovationMonitor, (), _monitor_ops, {
        "update": ("monitor_update", True, lambda t, e, g, v, rr, grav, ls, allow: (t, *e, *g, v, rr, grav, ls,
                                                                                     *allow)),
        "degraded": ("monitor_degraded", False, lambda t: (t,)),
        "reset": ("monitor_reset", False, lambda: ())}),
    "corrections": (cm.CorrectionMonitor, (), _corrections_ops, {
        "update": ("corrections_update", True, lambda *a: a),
        "degraded": ("corrections_degraded", False, lambda t: (t,)),
        "restart": ("corrections_restart", False, lambda: ()),
        "reset": ("corrections_reset", False, lambda: ())}),
    "baseline": (fsep.FrequencySeparationRoll, (), _baseline_ops, {
        "step": ("baseline_step", True, lambda *a: a),
        "reset": ("baseline_reset", False, lambda: ())}),
}


def _same(a, b) -> bool:
    """Bit-identical results: the same type and value; floats by their bits, any NaN equal to any NaN."""
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return (isinstance(a, float) and isinstance(b, float)
                and ((math.isnan(a) and math.isnan(b)) or struct.pack("<d", a) == struct.pack("<d", b)))
    return type(a) is type(b) and a == b


def _first_state_difference(py: list[float], nb: np.ndarray) -> int | None:
    a = np.array(py, dtype=np.float64)
    nan_a, nan_b = np.isnan(a), np.isnan(nb)
    differ = (nan_a != nan_b) | (~nan_a & ~nan_b & (a.view(np.uint64) != nb.view(np.uint64)))
    return int(np.argmax(differ)) if differ.any() else None


def test_kernel_function_names_are_unique_across_the_modules():
    names = [f.__name__ for m in MODULES for f in m.KERNEL_FUNCTIONS]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)


@pytest.fixture(scope="module")
def compiled():
    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    import numba

    return jit_functions(numba.njit, [f for m in MODULES for f in m.KERNEL_FUNCTIONS])


def _replay(compiled, case: str, seed: int) -> tuple[object, list[tuple]]:
    """Every op through the holder and through the compiled functions; returns the holder and its results."""
    holder_class, args, make_ops, kernel = CASES[case]
    holder = holder_class(*args)
    s, prm = np.array(holder.s, dtype=np.float64), np.array(holder.prm, dtype=np.float64)
    results = []
    for k, (name, *op_args) in enumerate(make_ops(random.Random(seed))):
        function, takes_prm, flatten = kernel[name]
        want = getattr(holder, name)(*op_args)
        flat = flatten(*op_args)
        got = compiled[function](s, prm, *flat) if takes_prm else compiled[function](s, *flat)
        if name == "update" and case.startswith("gyro_bias"):
            got = (float(s[gb.S_BIAS_X]), float(s[gb.S_BIAS_Y]), float(s[gb.S_BIAS_Z]))
        assert _same(want, got), f"op {k} {name}{tuple(op_args)}: Python {want!r}, numba {got!r}"
        index = _first_state_difference(holder.s, s)
        assert index is None, (f"op {k} {name}{tuple(op_args)}: s[{index}] Python {holder.s[index]!r}, "
                               f"numba {s[index]!r}")
        results.append((name, want, list(holder.s)))
    return holder, results


@pytest.mark.numba
@pytest.mark.parametrize("seed", [1, 2])
def test_integrity_compiled_equals_python(compiled, seed):
    holder, results = _replay(compiled, "integrity", seed)
    verdicts = [r for name, r, _ in results if name == "check_imu"]
    for verdict in (ii.OK, ii.SKIP, ii.FROZEN, ii.OUT_OF_RANGE):  # the sequences reach every verdict
        assert verdicts.count(verdict) > 10, (verdict, verdicts.count(verdict))
    assert holder.speed_jumps > 5 and holder.frozen > 10 and holder.out_of_range > 10


@pytest.mark.numba
@pytest.mark.parametrize(("case", "seed"), [("gyro_bias", 1), ("gyro_bias", 2), ("gyro_bias_each_sample", 3)])
def test_gyro_bias_compiled_equals_python(compiled, case, seed):
    holder, results = _replay(compiled, case, seed)
    assert holder.updates >= 3  # standstills gave estimates
    assert max(s[gb.S_COUNT] for _, _, s in results) == gb.RING_CAPACITY  # the ring filled up
    assert len({r for name, r, _ in results if name == "update"}) > 3


@pytest.mark.numba
@pytest.mark.parametrize("seed", [1, 2])
def test_innovation_monitor_compiled_equals_python(compiled, seed):
    holder, results = _replay(compiled, "monitor", seed)
    assert holder.alarms > 5  # 20 and 22 alarms with seeds 1 and 2 when written
    states = [s for name, _, s in results if name == "update"]
    assert any(s[im.S_OPEN_ROLL] for s in states) and any(s[im.S_OPEN_PITCH] for s in states)
    degraded = [r for name, r, _ in results if name == "degraded"]
    assert any(degraded) and not all(degraded)


@pytest.mark.numba
@pytest.mark.parametrize("seed", [1, 2])
def test_correction_monitor_compiled_equals_python(compiled, seed):
    holder, results = _replay(compiled, "corrections", seed)
    assert holder.alarms >= 1  # 13 and 1 alarms with seeds 1 and 2 (a 15 s hold covers most of seed 2's)
    verdicts = {r for name, r, _ in results if name == "degraded"}
    assert verdicts == {True, False}
    quiet = [s[cm.S_QUIET] for name, _, s in results if name == "update"]
    assert 1.0 in quiet and 0.0 in quiet


@pytest.mark.numba
@pytest.mark.parametrize("seed", [1, 2])
def test_baseline_compiled_equals_python(compiled, seed):
    holder, results = _replay(compiled, "baseline", seed)
    rolls = [r for name, r, _ in results if name == "step"]
    assert sum(math.isfinite(r) and r != 0.0 for r in rolls) > len(rolls) // 2


def test_holders_keep_their_vectors_in_place():
    """A holder's s and prm stay the same list objects (a kernel may hold them): through reset, restart and a
    new params, which change the constants in place."""
    holders = [ii.InputIntegrity(), gb.StandstillGyroBias(), im.InnovationMonitor(), cm.CorrectionMonitor(),
               fsep.FrequencySeparationRoll()]
    vectors = [(h.s, h.prm) for h in holders]
    for h in holders:
        h.reset()
    holders[3].restart()
    holders[0].params = ii.IntegrityParams(max_rate=1.0)
    holders[2].params = im.MonitorParams(hold_s=7.0)
    holders[3].params = cm.CorrectionParams(hold_s=9.0)
    holders[1].min_s = 2.5
    assert all(h.s is s and h.prm is prm for h, (s, prm) in zip(holders, vectors, strict=True))
    assert holders[0].prm[ii.K_MAX_RATE] == 1.0 and holders[2].prm[im.K_HOLD] == 7.0
    assert holders[3].prm[cm.K_HOLD] == 9.0 and holders[1].prm[gb.K_MIN_S] == 2.5
