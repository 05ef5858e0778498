"""Faults injected by the ride simulator (ride_faults.py): each where and as documented, in the log."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import numpy as np
import pytest

from motoekf.bus.can_log import read_log
from motoekf.offline.accuracy import load_csv_columns
from motoekf.sim.ride_faults import FAULT_NAMES, Fault, parse_faults
from motoekf.sim.ride_simulator import DEFAULT_DBC, simulate, write_candump, write_truth_csv

T0 = 1_700_000_000.0
SEED = 3
DB = cantools.database.load_file(str(DEFAULT_DBC))
IDS = {name: DB.get_message_by_name(name).frame_id for name in
       ("WHEEL_FRONT", "WHEEL_REAR", "OPTICAL_TELEMETER", "IMU_GYRO", "IMU_ACCEL")}


class Log:
    """A candump log split by message: times (s from T0), payloads, file positions."""

    def __init__(self, path: Path) -> None:
        self.lines = path.read_text().splitlines()
        rows = list(read_log(path))
        self.t = np.array([r[0] - T0 for r in rows])
        self.ids = np.array([r[1] for r in rows])
        self.data = [r[2] for r in rows]

    def of(self, name: str) -> tuple[np.ndarray, list[bytes], np.ndarray]:
        pos = np.nonzero(self.ids == IDS[name])[0]
        return self.t[pos], [self.data[i] for i in pos], pos

    def decoded(self, name: str, signal: str) -> np.ndarray:
        _, data, _ = self.of(name)
        return np.array([DB.decode_message(IDS[name], d)[signal] for d in data], dtype=float)

    def by_cycle(self, name: str) -> dict[int, bytes]:
        """Payload of each cycle's frame, cycle from the time (valid outside the jitter window)."""
        t, data, _ = self.of(name)
        return {int(math.floor(ti * 100)): d for ti, d in zip(t, data, strict=True)}


@pytest.fixture(scope="module")
def faulted(tmp_path_factory):
    """The `faults` scenario (circuit, every fault once, 240 s) and the same ride without faults."""
    tmp = tmp_path_factory.mktemp("faults")
    ride = simulate("faults", seed=SEED)
    clean = simulate("circuit", 240.0, seed=SEED)
    write_candump(ride, tmp / "f.log", DEFAULT_DBC, t0=T0)
    write_truth_csv(ride, tmp / "f.truth.csv", t0=T0)
    write_candump(clean, tmp / "c.log", DEFAULT_DBC, t0=T0)
    return ride, clean, Log(tmp / "f.log"), Log(tmp / "c.log"), tmp


def _events(ride, fault: Fault):
    return [ev for ev in ride.faults if ev.bit == fault]


def test_fault_names_bits_and_parsing():
    bits = [int(f) for f in Fault]
    assert len(bits) == 13 and all(b & (b - 1) == 0 for b in bits) and len(set(bits)) == 13
    assert parse_faults("all") == tuple(FAULT_NAMES)
    assert parse_faults(" wheel-lost-rear,imu-frozen ,") == ("imu-frozen", "wheel-lost-rear")
    assert parse_faults("") == ()
    with pytest.raises(ValueError, match="unknown fault 'frozen'.*imu-frozen"):
        parse_faults("frozen")
    with pytest.raises(ValueError):
        simulate("slalom", 5.0, faults="nope")


def test_fault_column_is_the_events_and_every_fault_is_there(faulted):
    ride, _, _, _, tmp = faulted
    truth = load_csv_columns(tmp / "f.truth.csv", ("t", "roll_deg", "bank_deg", "grade_pct", "fault"))
    bits = truth["fault"].astype(np.int64)
    expected = np.zeros(len(ride.t), np.int64)
    for ev in ride.faults:
        expected[ev.start:ev.stop] |= ev.bit
    np.testing.assert_array_equal(expected, ride.fault)
    # rows are in time order: with receive-time jitter a late cycle moves down a row or two
    assert np.all(np.diff(truth["t"]) >= 0)
    (jitter,) = _events(ride, Fault.TIME_JITTER)
    away = np.ones(len(bits), bool)
    away[jitter.start - 3:jitter.stop + 3] = False
    np.testing.assert_array_equal(bits[away], expected[away])
    np.testing.assert_array_equal(np.sort(bits), np.sort(expected))
    assert {ev.bit for ev in ride.faults} == {int(f) for f in Fault}
    # 240 s: the faults do not overlap, except the two bias steps that stay to the end
    lasting = int(Fault.GYRO_BIAS_X | Fault.GYRO_BIAS_Y)
    others = bits & ~lasting
    assert np.all(others & (others - 1) == 0)
    assert np.all(others[bits & lasting != 0] == 0)
    assert (bits == 0).mean() > 0.5  # most of the ride is clean


