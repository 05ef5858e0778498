"""The wheel-speed functions compiled by numba give exactly what the Python holders give (SI units).

The holders (EncoderWheel, SpeedSignalWheel, VehicleSpeed) run the functions of
estimation/wheel_speed.py as Python; a batch kernel runs the same functions compiled. Fed the
same randomized frames (wraps, resets, NaN/inf, out-of-order times, standstill, the lock
hand-over, speed-signal and absent wheels), both must give bit-identical estimates and states.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from motoekf.estimation import wheel_speed as ws
from motoekf.estimation.wheel_speed import EncoderWheel, SpeedSignalWheel, VehicleSpeed
from motoekf.offline import jit_compiler

pytestmark = [pytest.mark.numba,  # .ci/run runs these again with the fast extra installed
              pytest.mark.skipif(bool(jit_compiler.numba_missing_reason()), reason=jit_compiler.numba_missing_reason()
                                 or "numba is installed")]

ODD_VALUES = (math.nan, math.inf, -math.inf, -1.0, 1e20, -1e20, 3.7, -0.5, 2.0**53 + 2.0, 65535.9)


@pytest.fixture(scope="module")
def kernel():
    import numba

    return jit_compiler.jit_functions(lambda f: numba.njit(cache=False)(f), ws.KERNEL_FUNCTIONS)


def bits(x) -> bytes:
    """The exact bytes of a vector of floats (so -0.0 != 0.0 and NaN == NaN)."""
    return np.asarray(x, dtype=np.float64).tobytes()


def speed_profile(rnd: random.Random, tend: float, lock: bool):
    """(t, v_front, v_rear) on a 1 ms grid: random accelerations, hard braking, stops; front dips when lock."""
    t = np.arange(0.0, tend, 1e-3)
    a = np.zeros_like(t)
    k = 0
    while k < len(t):
        n = rnd.randint(100, 800)
        a[k:k + n] = rnd.choice((0.0, 2.0, -3.0, -8.0, 4.0, -12.0))
        k += n
    v = np.maximum(rnd.uniform(0.0, 25.0) + np.cumsum(a) * 1e-3, 0.0)
    for _ in range(2):  # a stop longer than standstill_s
        k0 = rnd.randrange(len(t) - 1500)
        v[k0:k0 + rnd.randint(600, 1500)] = 0.0
    vf = v.copy()
    if lock:  # the front locks for 0.3 s while both brake
        k0 = rnd.randrange(len(t) // 4, len(t) // 2)
        v[k0:] = np.maximum(20.0 - 8.0 * (t[k0:] - t[k0]), 0.0)
        vf = v.copy()
        dip = np.clip((t - t[k0] - 0.3) / 0.1, 0, 1) * np.clip((t[k0] + 0.8 - t) / 0.1, 0, 1)
        vf = v * (1.0 - 0.4 * dip)
    return t, vf, v


def encoder_frames(rnd: random.Random, t, v, radius: float, teeth: int = 48):
    """[(t_rx, count, edge_us)] every ~10 ms of an encoder at speed v(t), with odd frames mixed in."""
    pitch = 2 * math.pi * radius / teeth
    s = np.concatenate([[0.0], np.cumsum(v[1:] * 1e-3)])
    count0 = rnd.choice((0, 65000, 65530, rnd.randrange(65536)))
    clock0 = rnd.choice((0, 2**32 - 300_000, rnd.randrange(2**32)))
    frames = []
    tk = rnd.uniform(0.0, 0.01)
    while tk < t[-1]:
        i = int(tk * 1e3)
        n = int(s[i] / pitch)
        j = max(int(np.searchsorted(s, n * pitch)), 1)  # the latest edge is between grid points j - 1 and j
        t_edge = t[j - 1] + (n * pitch - s[j - 1]) / max(s[j] - s[j - 1], 1e-12) * 1e-3 if n else 0.0
        edge = float((clock0 + int(round(t_edge * 1e6))) % 2**32)
        frame = [tk + rnd.uniform(0.0004, 0.0009), float((count0 + n) % 65536), edge]
        r = rnd.random()
        if r < 0.02:  # an odd value
            frame[rnd.choice((1, 2))] = rnd.choice(ODD_VALUES)
        elif r < 0.03:  # a sensor reset: the count jumps back
            frame[1] = float((int(frame[1]) - rnd.randint(1, 30000)) % 65536)
        elif r < 0.04:  # the edge time moves without a tooth
            frame[2] = float((int(frame[2]) + 5) % 2**32)
        elif r < 0.05:  # a non-finite receive time
            frame[0] = rnd.choice((math.nan, math.inf))
        if rnd.random() < 0.05:  # lost
            frame = None
        if frame is not None:
            frames.append(tuple(frame))
            if rnd.random() < 0.03:  # a stale repeat, received late (out of order)
                frames.append((frame[0] - 0.02, frame[1], frame[2]))
        tk += 0.01 if rnd.random() > 0.01 else rnd.uniform(0.05, 0.3)  # sometimes a gap (stale)
    return frames


def signal_frames(rnd: random.Random, t, v):
    """[(t_rx, speed_mps)] every 20 ms of a speed signal, with odd values mixed in."""
    frames = []
    for tk in np.arange(rnd.uniform(0, 0.02), t[-1], 0.02):
        if rnd.random() < 0.05:
            continue
        val = float(v[int(tk * 1e3)]) + rnd.gauss(0.0, 0.05)
        if rnd.random() < 0.03:
            val = rnd.choice(ODD_VALUES)
        frames.append((float(tk) + 0.0005, val))
    return frames


class Pair:
    """One wheel as a Python holder and as compiled-function state (numpy vectors)."""

    def __init__(self, kind: str, radius: float):
        self.kind = kind
        if kind == "encoder":
            self.holder = EncoderWheel(48, radius, history=16)
        elif kind == "signal":
            self.holder = SpeedSignalWheel()
        else:
            self.holder = None
        wp = self.holder.wp if self.holder is not None else ws.no_wheel_parameters()
        self.wp = np.array(wp)
        self.w = np.array(self.holder.w if self.holder is not None else ws.wheel_initial_state(wp))

    def feed(self, kernel, frame) -> None:
        if self.kind == "encoder":
            self.holder.add_frame(*frame)
            kernel["encoder_add_frame"](self.w, self.wp, *frame)
        else:
            self.holder.add_speed(*frame)
            kernel["signal_add_speed"](self.w, self.wp, *frame)

    def reset(self, kernel) -> None:
        if self.holder is not None:
            self.holder.reset()
        kernel["wheel_reset"](self.w, self.wp)

    def same_state(self) -> bool:
        return self.holder is None or bits(self.holder.w) == bits(self.w)


CASES = [("encoder", "encoder", "front", True), ("encoder", "encoder", "rear", False),
         ("encoder", "encoder", "front", False), ("signal", "signal", "front", True),
         ("encoder", "signal", "rear", False), ("encoder", "none", "front", False),
         ("none", "encoder", "front", False), ("none", "none", "front", False)]


def wheel_events(rnd, t, wheels, vf, vr) -> list:
    """Every wheel's frames (time, wheel index, frame), in time order."""
    events = []
    for k, (pair, v) in enumerate(zip(wheels, (vf, vr), strict=True)):
        if pair.kind == "encoder":
            frames = encoder_frames(rnd, t, v, 0.30 + 0.01 * k)
        elif pair.kind == "signal":
            frames = signal_frames(rnd, t, v)
        else:
            frames = []
        events += [(f[0] if f[0] == f[0] else 0.0, k, f) for f in frames]
    events.sort(key=lambda e: e[0])
    return events


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize(("front", "rear", "source", "lock"), CASES)
def test_compiled_wheels_match_the_holders(kernel, front, rear, source, lock, seed):
    rnd = random.Random(f"{front}{rear}{source}{lock}{seed}")
    tend = 12.0
    t, vf, vr = speed_profile(rnd, tend, lock)
    wheels = [Pair(front, 0.30), Pair(rear, 0.31)]
    events = wheel_events(rnd, t, wheels, vf, vr)
    vs = VehicleSpeed(wheels[0].holder, wheels[1].holder, source=source)
    vp, vstate = np.array(vs.vp), np.array(vs.vs)
    out = np.zeros(ws.ESTIMATE_SIZE)
    compared = {"source": set(), "hand-over": 0, "standstill": 0, "resets": 0}
    j = 0
    for tu in np.arange(0.0105, tend, 0.01):
        while j < len(events) and events[j][0] <= tu:
            wheels[events[j][1]].feed(kernel, events[j][2])
            j += 1
        tq = float(tu) if rnd.random() > 0.01 else rnd.choice((math.nan, float(tu) - 0.05, float(tu)))
        if rnd.random() < 0.002:  # a restart of everything
            vs.reset()
            kernel["vehicle_reset"](vstate, vp)
            for pair in wheels:
                pair.reset(kernel)
        est = vs.update(tq)
        kernel["vehicle_update"](vstate, vp, wheels[0].w, wheels[0].wp, wheels[1].w, wheels[1].wp, tq, out)
        assert bits(out[:4]) == bits(est[:4]), (tq, est, out)
        assert ws.SOURCE_NAMES[int(out[4])] == est.source and (out[5] == 1.0) == est.wheel_disagree \
            and (out[6] == 1.0) == est.standstill, (tq, est, out)
        assert bits(vstate) == bits(vs.vs) and all(pair.same_state() for pair in wheels), tq
        for k, pair in enumerate(wheels):
            if pair.holder is not None:
                assert bits([pair.holder.speed(tq)]) == bits([kernel["wheel_speed_at"](pair.w, pair.wp, tq)])
                if k == 1 and rnd.random() < 0.1:  # the odd query time of a wheel on its own
                    tx = tq + rnd.choice((-1.0, 0.3, math.inf, -math.inf))
                    assert bits([pair.holder.speed(tx)]) == bits([kernel["wheel_speed_at"](pair.w, pair.wp, tx)])
        compared["source"].add(est.source)
        compared["hand-over"] += est.source not in (source, "none") and est.front_mps == est.front_mps \
            and est.rear_mps == est.rear_mps
        compared["standstill"] += est.standstill
    for pair in wheels:
        compared["resets"] += getattr(pair.holder, "resets", 0)
    # the run went through what it is meant to cover
    if "none" not in (front, rear):
        assert compared["source"] >= {"front", "rear"}, compared
    if lock:
        assert compared["hand-over"] > 0, compared
    if front == "encoder" or rear == "encoder":
        assert compared["resets"] > 0 and compared["standstill"] > 0, compared
    if front == rear == "none":
        assert compared["source"] == {"none"}


