"""Faults of a real installation injected into a simulated ride (issue 9: trustworthy attitude).

Each fault has a bit in the truth CSV's ``fault`` column, set on every 100 Hz cycle (row) where
the fault is active, and a fixed place in the ride: a fraction of the ride's duration d, moved
to where the fault means something (the middle of a corner, a roll reversal, at speed). Sizes
drawn at random use a generator seeded by (seed, bit) alone, so a fault is the same whichever
other faults are on. Cycle k is the sample at t = k / 100 s; a length L s covers round(100 L)
cycles. The bus frames are those of ``dbc/motoekf.dbc`` (IMU_GYRO, IMU_ACCEL, WHEEL_FRONT,
WHEEL_REAR; OPTICAL_TELEMETER is never faulted).

====  ===================  ==============================================================  =========================
bit   name                 what the log shows                                              where / when
====  ===================  ==============================================================  =========================
1     imu-frozen           IMU_GYRO and IMU_ACCEL keep coming every 10 ms with the payload  2.00 s centred on the
                           of the last good cycle: bytes identical, counters frozen too     largest abs(roll) in
                                                                                            [0.14 d, 0.20 d]
2     imu-frozen-counting  the same stale values, but the counters keep counting           2.00 s centred on the
                                                                                            largest abs(roll rate)
                                                                                            (a roll reversal) in
                                                                                            [0.54 d, 0.60 d]
4     gyro-bias-x          +2 deg/s on the roll-rate gyro (body x), to the end of the ride  from 0.74 d
8     gyro-bias-y          +2 deg/s on the pitch-rate gyro (body y), to the end             from 0.87 d
16    accel-spikes         kerb strikes: 1-3 cycles of +-15...40 m/s^2 added to ay, az or   0.10, 0.25, 0.40, 0.64 d
                           both (count, axes, size, sign seeded; alternating sign; values   (first cycle at speed
                           beyond the DBC range saturate in the frame)                      > 5 m/s from there)
32    accel-dropout        az reads exactly 0 for one cycle                                 0.31 d
64    imu-gap              both IMU frames lost for 50, 150 and 300 ms (5, 15, 30 cycles)   0.22, 0.28, 0.34 d
128   imu-gap-one          only IMU_GYRO lost for 200 ms, then only IMU_ACCEL for 100 ms    0.37 d, 0.39 d
256   time-jitter          host receive-time jitter on every frame: +0...3 ms (uniform),    [0.42 d, 0.50 d)
                           and about 1 frame in 200 delayed by +20 ms more; the log is in
                           arrival order, so frames come out of order (a late frame after
                           the next cycles' frames); the truth t follows IMU_ACCEL
512   encoder-reset-front  the front wheel sensor power-cycles at speed: WHEEL_FRONT lost   0.52 d (first cycle at
                           for 200 ms, then its tooth count, edge time and rolling counter  speed > 8 m/s); the bit
                           restart from 0 (power-up 5 ms before the first frame after the   covers the lost cycles
                           gap: that frame shows a few teeth and an edge time of ~5 ms)     and that first frame
1024  encoder-reset-rear   the same on the rear wheel                                       0.66 d
2048  wheel-lost-front     WHEEL_FRONT frames stop for 3.00 s (300 cycles); the counts      0.62 d (speed > 5 m/s)
                           carry on meanwhile, so the first frame after shows the teeth
                           passed during the loss
4096  wheel-lost-rear      WHEEL_REAR frames stop for 3.00 s                                0.69 d
====  ===================  ==============================================================  =========================

For d = 240 s (the ``faults`` scenario) no two faults overlap; on much shorter rides they may.
In another config's bus layout (``simulate --config``) a message carrying any signal of a lost
frame is lost, the counters of messages carrying IMU signals freeze with the IMU's, and each
message gets the delay of the frame whose signals it carries (IMU first).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

# columns of the per-cycle frame arrays, in the simulator's FRAME_ORDER
COL_FRONT, COL_REAR, COL_TELEMETER, COL_GYRO, COL_ACCEL = range(5)
FS = 100.0  # cycles per second

FROZEN_S = 2.0
GYRO_STEP_DPS = 2.0
SPIKE_MPS2 = (15.0, 40.0)
SPIKE_AT = (0.10, 0.25, 0.40, 0.64)
IMU_GAPS = ((0.22, 0.050), (0.28, 0.150), (0.34, 0.300))  # (fraction of d, length s)
IMU_GAP_ONE = ((0.37, COL_GYRO, 0.200), (0.39, COL_ACCEL, 0.100))
JITTER_WINDOW = (0.42, 0.50)
JITTER_MAX_US = 3000
LATE_US = 20_000
LATE_FRACTION = 1.0 / 200.0
ENCODER_OFF_S = 0.200
WHEEL_LOST_S = 3.0


class Fault(enum.IntFlag):
    """Bits of the truth CSV's ``fault`` column."""

    IMU_FROZEN = 1
    IMU_FROZEN_COUNTING = 2
    GYRO_BIAS_X = 4
    GYRO_BIAS_Y = 8
    ACCEL_SPIKES = 16
    ACCEL_DROPOUT = 32
    IMU_GAP = 64
    IMU_GAP_ONE = 128
    TIME_JITTER = 256
    ENCODER_RESET_FRONT = 512
    ENCODER_RESET_REAR = 1024
    WHEEL_LOST_FRONT = 2048
    WHEEL_LOST_REAR = 4096