def test_faulted_ride_is_the_clean_ride_outside_the_faults(faulted):
    ride, clean, _, _, _ = faulted
    for name in ("roll", "pitch", "speed", "dist_left"):
        np.testing.assert_array_equal(getattr(ride, name), getattr(clean, name))
    imu_faults = int(Fault.IMU_FROZEN | Fault.IMU_FROZEN_COUNTING | Fault.GYRO_BIAS_X | Fault.GYRO_BIAS_Y
                     | Fault.ACCEL_SPIKES | Fault.ACCEL_DROPOUT)
    ok = (ride.fault & imu_faults) == 0
    np.testing.assert_array_equal(ride.gyro[ok], clean.gyro[ok])
    np.testing.assert_array_equal(ride.accel_meas[ok], clean.accel_meas[ok])
    before_reset = ride.t < _events(ride, Fault.ENCODER_RESET_FRONT)[0].start_s
    np.testing.assert_array_equal(ride.front_count[before_reset], clean.front_count[before_reset])


def test_deterministic_by_seed(tmp_path: Path):
    a = simulate("circuit", 40.0, seed=8, faults="all")
    b = simulate("circuit", 40.0, seed=8, faults="all")
    c = simulate("circuit", 40.0, seed=9, faults="all")
    write_candump(a, tmp_path / "a.log")
    write_candump(b, tmp_path / "b.log")
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    spikes = lambda r: [ev.samples for ev in _events(r, Fault.ACCEL_SPIKES)]  # noqa: E731
    assert spikes(a) == spikes(b) and spikes(a) != spikes(c)
    # a fault is the same whichever other faults are on
    only = simulate("circuit", 40.0, seed=8, faults="accel-spikes")
    assert spikes(only) == spikes(a)
    np.testing.assert_array_equal(only.fault, a.fault & int(Fault.ACCEL_SPIKES))


@pytest.mark.parametrize("fault", [Fault.IMU_FROZEN, Fault.IMU_FROZEN_COUNTING])
def test_frozen_imu_repeats_the_last_payload(faulted, fault):
    ride, _, log, _, _ = faulted
    (ev,) = _events(ride, fault)
    assert ev.stop - ev.start == 200  # 2.00 s
    centre = (ev.start + ev.stop) // 2
    if fault is Fault.IMU_FROZEN:  # the middle of a corner (circuit, seed 3: 52.6 deg)
        assert abs(math.degrees(ride.roll[centre])) > 40
    else:  # a roll reversal (seed 3: 78 deg/s)
        assert abs(math.degrees(np.gradient(ride.roll, 0.01)[centre])) > 50
    for name in ("IMU_GYRO", "IMU_ACCEL"):
        frames = log.by_cycle(name)
        last_good = frames[ev.start - 1]
        stale = [frames[c] for c in range(ev.start, ev.stop)]  # every cycle still has its frame
        if fault is Fault.IMU_FROZEN:
            assert all(d == last_good for d in stale), "payload and counter bytes identical"
        else:
            assert all(d[:6] == last_good[:6] for d in stale), "values identical"
            counters = [d[6] & 0x0F for d in [last_good, *stale]]
            assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:], strict=False))
        assert frames[ev.stop] != last_good and frames[ev.start - 2] != last_good


