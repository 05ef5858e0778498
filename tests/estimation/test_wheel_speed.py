"""Tests of motoekf.estimation.wheel_speed against an exact tooth-encoder model (SI units)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motoekf.estimation.wheel_speed import EncoderWheel, SpeedEstimate, SpeedSignalWheel, VehicleSpeed

TEETH = 48
RF = 0.30  # front rolling radius, m
RR = 0.31  # rear rolling radius, m
DT_FINE = 1e-4  # integration step of the model, s
FRAME_DT = 0.01  # encoder frame period, s


class Wheel:
    """Exact encoder: a wheel of radius r rolling at v(t) = v0 + int a dt (clipped at 0).

    Teeth pass at distance multiples of 2 pi r / teeth; frames every FRAME_DT report the
    cumulative count mod 2^16 and the latest edge time in us (encoder clock, offset clock0_us) mod 2^32.
    """

    def __init__(self, acc, v0: float, tend: float, r: float = RF, count0: int = 0, clock0_us: int = 123456789):
        t = np.arange(0.0, tend + DT_FINE / 2, DT_FINE)
        a = acc(t) * np.ones_like(t)
        v = np.maximum(v0 + np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * DT_FINE)]), 0.0)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT_FINE)])
        a = np.gradient(v, DT_FINE)  # the acceleration actually realised (0 once stopped)
        pitch = 2 * math.pi * r / TEETH
        sk = (np.arange(math.floor(s[-1] / pitch - 0.37)) + 0.37) * pitch  # tooth edges at 0.37 pitch + k pitch
        i = np.clip(np.searchsorted(s, sk), 1, len(s) - 1)
        self.edges = t[i - 1] + (sk - s[i - 1]) / (s[i] - s[i - 1]) * DT_FINE
        self.t, self.v, self.a = t, v, a
        self.count0, self.clock0_us, self.tend = count0, clock0_us, tend

    def frames(self, t0: float = 0.0, t1: float | None = None, drop: float = 0.0, seed: int = 0):
        """[(t_rx, count mod 2^16, edge_us mod 2^32)] for frames sent in [t0, t1); 0.4-0.9 ms bus latency."""
        rng = np.random.default_rng(seed)
        ts = np.arange(0.0037, self.tend if t1 is None else t1, FRAME_DT)
        ts = ts[ts >= t0]
        n = np.searchsorted(self.edges, ts, side="right")
        out = []
        for tk, nk in zip(ts, n, strict=True):
            if drop and rng.random() < drop:
                continue
            e = self.edges[nk - 1] if nk > 0 else -0.5
            us = (int(round(e * 1e6)) + self.clock0_us) & 0xFFFFFFFF
            out.append((float(tk + 0.0004 + 0.0005 * rng.random()), (self.count0 + int(nk)) & 0xFFFF, us))
        return out

    def v_at(self, t):
        return np.interp(t, self.t, self.v)

    def a_at(self, t):
        return np.interp(t, self.t, self.a)


def replay(vs: VehicleSpeed, feeds, tend: float, t0: float = 0.0) -> tuple[np.ndarray, list[SpeedEstimate]]:
    """Feed frames [(wheel_obj, frames)] in receive order and call vs.update every 10 ms."""
    events = sorted((f[0], k, f) for k, (_, fr) in enumerate(feeds) for f in fr)
    ts = np.arange(t0 + 0.0105, tend, 0.01)
    out = []
    j = 0
    for t in ts:
        while j < len(events) and events[j][0] <= t:
            _, k, f = events[j]
            feeds[k][0].add_frame(*f)
            j += 1
        out.append(vs.update(float(t)))
    return ts, out


def arr(est, name):
    return np.array([getattr(e, name) for e in est])


def const(a):
    return lambda t: a + 0.0 * t


def ramp(t, t0, t1, a, rise=0.15):
    """Acceleration a between t0 and t1 with linear jerk ramps of `rise` s (m/s^2)."""
    return a * np.clip((t - t0) / rise, 0, 1) * np.clip((t1 - t) / rise, 0, 1)


@pytest.mark.parametrize("v0", [10.0, 30.0])
def test_constant_speed_within_half_percent(v0):
    m = Wheel(const(0.0), v0, 3.0)
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    ts, est = replay(vs, [(w, m.frames())], 3.0)
    V, A = arr(est, "speed_mps"), arr(est, "accel_mps2")
    ok = ts > 0.1
    assert np.all(np.abs(V[ok] / v0 - 1) < 0.005)
    assert np.max(np.abs(V[ok] / v0 - 1)) < 1e-3  # measured: 1e-6 (exact model, 1 us resolution)
    assert np.all(np.abs(A[ts > 0.5]) < 0.05)
    assert est[0].source == "none"  # a single frame gives no speed yet
    assert all(e.source == "front" and not e.standstill and not e.wheel_disagree for e in est[1:])


def ramp_profile(t):
    return ramp(t, 0.5, 2.5, 4.0) + ramp(t, 3.0, 4.5, -8.0)


def test_ramp_accel_and_brake():
    m = Wheel(ramp_profile, 10.0, 5.0)
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    ts, est = replay(vs, [(w, m.frames())], 5.0)
    V, A = arr(est, "speed_mps"), arr(est, "accel_mps2")
    assert np.all(np.isfinite(V[1:])) and np.all(np.isfinite(A[1:]))
    ev = np.abs(V - m.v_at(ts))[ts > 0.1]
    # measured: max |V err| 0.16 m/s (delay ~19 ms at 8 m/s^2)
    assert ev.max() < 0.25
    # steady accel / braking phases, 0.25 s after the jerk ramps: measured RMS 0.12, max 0.64 m/s^2
    # (window-span changes at low speed while braking)
    steady = ((ts > 0.9) & (ts < 2.3)) | ((ts > 3.4) & (ts < 4.3))
    assert np.sqrt(np.mean((A - m.a_at(ts))[steady] ** 2)) < 0.25
    assert np.max(np.abs(A - m.a_at(ts))[steady]) < 1.0
    # whole run including jerk ramps: measured RMS 0.9 m/s^2, max 2.0 m/s^2 (all delay, ~50 ms)
    ea = (A - m.a_at(ts))[ts > 0.1]
    assert np.sqrt(np.mean(ea**2)) < 1.2 and np.max(np.abs(ea)) < 2.6
    # the delay is comparable with the IMU's 7 Hz 2nd-order filter (32 ms), not much bigger
    lags = np.arange(0.0, 0.1, 0.001)
    ok = ts > 0.2
    rms = [np.sqrt(np.mean((A[ok] - m.a_at(ts[ok] - lag)) ** 2)) for lag in lags]
    assert 0.03 < lags[int(np.argmin(rms))] < 0.06  # measured 0.044 s


def test_count_and_clock_wrap_mid_run():
    tend = 4.0
    m = Wheel(const(0.0), 20.0, tend, count0=65500, clock0_us=2**32 - 2_000_000)
    fr = m.frames()
    counts = [c for _, c, _ in fr]
    stamps = [u for _, _, u in fr]
    assert counts[0] > 65400 and min(counts) < 100  # the count wraps within the run
    assert stamps[0] > 2**32 - 2_100_000 and min(stamps) < 2_000_000  # so does the clock, after ~2 s
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    ts, est = replay(vs, [(w, fr)], tend)
    V = arr(est, "speed_mps")
    assert np.all(np.abs(V[ts > 0.1] / 20.0 - 1) < 0.005)
    assert np.all(np.abs(arr(est, "accel_mps2")[ts > 0.5]) < 0.05)
    assert w.resets == 0


def test_wraps_during_acceleration():
    m = Wheel(lambda t: ramp(t, 0.2, 3.8, 3.0), 15.0, 4.0, count0=65000, clock0_us=2**32 - 1_500_000)
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    ts, est = replay(vs, [(w, m.frames())], 4.0)
    assert np.max(np.abs(arr(est, "speed_mps") - m.v_at(ts))[ts > 0.1]) < 0.1
    assert w.resets == 0


def braking_to_stop(t):
    return np.where(t > 0.5, -8.0, 0.0)


def test_standstill_decay_flag_and_restart():
    # 10 m/s, brake at -8 m/s^2 from 0.5 s (stop at ~1.75 s), stand until 4 s, then pull away at 3 m/s^2
    def acc(t):
        return np.where(t < 4.0, np.where(t < 1.76, braking_to_stop(t), 0.0), 3.0)

    tend = 6.0
    m = Wheel(acc, 10.0, tend)
    w = EncoderWheel(TEETH, RF, standstill_s=0.5)
    vs = VehicleSpeed(w, None)
    ts, est = replay(vs, [(w, m.frames())], tend)
    V, A, still = arr(est, "speed_mps"), arr(est, "accel_mps2"), arr(est, "standstill")
    assert np.all(np.isfinite(V[1:])) and np.all(np.isfinite(A[1:]))
    # measured max |dV/dt| 8.1 m/s^2 (braking) / ~10 at the restart (first speed after standstill is a step)
    assert np.all(np.abs(A[1:]) < 15.0)
    last_edge = m.edges[m.edges < 4.0][-1]
    first_new = m.edges[m.edges > 4.0][0]
    # after the last edge (and its frame), V decays monotonically to 0
    dec = (ts > last_edge + 0.011) & (ts < first_new)
    assert np.all(np.diff(V[dec]) <= 0)
    assert V[dec][0] > 0 and V[dec][-1] == 0.0
    # the pitch / time-since-edge bound holds (true distance moved < one pitch)
    pitch = 2 * math.pi * RF / TEETH
    # (elapsed time is counted from the first frame showing the edge, minus jitter_s: <= 25 ms late)
    late = dec & (ts > last_edge + 0.05)
    assert np.all(V[late] <= pitch / (ts[late] - last_edge - 0.025))
    # while braking V follows the truth
    braking = (ts > 0.6) & (ts < last_edge - 0.15)  # above ~1.2 m/s; below, V is held between teeth
    assert np.max(np.abs(V - m.v_at(ts))[braking]) < 0.3
    # standstill flag: not while moving, set standstill_s after the last edge, cleared on restart
    assert not still[ts < last_edge].any()
    assert not still[(ts > last_edge) & (ts < last_edge + 0.5 - 0.02)].any()
    assert still[(ts > last_edge + 0.5 + 0.03) & (ts < first_new)].all()
    assert np.all(V[still] == 0.0)
    assert abs(A[(ts > 3.0) & (ts < 4.0)]).max() < 0.05  # settled at rest
    # restart: not standstill once the wheel turns again, V tracks the truth after a few teeth
    assert not still[ts > first_new + 0.02].any()
    moving = ts > 4.5
    assert np.max(np.abs(V - m.v_at(ts))[moving]) < 0.15
    # measured at 3-6 m/s: max |dV/dt err| 0.44 m/s^2 (window-span ripple at low speed)
    assert np.max(np.abs(A - 3.0)[ts > 5.0]) < 0.6
    assert np.sqrt(np.mean((A - 3.0)[ts > 5.0] ** 2)) < 0.25


def test_startup_at_rest_is_nan_then_zero():
    w = EncoderWheel(TEETH, RF, standstill_s=0.5)
    assert math.isnan(w.speed(0.0))
    vs = VehicleSpeed(w, None)
    est = []
    for k in range(100):
        t = 0.01 * k
        w.add_frame(t, 1234, 999_999)
        est.append(vs.update(t + 0.001))
        if k == 20:
            assert math.isnan(w.speed(t + 0.001))
    assert est[20].source == "none" and est[48].source == "none"
    assert est[-1].speed_mps == 0.0 and est[-1].standstill and est[-1].source == "front"
    assert est[-1].accel_mps2 == 0.0


def test_front_lost_falls_back_to_rear():
    tend = 3.0
    mf = Wheel(const(1.0), 12.0, tend, r=RF)
    mr = Wheel(const(1.0), 12.0, tend, r=RR, count0=40000, clock0_us=77)
    f, r = EncoderWheel(TEETH, RF), EncoderWheel(TEETH, RR)
    vs = VehicleSpeed(f, r)
    ts, est = replay(vs, [(f, mf.frames(t1=1.5)), (r, mr.frames())], tend)
    src = arr(est, "source")
    V, A = arr(est, "speed_mps"), arr(est, "accel_mps2")
    assert np.all(src[(ts > 0.1) & (ts < 1.5)] == "front")
    assert np.all(src[ts > 1.5 + 0.1 + 0.02] == "rear")
    assert np.all(np.isnan(arr(est, "front_mps")[ts > 1.63]))
    # measured 0.031 m/s (front held/extrapolated for stale_s after its last frame)
    assert np.max(np.abs(V - mr.v_at(ts))[ts > 0.1]) < 0.05
    # measured: max 0.43 m/s^2 deviation around the switch, 0.03 elsewhere
    assert np.max(np.abs(A - 1.0)[ts > 0.5]) < 0.6
    assert np.max(np.abs(A - 1.0)[(ts > 0.5) & (ts < 1.5)]) < 0.08
    assert not arr(est, "wheel_disagree").any()
    # preferring the rear: rear drives V while it is available
    f2, r2 = EncoderWheel(TEETH, RF), EncoderWheel(TEETH, RR)
    vs2 = VehicleSpeed(f2, r2, source="rear")
    ts, est = replay(vs2, [(f2, mf.frames()), (r2, mr.frames(t1=1.5))], tend)
    src = arr(est, "source")
    assert np.all(src[(ts > 0.1) & (ts < 1.5)] == "rear") and np.all(src[ts > 1.65] == "front")


def test_no_wheel_gives_none():
    vs = VehicleSpeed(None, None)
    e = vs.update(1.0)
    assert e.source == "none" and math.isnan(e.speed_mps) and not e.standstill and not e.wheel_disagree
    vs = VehicleSpeed(EncoderWheel(), SpeedSignalWheel())
    assert vs.update(0.0).source == "none"


def test_wheelie_sets_wheel_disagree():
    # front wheel lifts at 1 s and is braked to a stop; rear keeps driving at 15 m/s
    tend = 4.0
    mf = Wheel(lambda t: np.where(t > 1.0, -15.0, 0.0), 15.0, tend, r=RF)
    mr = Wheel(const(0.5), 15.0, tend, r=RR)
    f, r = EncoderWheel(TEETH, RF), EncoderWheel(TEETH, RR)
    vs = VehicleSpeed(f, r, disagree_hold_s=0.2)
    ts, est = replay(vs, [(f, mf.frames()), (r, mr.frames())], tend)
    dis = arr(est, "wheel_disagree")
    assert not dis[ts < 1.2].any()
    # |Vf - Vr| exceeds max(1.5, 0.2 * Vr) ~ 3 m/s at ~1.2 s; flagged 0.2 s later, and stays
    assert dis[ts > 1.5].all()
    assert np.all(arr(est, "source")[1:] == "front")
    assert not arr(est, "standstill").any()  # the front stopped but the rear is turning


def test_wheel_disagree_needs_hold_time():
    f, r = SpeedSignalWheel(), SpeedSignalWheel()
    vs = VehicleSpeed(f, r, disagree_hold_s=0.2)
    flags = []
    for k in range(100):
        t = 0.01 * k
        f.add_speed(t, 20.0)
        r.add_speed(t, 26.0 if 0.2 <= t < 0.35 or t >= 0.5 else 20.0)  # 0.15 s glitch, then lasting
        flags.append(vs.update(t).wheel_disagree)
    flags = np.array(flags)
    assert not flags[:50].any() and not flags[50:69].any() and flags[71:].all()
    f.add_speed(1.0, math.nan)  # ignored
    assert not vs.update(1.0).wheel_disagree or f.speed(1.0) == 20.0


def test_speed_signal_wheel():
    w = SpeedSignalWheel(standstill_mps=0.3)
    assert math.isnan(w.speed(0.0))
    w.add_speed(0.0, 12.5)
    assert w.speed(0.01) == 12.5
    for bad in (-1.0, math.nan, math.inf, None, "x"):
        w.add_speed(0.02, bad)  # ignored
    assert w.speed(0.03) == 12.5
    w.add_speed(0.04, 0.2)
    assert w.speed(0.05) == 0.0  # below standstill_mps
    w.add_speed(0.06, 3.0)
    assert w.speed(0.06 + 0.4) == 3.0 and math.isnan(w.speed(0.06 + 0.6))  # stale after 0.5 s
    w.reset()
    assert math.isnan(w.speed(0.07))

    # as VehicleSpeed inputs: ramp at 2 m/s^2 broadcast at 50 Hz
    f, r = SpeedSignalWheel(), SpeedSignalWheel()
    vs = VehicleSpeed(f, r)
    est = []
    for k in range(300):
        t = 0.01 * k
        if k % 2 == 0:
            f.add_speed(t, 5.0 + 2.0 * t)
            r.add_speed(t, 5.2 + 2.0 * t)
        est.append(vs.update(t + 0.001))
    assert all(e.source == "front" for e in est)
    assert abs(est[-1].speed_mps - (5.0 + 2.0 * 2.98)) < 0.05
    assert abs(np.mean([e.accel_mps2 for e in est[150:]]) - 2.0) < 0.1
    assert not any(e.wheel_disagree or e.standstill for e in est)
    f.add_speed(3.0, 0.0)
    r.add_speed(3.0, 0.0)
    assert vs.update(3.01).standstill


def test_lost_frames_30_percent():
    tend = 5.0
    m = Wheel(ramp_profile, 10.0, tend)
    for seed in range(3):
        w = EncoderWheel(TEETH, RF)
        vs = VehicleSpeed(w, None)
        ts, est = replay(vs, [(w, m.frames(drop=0.3, seed=seed))], tend)
        V, A = arr(est, "speed_mps"), arr(est, "accel_mps2")
        assert np.all(arr(est, "source")[ts > 0.1] == "front")
        assert np.all(np.isfinite(V[ts > 0.1])) and np.all(np.isfinite(A[ts > 0.1]))
        # measured over 3 seeds: max |V err| 0.31-0.37 m/s (braking at 8 m/s^2 across 30-50 ms gaps),
        # RMS dV/dt err 0.88-0.98 m/s^2, max 3.2-4.4 m/s^2 (no loss: 0.9 and 2.0)
        assert np.max(np.abs(V - m.v_at(ts))[ts > 0.2]) < 0.5
        ea = (A - m.a_at(ts))[ts > 0.2]
        assert np.sqrt(np.mean(ea**2)) < 1.2 and np.max(np.abs(ea)) < 6.0
        assert w.resets == 0


def test_garbage_does_not_crash_and_recovers():
    m = Wheel(const(0.0), 15.0, 3.0)
    fr = m.frames()
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    bad = {
        50: (None, 5000, 1),  # backwards count by a lot
        60: (None, None, -12345),  # edge time backwards
        70: (None, None, "junk"),  # not a number
        80: (None, 3.7, math.nan),
        90: (None, 0, 0),
    }
    ts = []
    est = []
    for k, (t_rx, c, us) in enumerate(fr):
        w.add_frame(t_rx, c, us)
        if k in bad:
            _, bc, bu = bad[k]
            try:
                bc2 = c - bc if isinstance(bc, int) and bc > 100 else (c if bc is None else bc)
                bu2 = (us + bu) if isinstance(bu, int) and bu < 0 else (us if bu is None else bu)
            except TypeError:
                bc2, bu2 = bc, bu
            w.add_frame(t_rx + 0.001, bc2, bu2)
        w.add_frame(math.nan, c, us)  # ignored
        t = t_rx + 0.002
        ts.append(t)
        est.append(vs.update(t))
    ts = np.array(ts)
    V, A = arr(est, "speed_mps"), arr(est, "accel_mps2")
    assert w.resets >= 3
    assert np.all(np.isfinite(A[np.isfinite(V)]))
    good = ts > 1.1  # well after the last garbage frame (0.9 s)
    assert np.all(np.abs(V[good] / 15.0 - 1) < 0.005)
    assert np.all(np.isfinite(V[ts > 0.1]) | (arr(est, "source")[ts > 0.1] == "none"))
    vs.update(math.nan)  # does not raise
    vs.update(ts[-1])


def test_reset_and_validation():
    w = EncoderWheel()
    w.add_frame(0.0, 10, 1000)
    w.add_frame(0.01, 12, 8000)
    assert w.speed(0.01) > 0
    w.reset()
    assert math.isnan(w.speed(0.02))
    with pytest.raises(ValueError):
        EncoderWheel(teeth=0)
    with pytest.raises(ValueError):
        VehicleSpeed(None, None, source="left")


def test_locking_front_under_braking_hands_v_to_the_rear():
    """Hard braking at -8 m/s^2; the front locks up (4.2 m/s slower) for 0.5 s, the rear keeps rolling."""
    tend = 2.5
    lock = lambda t: np.where((t > 1.0) & (t < 1.15), -28.0, 0.0) + np.where((t > 1.5) & (t < 1.65), 28.0, 0.0)  # noqa: E731
    mf = Wheel(lambda t: -8.0 + lock(t), 30.0, tend, r=RF)
    mr = Wheel(const(-8.0), 30.0, tend, r=RR)
    f, r = EncoderWheel(TEETH, RF), EncoderWheel(TEETH, RR)
    vs = VehicleSpeed(f, r)
    ts, est = replay(vs, [(f, mf.frames()), (r, mr.frames())], tend)
    src, V, A = arr(est, "source"), arr(est, "speed_mps"), arr(est, "accel_mps2")
    locked = (ts > 1.25) & (ts < 1.5)
    assert (src[locked] == "rear").all()
    assert np.max(np.abs(V[locked] - mr.v_at(ts[locked]))) < 0.2  # measured 0.02 m/s
    assert (src[(ts > 0.1) & (ts < 0.95)] == "front").all() and (src[ts > 2.2] == "front").all()
    # dV/dt never beyond the physical limit, even while the front drops 4.2 m/s in 0.15 s
    assert np.all(np.abs(A[1:]) <= vs.max_accel_mps2)  # A[0]: no frame yet (nan)


def test_standstill_longer_than_the_edge_time_wrap_gives_no_spurious_speed():
    """Parked for 72 min (more than 2^32 us): the first edge after it is a fresh start, not 5 m/s."""
    w = EncoderWheel(TEETH, RF)
    vs = VehicleSpeed(w, None)
    pitch_us = int(round(2 * math.pi * RF / TEETH / 10.0 * 1e6))  # 10 m/s
    count, edge = 100, 1000
    t = 0.0
    for _ in range(50):  # rolling at 10 m/s, one tooth per frame is enough
        count, edge, t = count + 1, edge + pitch_us, t + pitch_us * 1e-6
        w.add_frame(t, count, edge)
        vs.update(t)
    parked = 2**32 * 1e-6 + 0.0074  # 71.6 min + 7.4 ms: mod 2^32 the new edge is 7.4 ms after the old one
    for k in range(1, 200):  # frames keep coming while parked, no edge
        w.add_frame(t + k * parked / 200, count, edge)
    t += parked
    edge = (edge + int(round(parked * 1e6))) % 2**32
    count += 1
    w.add_frame(t, count, edge)
    est = vs.update(t + 0.001)
    assert not est.speed_mps > 0.5  # nan (not enough edges yet) or ~0, never the phantom 5.3 m/s
    assert w.resets == 0


def test_any_object_with_speed_is_a_wheel():
    """VehicleSpeed takes anything with speed(t) (asked in Python), with the same estimates as our wheels."""

    class Wrapped:  # not one of ours: VehicleSpeed asks its speed(t)
        def __init__(self) -> None:
            self.inner = SpeedSignalWheel()

        def speed(self, t: float) -> float:
            return self.inner.speed(t)

    ours, theirs = SpeedSignalWheel(), Wrapped()
    a, b = VehicleSpeed(None, theirs, source="rear"), VehicleSpeed(None, ours, source="rear")
    sources = set()
    for k in range(200):
        t = 0.01 * k
        if k < 120 and k % 2 == 0:
            for w in (ours, theirs.inner):
                w.add_speed(t, 5.0 + 2.0 * t)
        ea, eb = a.update(t), b.update(t)
        assert repr(ea) == repr(eb)  # nan too
        sources.add(ea.source)
    assert sources == {"rear", "none"}


@settings(max_examples=60, deadline=None)
@given(lsb=st.sampled_from([1.0 / 64.0, 0.05, 0.1, 1.0 / 3.6]), accel=st.floats(-1.5, 1.5),
       v0=st.floats(14.0, 60.0), rate_hz=st.sampled_from([50.0, 100.0, 200.0]))
def test_a_quantised_speed_signal_that_repeats_its_value_does_not_run_away(lsb, accel, v0, rate_hz):
    """An ABS speed of lsb (m/s) per count, sent with every estimator sample, repeats its value for frames on end
    when the speed changes by less than a count between them: V stays within a count of the truth and dV/dt
    near the true one. (Extrapolating each repeat with the smoothed dV/dt fed it back into V: on the MM5.10
    layout V ran 7 m/s off, dV/dt to the 15 m/s^2 clip and back.) The ride stays above 5 m/s over its 6 s: v0 8 m/s
    braking at 1.5 m/s^2 made the truth negative, a speed the wheel refuses."""
    front, rear = SpeedSignalWheel(), SpeedSignalWheel()
    vehicle = VehicleSpeed(front, rear)
    dt = 1.0 / rate_hz
    worst_v = worst_a = 0.0
    for k in range(int(6.0 * rate_hz)):
        t = k * dt
        v = v0 + accel * t
        for wheel in (front, rear):
            wheel.add_speed(t - 0.2 * dt, math.floor(v / lsb) * lsb)
        est = vehicle.update(t)
        if t > 1.0:
            worst_v = max(worst_v, abs(est.speed_mps - v))
            worst_a = max(worst_a, abs(est.accel_mps2 - accel))
    assert worst_v <= 1.5 * lsb + abs(accel) * dt, (worst_v, lsb)
    assert worst_a <= 2.0 + 3.0 * lsb * rate_hz / 8.0, worst_a  # the count's steps through the 8 Hz filter