def fault_name(bit: Fault) -> str:
    """The CLI name of a fault: IMU_GAP_ONE -> imu-gap-one."""
    return str(bit.name).lower().replace("_", "-")


FAULT_NAMES: dict[str, Fault] = {fault_name(f): f for f in Fault}


def parse_faults(text: str | Iterable[str]) -> tuple[str, ...]:
    """Fault names from a comma list (or 'all'), in bit order; ValueError naming the unknown one."""
    items = text.split(",") if isinstance(text, str) else list(text)
    names: set[str] = set()
    for item in (i.strip().lower() for i in items):
        if not item:
            continue
        if item == "all":
            names.update(FAULT_NAMES)
        elif item in FAULT_NAMES:
            names.add(item)
        else:
            raise ValueError(f"unknown fault {item!r}; known faults: {', '.join(FAULT_NAMES)}, or all")
    return tuple(n for n in FAULT_NAMES if n in names)


@dataclass(frozen=True)
class FaultEvent:
    """One occurrence of a fault: cycles [start, stop) (100 Hz rows) and what is done there."""

    name: str
    bit: int
    start: int  # first cycle affected
    stop: int  # one past the last cycle affected
    detail: str
    samples: tuple = ()  # accel-spikes: (cycle, axis, added m/s^2) triples
    lost: tuple[int, ...] = ()  # frame columns (FRAME_ORDER) not sent on [start, stop) ([start, stop - 1)
    #                             for an encoder reset, whose last cycle is the first frame after power-up)
    power_up_s: float | None = None  # encoder resets: ride time the sensor restarts from zero

    @property
    def start_s(self) -> float:
        return self.start / FS

    @property
    def stop_s(self) -> float:
        return self.stop / FS


@dataclass
class FaultPlan:
    """The faults of one ride, decided from its truth before the sensor chain is faulted."""

    events: list[FaultEvent] = field(default_factory=list)

    def power_up_s(self, wheel: str) -> float | None:
        """Ride time at which the wheel's encoder restarts from zero, or None."""
        name = f"encoder-reset-{wheel}"
        for ev in self.events:
            if ev.name == name:
                return ev.power_up_s
        return None


def _rng(seed: int, bit: Fault) -> np.random.Generator:
    return np.random.default_rng([seed, 0xFA0175, int(bit)])