def test_gyro_bias_steps(faulted):
    ride, clean, log, clean_log, _ = faulted
    frames, clean_frames = log.by_cycle("IMU_GYRO"), clean_log.by_cycle("IMU_GYRO")
    for fault, axis, signal in ((Fault.GYRO_BIAS_X, 0, "GyroX"), (Fault.GYRO_BIAS_Y, 1, "GyroY")):
        (ev,) = _events(ride, fault)
        assert ev.stop == len(ride.t)  # to the end of the ride
        step = np.degrees(ride.gyro[:, axis] - clean.gyro[:, axis])
        np.testing.assert_allclose(step[ev.start:], 2.0, atol=1e-9)
        frozen = (ride.fault & int(Fault.IMU_FROZEN | Fault.IMU_FROZEN_COUNTING)) != 0
        assert np.all(step[:ev.start][~frozen[:ev.start]] == 0.0)
        # in the frames (0.01 deg/s resolution): +2 deg/s from the documented cycle on
        gyro = lambda d, s=signal: DB.decode_message(IDS["IMU_GYRO"], d)[s]  # noqa: E731
        got = [gyro(frames[c]) - gyro(clean_frames[c]) for c in range(ev.start - 100, len(ride.t)) if c in frames]
        assert np.all(np.abs(np.array(got[100:]) - 2.0) <= 0.0101) and np.all(np.array(got[:100]) == 0.0)
    assert _events(ride, Fault.GYRO_BIAS_X)[0].start_s == pytest.approx(0.74 * 240, abs=0.02)


def test_accel_spikes_and_dropout(faulted):
    ride, clean, log, _, _ = faulted
    strikes = _events(ride, Fault.ACCEL_SPIKES)
    assert len(strikes) == 4
    accel = log.by_cycle("IMU_ACCEL")
    for ev, frac in zip(strikes, (0.10, 0.25, 0.40, 0.64), strict=True):
        assert 1 <= ev.stop - ev.start <= 3 and ev.start_s >= frac * 240 - 0.01
        assert ride.speed[ev.start] > 5.0
        for cycle, axis, value in ev.samples:
            assert axis in (1, 2) and 15.0 <= abs(value) <= 40.0
            assert ride.accel_meas[cycle, axis] - clean.accel_meas[cycle, axis] == pytest.approx(value)
            dec = DB.decode_message(IDS["IMU_ACCEL"], accel[cycle])["AccelY" if axis == 1 else "AccelZ"]
            want = np.clip(clean.accel_meas[cycle, axis] + value, -32.768, 32.767)  # saturates in the frame
            assert dec == pytest.approx(want, abs=0.0006)
    (drop,) = _events(ride, Fault.ACCEL_DROPOUT)
    assert drop.stop - drop.start == 1
    assert DB.decode_message(IDS["IMU_ACCEL"], accel[drop.start])["AccelZ"] == 0.0
    for c in (drop.start - 1, drop.start + 1):
        assert DB.decode_message(IDS["IMU_ACCEL"], accel[c])["AccelZ"] > 5.0


def _gaps(t: np.ndarray, lo: float, hi: float) -> list[float]:
    """Intervals between consecutive frames longer than 15 ms within [lo, hi], in ms."""
    dt = np.diff(t)
    sel = (t[:-1] >= lo) & (t[1:] <= hi) & (dt > 0.015)
    return [round(x * 1e3) for x in dt[sel]]


def test_imu_gaps(faulted):
    ride, _, log, _, _ = faulted
    t_gyro, t_accel = log.of("IMU_GYRO")[0], log.of("IMU_ACCEL")[0]
    gaps = _events(ride, Fault.IMU_GAP)
    assert [ev.stop - ev.start for ev in gaps] == [5, 15, 30]  # 50, 150, 300 ms
    for ev in gaps:
        for t in (t_gyro, t_accel):  # the interval between the frames around the gap: one cycle more
            assert _gaps(t, ev.start_s - 0.05, ev.stop_s + 0.05) == [
                pytest.approx((ev.stop - ev.start + 1) * 10, abs=1)]
    one_gyro, one_accel = _events(ride, Fault.IMU_GAP_ONE)
    assert (one_gyro.stop - one_gyro.start, one_accel.stop - one_accel.start) == (20, 10)
    assert _gaps(t_gyro, one_gyro.start_s - 0.05, one_gyro.stop_s + 0.05) == [pytest.approx(210, abs=1)]
    assert _gaps(t_accel, one_gyro.start_s - 0.05, one_gyro.stop_s + 0.05) == []
    assert _gaps(t_accel, one_accel.start_s - 0.05, one_accel.stop_s + 0.05) == [pytest.approx(110, abs=1)]
    assert _gaps(t_gyro, one_accel.start_s - 0.05, one_accel.stop_s + 0.05) == []
    # nothing else is lost: every other cycle has both IMU frames
    lost = int(Fault.IMU_GAP | Fault.IMU_GAP_ONE)
    assert len(t_gyro) == len(ride.t) - 50 - 20 and len(t_accel) == len(ride.t) - 50 - 10
    assert np.count_nonzero(ride.fault & lost) == 50 + 20 + 10