def test_lock_hand_over_is_compiled_too(kernel):
    """Both wheels braking, the front much slower: the rear drives V, in both, until they agree again."""
    vs = VehicleSpeed(SpeedSignalWheel(), SpeedSignalWheel())
    vp, vstate = np.array(vs.vp), np.array(vs.vs)
    sources = []
    for k in range(60):
        t = 0.01 * k
        vr = 20.0 - 8.0 * t
        vf = vr * (0.7 if 0.2 <= t < 0.4 else 1.0)
        src, v = ws.vehicle_select(vs.vs, vs.vp, t, vf, vr, True, True)
        csrc, cv = kernel["vehicle_select"](vstate, vp, t, vf, vr, True, True)
        assert (src, v) == (csrc, cv) and bits(vstate) == bits(vs.vs)
        sources.append(ws.SOURCE_NAMES[int(src)])
    assert sources[:20] == ["front"] * 20 and "rear" in sources[21:40] and sources[-1] == "front"


@pytest.mark.parametrize("modulus, mask", [(65536.0, 0xFFFF), (4294967296.0, 0xFFFFFFFF)])
def test_mask_is_int_and(kernel, modulus, mask):
    rnd = random.Random(5)
    xs = [0.0, -0.0, -0.5, 0.5, -1.0, 65535.9, -65536.5, 2.0**52 + 2, -(2.0**53) - 4, 1e300, -1e300, 2.0**64]
    xs += [rnd.uniform(-1e12, 1e12) for _ in range(2000)]
    xs += [math.ldexp(rnd.random(), rnd.randint(0, 1000)) * rnd.choice((-1, 1)) for _ in range(2000)]
    for x in xs:
        ref = float(int(x) & mask)
        assert bits([ws.wheel_mask(x, modulus)]) == bits([ref]) == bits([kernel["wheel_mask"](x, modulus)]), x