class _Placement:
    """Where in a ride (its 100 Hz truth: speed m/s, roll rad) a fault goes: cycles by fraction of the ride."""

    def __init__(self, speed: np.ndarray, roll: np.ndarray) -> None:
        self.k = len(speed)
        self.speed, self.roll = speed, roll
        self.roll_rate = np.gradient(roll, 1.0 / FS) if self.k > 1 else np.zeros(self.k)

    @staticmethod
    def n_of(seconds: float) -> int:
        return max(1, int(round(seconds * FS)))

    def at(self, frac: float, v_min: float = 0.0) -> int:
        """First cycle at or after frac * d with speed >= v_min (else at frac * d)."""
        k = self.k
        i = min(max(1, int(round(frac * (k - 1)))), k - 1)
        moving = np.nonzero(self.speed[i:] >= v_min)[0]
        return i + int(moving[0]) if moving.size else i

    def span(self, start: int, n: int) -> tuple[int, int]:
        start = min(max(1, start), self.k - 1)
        return start, min(self.k, start + n)

    def centred_on_peak(self, x: np.ndarray, lo: float, hi: float, n: int) -> tuple[int, int]:
        a, b = self.at(lo), max(self.at(lo) + 1, min(self.k, int(round(hi * (self.k - 1)))))
        centre = a + int(np.argmax(np.abs(x[a:b])))
        return self.span(centre - n // 2, n)


def _imu_fault_events(name: str, bit: Fault, place: _Placement, rng: np.random.Generator) -> list[FaultEvent]:
    """The events of one IMU fault (frozen, bias step, spikes, dropout, gaps)."""
    b, at, span, n_of = int(bit), place.at, place.span, place.n_of
    if bit is Fault.IMU_FROZEN:
        s0, s1 = place.centred_on_peak(place.roll, 0.14, 0.20, n_of(FROZEN_S))
        return [FaultEvent(name, b, s0, s1, "IMU_GYRO, IMU_ACCEL payload and counters frozen "
                           f"(mid-corner, roll {math.degrees(place.roll[(s0 + s1) // 2]):+.1f} deg)")]
    if bit is Fault.IMU_FROZEN_COUNTING:
        s0, s1 = place.centred_on_peak(place.roll_rate, 0.54, 0.60, n_of(FROZEN_S))
        return [FaultEvent(name, b, s0, s1, "IMU_GYRO, IMU_ACCEL values frozen, counters counting "
                           f"(roll reversal, {math.degrees(place.roll_rate[(s0 + s1) // 2]):+.0f} deg/s)")]
    if bit in (Fault.GYRO_BIAS_X, Fault.GYRO_BIAS_Y):
        axis = "x" if bit is Fault.GYRO_BIAS_X else "y"
        s0 = at(0.74 if axis == "x" else 0.87)
        return [FaultEvent(name, b, s0, place.k, f"+{GYRO_STEP_DPS:g} deg/s on gyro {axis} to the end")]
    if bit is Fault.ACCEL_SPIKES:
        return _spike_events(name, b, place, rng)
    if bit is Fault.ACCEL_DROPOUT:
        s0, s1 = span(at(0.31), 1)
        return [FaultEvent(name, b, s0, s1, "az reads 0 for one cycle")]
    if bit is Fault.IMU_GAP:
        return [FaultEvent(name, b, *span(at(frac), n_of(length)),
                           f"IMU_GYRO and IMU_ACCEL lost for {length * 1e3:.0f} ms", lost=(COL_GYRO, COL_ACCEL))
                for frac, length in IMU_GAPS]
    return [FaultEvent(name, b, *span(at(frac), n_of(length)),
                       f"only {'IMU_GYRO' if col == COL_GYRO else 'IMU_ACCEL'} lost for {length * 1e3:.0f} ms",
                       lost=(col,))
            for frac, col, length in IMU_GAP_ONE]


def _spike_events(name: str, b: int, place: _Placement, rng: np.random.Generator) -> list[FaultEvent]:
    """Kerb strikes: 1-3 cycles of large lateral and vertical specific force at SPIKE_AT, moving."""
    events = []
    for frac in SPIKE_AT:
        s0 = place.at(frac, 5.0)
        n = int(rng.integers(1, 4))
        axes = ((1,), (2,), (1, 2))[int(rng.integers(0, 3))]
        sign = float(rng.choice([-1.0, 1.0]))
        size = rng.uniform(*SPIKE_MPS2, (n, 2))
        s0, s1 = place.span(s0, n)
        samples = tuple((s0 + j, ax, sign * (-1.0) ** j * float(size[j, c]))
                        for j in range(s1 - s0) for c, ax in enumerate(axes))
        desc = ", ".join(f"a{'xyz'[ax]} {v:+.1f}" for _, ax, v in samples)
        events.append(FaultEvent(name, b, s0, s1, f"kerb strike, {s1 - s0} cycle(s): {desc} m/s^2", samples=samples))
    return events


def _bus_fault_events(name: str, bit: Fault, place: _Placement) -> list[FaultEvent]:
    """The events of one bus or wheel fault (time jitter, encoder reset, a wheel lost)."""
    b, at, span, n_of = int(bit), place.at, place.span, place.n_of
    if bit is Fault.TIME_JITTER:
        s0 = at(JITTER_WINDOW[0])
        s1 = max(s0 + 1, min(place.k, int(round(JITTER_WINDOW[1] * (place.k - 1)))))
        return [FaultEvent(name, b, s0, s1, f"receive time +0...{JITTER_MAX_US / 1e3:g} ms, "
                           f"~1/{1 / LATE_FRACTION:.0f} frames +{LATE_US / 1e3:g} ms late")]
    front = bit in (Fault.ENCODER_RESET_FRONT, Fault.WHEEL_LOST_FRONT)
    wheel, col = ("FRONT", COL_FRONT) if front else ("REAR", COL_REAR)
    if bit in (Fault.ENCODER_RESET_FRONT, Fault.ENCODER_RESET_REAR):
        s0, s1 = span(at(0.52 if front else 0.66, 8.0), n_of(ENCODER_OFF_S) + 1)
        power_up = (s1 - 1 - 0.5) / FS
        return [FaultEvent(name, b, s0, s1, f"WHEEL_{wheel} lost {ENCODER_OFF_S * 1e3:.0f} ms, count and edge time "
                           f"restart from 0 at {power_up:.3f} s", power_up_s=power_up, lost=(col,))]
    s0, s1 = span(at(0.62 if front else 0.69, 5.0), n_of(WHEEL_LOST_S))
    return [FaultEvent(name, b, s0, s1, f"WHEEL_{wheel} lost for {WHEEL_LOST_S:g} s", lost=(col,))]


_BUS_FAULTS = (Fault.TIME_JITTER, Fault.ENCODER_RESET_FRONT, Fault.ENCODER_RESET_REAR, Fault.WHEEL_LOST_FRONT,
               Fault.WHEEL_LOST_REAR)


def plan_faults(names: Iterable[str], seed: int, speed: np.ndarray, roll: np.ndarray) -> FaultPlan:
    """Where each named fault goes in a ride with these 100 Hz truth arrays (m/s, rad)."""
    place = _Placement(speed, roll)
    events: list[FaultEvent] = []
    wanted = set(names)
    for name, bit in FAULT_NAMES.items():
        if name not in wanted:
            continue
        if bit in _BUS_FAULTS:
            events += _bus_fault_events(name, bit, place)
        else:
            events += _imu_fault_events(name, bit, place, _rng(seed, bit))
    events.sort(key=lambda e: (e.start, e.bit))
    return FaultPlan(events)


def apply_faults(ride, plan: FaultPlan) -> None:
    """Fault a SimulatedRide in place: IMU values, and the per-cycle frame arrays the log writers
    honour (ride.frame_lost, ride.frame_counter, ride.frame_delay_us) and ride.fault.

    The encoder resets are already in the tooth counts (the simulator restarts the encoder);
    here their lost frames are marked.
    """
    k = len(ride.t)
    fault = np.zeros(k, dtype=np.uint32)
    lost = np.zeros((k, 5), dtype=bool)
    counter = np.tile(np.arange(k, dtype=np.int64)[:, None], (1, 5))
    delay = np.zeros((k, 5), dtype=np.int64)
    for ev in plan.events:
        s0, s1 = ev.start, ev.stop
        fault[s0:s1] |= np.uint32(ev.bit)
        if ev.lost:  # an encoder reset's last cycle is the first frame after power-up
            resets = (Fault.ENCODER_RESET_FRONT, Fault.ENCODER_RESET_REAR)
            lost[s0:s1 - 1 if ev.bit in resets else s1, list(ev.lost)] = True
        if ev.bit in (Fault.IMU_FROZEN, Fault.IMU_FROZEN_COUNTING):
            ride.gyro[s0:s1] = ride.gyro[s0 - 1]
            ride.accel_meas[s0:s1] = ride.accel_meas[s0 - 1]
            if ev.bit == Fault.IMU_FROZEN:
                counter[s0:s1, [COL_GYRO, COL_ACCEL]] = counter[s0 - 1, [COL_GYRO, COL_ACCEL]]
        elif ev.bit == Fault.GYRO_BIAS_X:
            ride.gyro[s0:, 0] += math.radians(GYRO_STEP_DPS)
        elif ev.bit == Fault.GYRO_BIAS_Y:
            ride.gyro[s0:, 1] += math.radians(GYRO_STEP_DPS)
        elif ev.bit == Fault.ACCEL_SPIKES:
            for cycle, axis, value in ev.samples:
                ride.accel_meas[cycle, axis] += value
        elif ev.bit == Fault.ACCEL_DROPOUT:
            ride.accel_meas[s0:s1, 2] = 0.0
        elif ev.bit in (Fault.ENCODER_RESET_FRONT, Fault.ENCODER_RESET_REAR):  # its rolling counter restarts too
            col = COL_FRONT if ev.bit == Fault.ENCODER_RESET_FRONT else COL_REAR
            counter[s1 - 1:, col] = np.arange(k - (s1 - 1))
        elif ev.bit == Fault.TIME_JITTER:
            rng = _rng(ride.seed, Fault.TIME_JITTER)
            d = rng.integers(0, JITTER_MAX_US, size=(s1 - s0, 5))
            d += LATE_US * (rng.random((s1 - s0, 5)) < LATE_FRACTION)
            delay[s0:s1] = d
    ride.fault = fault
    ride.faults = tuple(plan.events)
    if lost.any():
        ride.frame_lost = lost
    if (counter != np.arange(k)[:, None]).any():
        ride.frame_counter = counter
    if delay.any():
        ride.frame_delay_us = delay