def test_time_jitter(faulted, tmp_path: Path):
    ride, _, log, clean_log, tmp = faulted
    (ev,) = _events(ride, Fault.TIME_JITTER)
    assert ev.start_s == pytest.approx(0.42 * 240, abs=0.01) and ev.stop_s == pytest.approx(0.50 * 240, abs=0.01)
    assert np.all(np.diff(log.t) >= 0)  # the log is in arrival order
    t, data, _ = log.of("IMU_ACCEL")
    tc, data_c, _ = clean_log.of("IMU_ACCEL")
    # outside the window the times are those of the clean ride; inside, delayed by 0-3 ms, some by 20 ms more
    inside_c = (tc >= ev.start_s) & (tc < ev.stop_s)
    # pair the frames of the window +-1 s with the clean ride's by payload (unique there: noise, counter)
    near = (tc >= ev.start_s - 1) & (tc < ev.stop_s + 1)
    clean_t = {d: x for x, d, ok in zip(tc, data_c, near, strict=True) if ok}
    pairs = [(x, clean_t[d]) for x, d in zip(t, data, strict=True) if d in clean_t]
    assert len(pairs) == near.sum()
    delay = np.array([x - xc for x, xc in pairs])
    inside = np.array([ev.start_s <= xc < ev.stop_s for _, xc in pairs])
    assert np.all(delay[~inside] == 0)
    assert np.all(delay[inside] >= 0) and np.all(delay[inside] < 0.0231)
    assert np.count_nonzero(delay[inside] > 0) >= 0.99 * inside_c.sum()
    assert np.count_nonzero((delay > 0.003) & (delay < 0.020)) == 0  # +0...3 ms, or +20 ms more
    late = np.count_nonzero(delay > 0.0199)
    assert 0.002 * inside_c.sum() < late < 0.012 * inside_c.sum()  # about 1 in 200
    # frames out of order: the counter sequence of IMU_ACCEL steps back inside the window
    sel = (t >= ev.start_s) & (t < ev.stop_s + 0.05)
    ctr = np.array([d[6] & 0x0F for d, s in zip(data, sel, strict=True) if s])
    steps = np.diff(ctr) % 16
    assert np.count_nonzero(steps != 1) >= 2 * late * 0.5
    # the truth's t is the logged IMU_ACCEL time, so it still joins
    truth = (tmp / "f.truth.csv").read_text().splitlines()[1:]
    stamps = {ln.split(" ")[0][1:-1] for ln in log.lines if f" {IDS['IMU_ACCEL']:03X}#" in ln}
    rows_t = [r.split(",")[0] for r in truth]
    assert sum(r in stamps for r in rows_t) == len(t)


@pytest.mark.parametrize("wheel", ["front", "rear"])
def test_encoder_reset_restarts_from_zero(faulted, wheel):
    ride, _, log, clean_log, _ = faulted
    (ev,) = _events(ride, Fault.ENCODER_RESET_FRONT if wheel == "front" else Fault.ENCODER_RESET_REAR)
    name, prefix = ("WHEEL_FRONT", "Front") if wheel == "front" else ("WHEEL_REAR", "Rear")
    assert ride.speed[ev.start] > 8.0
    t, data, _ = log.of(name)
    frames = {int(math.floor(x * 100)): d for x, d in zip(t, data, strict=True)}
    off = range(ev.start, ev.stop - 1)
    assert len(off) == 20 and not any(c in frames for c in off)  # 200 ms without frames
    dec = lambda c: DB.decode_message(IDS[name], frames[c])  # noqa: E731
    before, first = dec(ev.start - 1), dec(ev.stop - 1)
    assert before[f"{prefix}ToothCount"] > 100 or before[f"{prefix}EdgeTime"] > 100_000
    # first frame after power-up (5 ms after it): a few teeth, an edge a few ms old at most, counter 0
    assert 0 <= first[f"{prefix}ToothCount"] <= 8
    assert 0 <= first[f"{prefix}EdgeTime"] <= 5100
    assert first[f"{prefix}Counter"] == 0
    # and from there the same wheel as before: teeth and edge intervals as in the ride without faults
    clean = {int(math.floor(x * 100)): d for x, d in zip(*clean_log.of(name)[:2], strict=True)}
    dec_c = lambda c: DB.decode_message(IDS[name], clean[c])  # noqa: E731
    for c in (ev.stop, ev.stop + 50, ev.stop + 300):
        for sig, wrap, tol in (("ToothCount", 2**16, 0), ("EdgeTime", 2**32, 2)):
            d = (dec(c)[prefix + sig] - first[prefix + sig]) % wrap
            d_c = (dec_c(c)[prefix + sig] - dec_c(ev.stop - 1)[prefix + sig]) % wrap
            assert abs(d - d_c) <= tol
    assert dec(ev.stop)[f"{prefix}Counter"] == 1


@pytest.mark.parametrize("wheel", ["front", "rear"])
def test_wheel_lost_for_three_seconds(faulted, wheel):
    ride, _, log, _, _ = faulted
    (ev,) = _events(ride, Fault.WHEEL_LOST_FRONT if wheel == "front" else Fault.WHEEL_LOST_REAR)
    name, other = ("WHEEL_FRONT", "WHEEL_REAR") if wheel == "front" else ("WHEEL_REAR", "WHEEL_FRONT")
    assert ev.stop - ev.start == 300
    t = log.of(name)[0]
    assert _gaps(t, ev.start_s - 0.05, ev.stop_s + 0.05) == [pytest.approx(3010, abs=1)]
    assert _gaps(log.of(other)[0], ev.start_s - 0.05, ev.stop_s + 0.05) == []
    # the sensor kept counting: the teeth across the gap are those of the distance ridden
    prefix = "Front" if wheel == "front" else "Rear"
    frames = log.by_cycle(name)
    a = DB.decode_message(IDS[name], frames[ev.start - 1])[f"{prefix}ToothCount"]
    b = DB.decode_message(IDS[name], frames[ev.stop])[f"{prefix}ToothCount"]
    dist = ride.speed[ev.start - 1:ev.stop + 1].sum() * 0.01
    teeth = dist / (2 * math.pi * ride.options[f"{wheel}_radius"] / 48)
    # (more teeth than upright: the leaned tyre rolls on a smaller radius, the rear slips; seed 3: +10 %)
    assert teeth < (b - a) % 2**16 < 1.15 * teeth


def test_faults_in_another_bus_layout(tmp_path: Path):
    from motoekf.config import REPO_ROOT, load_config
    from motoekf.sim.ride_simulator import write_candump_for_config

    config = load_config(REPO_ROOT / "config" / "mm710_abs.yaml")
    ride = simulate("circuit", 60.0, seed=4, faults="imu-frozen,imu-gap,wheel-lost-front")
    n = write_candump_for_config(ride, tmp_path / "mm7.log", config, t0=T0)
    rows = list(read_log(tmp_path / "mm7.log"))
    assert n == len(rows)
    ids = sorted({r[1] for r in rows})
    per = {i: [(r[0] - T0, r[2]) for r in rows if r[1] == i] for i in ids}
    (frozen,) = _events(ride, Fault.IMU_FROZEN)
    tx3 = config.db.get_message_by_name("MM7_TX3").frame_id
    stale = [d for x, d in per[tx3] if frozen.start_s <= x - 0.0005 < frozen.stop_s]
    assert len(stale) == 200 and len(set(stale)) == 1  # identical bytes in this layout too
    lost_cycles = sum(ev.stop - ev.start for ev in _events(ride, Fault.IMU_GAP))
    assert len(per[tx3]) == len(ride.t) - lost_cycles
    abs_id = config.db.get_message_by_name("ABS_WHEEL_SPEED").frame_id  # carries both wheels: lost with the front
    assert len(per[abs_id]) == len(ride.t) - 300
