"""Decoded input values -> one estimator sample per trigger frame.

Keeps the latest value of each IMU input with its receive time, feeds wheel
frames to the wheel-speed objects, and on the trigger message emits a ``Sample``
in body axes (the configured IMU mounting applied) with staleness flags. No I/O.

One definition: ``assembler_add`` and ``assembler_sample`` are plain functions on the flat
state ``a`` (A_* indices), the constants ``ap`` (AP_*), one row of the action table (R_*: what
to do with each value of that frame) and the wheel-speed vectors (estimation/wheel_speed.py),
writing a flat sample (Q_* indices). ``SampleAssembler`` holds those vectors and runs them as
ordinary Python; numba compiles the same source for a batch kernel (``KERNEL_FUNCTIONS``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from ..config import IMU_INPUTS, Config
from ..estimation import wheel_speed as ws
from ..estimation.wheel_speed import (
    SOURCE_FRONT,
    SOURCE_NAMES,
    SOURCE_NONE,
    SOURCE_REAR,
    EncoderWheel,
    SpeedEstimate,
    SpeedSignalWheel,
    VehicleSpeed,
    encoder_add_frame,
    signal_add_speed,
    vehicle_reset,
    vehicle_update_at,
    wheel_reset,
)
from ..vector_layout import VectorLayout
from .frame_keys import trigger_key

# the flat sample written by assembler_sample (the SpeedEstimate fields in wheel_speed.ESTIMATE's order)
SAMPLE = VectorLayout("Q_", "SAMPLE_SIZE", "q", """
    t               s       the sample's host time
    gx,gy,gz        rad/s   the body rates
    ax,ay,az        m/s^2   the body specific force
    speed           m/s     V
    accel_long      m/s^2   dV/dt
    front,rear      m/s     each wheel's speed
    source          count   the wheel that drives V, SOURCE_*
    disagree        flag    the wheels disagree
    standstill      flag    the vehicle stands
    imu_stale,speed_stale  flag  an IMU value, the speed is stale
    imu_updated     flag    every IMU value was received again since the last sample
""")
# generated from SAMPLE by `python -m motoekf.vector_layout --write`: edit SAMPLE, not these lines
(Q_T, Q_GX, Q_GY, Q_GZ, Q_AX, Q_AY, Q_AZ, Q_SPEED, Q_ACCEL_LONG, Q_FRONT, Q_REAR, Q_SOURCE, Q_DISAGREE, Q_STANDSTILL,
 Q_IMU_STALE, Q_SPEED_STALE, Q_IMU_UPDATED) = range(17)
SAMPLE_SIZE = 17
# end of generated SAMPLE
SAMPLE.verify(globals())

# the assembler's constants ap
ASSEMBLER_PRM = VectorLayout("AP_", "AP_SIZE", "ap", """
    stale_imu       s       an IMU value older than this is stale
    stale_wheel     s       a wheel frame older than this is stale
    permuted        flag    the mounting is a signed permutation (perm), else a matrix
    perm[6]         -       (sensor axis, sign) of body x, y, z
    matrix[9]       1       body = matrix @ sensor, row-major
    missing_gyro    count   the sensor gyro axis (0, 1, 2) a 5-axis IMU does not have, read as 0; -1: none
""")
# generated from ASSEMBLER_PRM by `python -m motoekf.vector_layout --write`: edit ASSEMBLER_PRM, not these lines
(AP_STALE_IMU, AP_STALE_WHEEL, AP_PERMUTED) = range(3)
AP_PERM = 3  # [6]
AP_MATRIX = 9  # [9]
AP_MISSING_GYRO = 18
AP_SIZE = 19
# end of generated ASSEMBLER_PRM
ASSEMBLER_PRM.verify(globals())

# the assembler's state a
ASSEMBLER_STATE = VectorLayout("AS_", "ASSEMBLER_STATE_SIZE", "a", """
    values[6]       -       the latest IMU values, IMU_INPUTS order (sensor axes; rad/s, m/s^2)
    times[6]        s       their receive times
    last_sample_t   s       the last sample's time
    wheel_t_front,wheel_t_rear  s  each wheel's last frame
""")
# generated from ASSEMBLER_STATE by `python -m motoekf.vector_layout --write`: edit ASSEMBLER_STATE, not these lines
AS_VALUES = 0  # [6]
AS_TIMES = 6  # [6]
(AS_LAST_SAMPLE_T, AS_WHEEL_T_FRONT, AS_WHEEL_T_REAR) = range(12, 15)
ASSEMBLER_STATE_SIZE = 15
# end of generated ASSEMBLER_STATE
ASSEMBLER_STATE.verify(globals())

# one row of the action table (one input frame ID)
OP_NONE, OP_SPEED, OP_EDGE = 0, 1, 2  # what a frame gives a wheel: nothing, a speed, a tooth count and edge time
ROW = VectorLayout("ROW_", "ROW_SIZE", "row", """
    imu_n           count   the number of IMU values in the frame
    imu[12]         count   (value position, IMU slot) pairs, 6 at most
    front_op        count   what the frame gives the front wheel, OP_*
    front_a,front_b  count  the position of its speed or tooth count, of its edge time
    rear_op         count   the same for the rear wheel
    rear_a,rear_b   count   ...
    trigger         flag    the trigger frame
""")
# generated from ROW by `python -m motoekf.vector_layout --write`: edit ROW, not these lines
ROW_IMU_N = 0
ROW_IMU = 1  # [12]
(ROW_FRONT_OP, ROW_FRONT_A, ROW_FRONT_B, ROW_REAR_OP, ROW_REAR_A, ROW_REAR_B, ROW_TRIGGER) = range(13, 20)
ROW_SIZE = 20
# end of generated ROW
ROW.verify(globals())


class Sample(NamedTuple):
    """One estimator sample at host time t (s); body axes, SI units."""

    t: float
    gyro: tuple[float, float, float]  # rad/s
    accel: tuple[float, float, float]  # m/s^2, specific force
    speed: SpeedEstimate
    imu_stale: bool
    speed_stale: bool
    imu_updated: bool = True  # every IMU value was received again since the previous sample


# --- the functions (Python and numba) ------------------------------------------------------


def assembler_reset(a, fw, fp, rw, rp, vs, vp) -> None:
    """Forget every value and time, restart the vehicle speed and both wheels (their counters kept)."""
    for k in range(6):
        a[AS_VALUES + k] = math.nan
        a[AS_TIMES + k] = -math.inf
    a[AS_LAST_SAMPLE_T] = -math.inf
    a[AS_WHEEL_T_FRONT] = -math.inf
    a[AS_WHEEL_T_REAR] = -math.inf
    vehicle_reset(vs, vp)
    wheel_reset(fw, fp)
    wheel_reset(rw, rp)


def assembler_sample(a, ap, fw, fp, rw, rp, vs, vp, t: float, out) -> None:
    """The sample at host time t (s) from the latest values into out (Q_*; normally at the trigger frame)."""
    limit = t - ap[AP_STALE_IMU]
    missing = int(ap[AP_MISSING_GYRO])
    if missing >= 0:  # no such gyro: 0 (the pipeline puts the assumed pitch rate in its place), always fresh
        a[AS_VALUES + missing] = 0.0
        a[AS_TIMES + missing] = t
    oldest = a[AS_TIMES]
    for k in range(1, 6):
        if a[AS_TIMES + k] < oldest:
            oldest = a[AS_TIMES + k]
    imu_stale = oldest < limit
    imu_updated = oldest > a[AS_LAST_SAMPLE_T]
    a[AS_LAST_SAMPLE_T] = t
    out[Q_T] = t
    if ap[AP_PERMUTED] != 0.0:
        gx, sx = int(ap[AP_PERM]), ap[AP_PERM + 1]
        gy, sy = int(ap[AP_PERM + 2]), ap[AP_PERM + 3]
        gz, sz = int(ap[AP_PERM + 4]), ap[AP_PERM + 5]
        out[Q_GX] = sx * a[AS_VALUES + gx]
        out[Q_GY] = sy * a[AS_VALUES + gy]
        out[Q_GZ] = sz * a[AS_VALUES + gz]
        out[Q_AX] = sx * a[AS_VALUES + 3 + gx]
        out[Q_AY] = sy * a[AS_VALUES + 3 + gy]
        out[Q_AZ] = sz * a[AS_VALUES + 3 + gz]
    else:
        m00, m01, m02 = ap[AP_MATRIX], ap[AP_MATRIX + 1], ap[AP_MATRIX + 2]
        m10, m11, m12 = ap[AP_MATRIX + 3], ap[AP_MATRIX + 4], ap[AP_MATRIX + 5]
        m20, m21, m22 = ap[AP_MATRIX + 6], ap[AP_MATRIX + 7], ap[AP_MATRIX + 8]
        va, vb, vc = a[AS_VALUES], a[AS_VALUES + 1], a[AS_VALUES + 2]
        vd, ve, vf = a[AS_VALUES + 3], a[AS_VALUES + 4], a[AS_VALUES + 5]
        out[Q_GX] = m00 * va + m01 * vb + m02 * vc
        out[Q_GY] = m10 * va + m11 * vb + m12 * vc
        out[Q_GZ] = m20 * va + m21 * vb + m22 * vc
        out[Q_AX] = m00 * vd + m01 * ve + m02 * vf
        out[Q_AY] = m10 * vd + m11 * ve + m12 * vf
        out[Q_AZ] = m20 * vd + m21 * ve + m22 * vf
    vehicle_update_at(vs, vp, fw, fp, rw, rp, t, out, Q_SPEED)
    source = out[Q_SOURCE]
    if source == SOURCE_FRONT:
        wheel_t = a[AS_WHEEL_T_FRONT]
    elif source == SOURCE_REAR:
        wheel_t = a[AS_WHEEL_T_REAR]
    else:
        wheel_t = -math.inf
    speed_stale = (
        source == SOURCE_NONE
        or t - wheel_t > ap[AP_STALE_WHEEL]
        or not math.isfinite(out[Q_SPEED])
        or not math.isfinite(out[Q_ACCEL_LONG])
    )
    out[Q_IMU_STALE] = 1.0 if imu_stale else 0.0
    out[Q_SPEED_STALE] = 1.0 if speed_stale else 0.0
    out[Q_IMU_UPDATED] = 1.0 if imu_updated else 0.0


def assembler_add(a, ap, row, fw, fp, rw, rp, vs, vp, t: float, values, out) -> bool:
    """Take one decoded frame received at host time t (s): ``row`` its action-table row, ``values`` its values.

    True, with the sample in out (Q_*), on the trigger frame.
    """
    for k in range(int(row[ROW_IMU_N])):
        slot = int(row[ROW_IMU + 2 * k + 1])
        a[AS_VALUES + slot] = values[int(row[ROW_IMU + 2 * k])]
        a[AS_TIMES + slot] = t
    op = row[ROW_FRONT_OP]
    if op == OP_SPEED:
        signal_add_speed(fw, fp, t, values[int(row[ROW_FRONT_A])])
        a[AS_WHEEL_T_FRONT] = t
    elif op == OP_EDGE:
        encoder_add_frame(fw, fp, t, values[int(row[ROW_FRONT_A])], values[int(row[ROW_FRONT_B])])
        a[AS_WHEEL_T_FRONT] = t
    op = row[ROW_REAR_OP]
    if op == OP_SPEED:
        signal_add_speed(rw, rp, t, values[int(row[ROW_REAR_A])])
        a[AS_WHEEL_T_REAR] = t
    elif op == OP_EDGE:
        encoder_add_frame(rw, rp, t, values[int(row[ROW_REAR_A])], values[int(row[ROW_REAR_B])])
        a[AS_WHEEL_T_REAR] = t
    if row[ROW_TRIGGER] == 0.0:
        return False
    assembler_sample(a, ap, fw, fp, rw, rp, vs, vp, t, out)
    return True


# every function of the assembly, wheel speed included, for jit_compiler.jit_functions (they call one
# another by their global names, so call none of them through a module attribute here)
KERNEL_FUNCTIONS = (*ws.KERNEL_FUNCTIONS, assembler_reset, assembler_sample, assembler_add)


# --- the constants (set-up) -------------------------------------------------------------------


def make_vehicle_speed(config: Config) -> VehicleSpeed:
    """The front/rear wheel-speed objects the config describes."""
    wheels = {}
    for name, spec in config.wheels.items():
        if spec is None:
            wheels[name] = None
        elif spec.speed is not None:
            wheels[name] = SpeedSignalWheel(stale_s=config.stale_wheel_s)
        else:
            wheels[name] = EncoderWheel(teeth=spec.teeth, radius_m=spec.radius_m, standstill_s=config.standstill_s,
                                        stale_s=config.stale_wheel_s)
    return VehicleSpeed(
        wheels["front"],
        wheels["rear"],
        source=config.speed_source,
        disagree_rel=config.disagree_rel,
        disagree_abs_mps=config.disagree_abs_mps,
    )


def assembler_parameters(config: Config) -> list[float]:
    """The constants ap: staleness limits (s) and the IMU mounting (a signed permutation when it is one)."""
    ap = [0.0] * AP_SIZE
    ap[AP_STALE_IMU] = float(config.stale_imu_s)
    ap[AP_STALE_WHEEL] = float(config.stale_wheel_s)
    ap[AP_MISSING_GYRO] = float(IMU_INPUTS.index(config.missing_gyro)) if config.missing_gyro else -1.0
    m = config.imu_matrix
    # a signed axis permutation (the usual case) needs no multiplications
    if all(sum(1 for v in row if v != 0.0) == 1 and abs(sum(row)) == 1.0 for row in m):
        ap[AP_PERMUTED] = 1.0
        for k, row in enumerate(m):
            ap[AP_PERM + 2 * k] = float(next(i for i, v in enumerate(row) if v != 0.0))
            ap[AP_PERM + 2 * k + 1] = float(sum(row))
    for k in range(9):
        ap[AP_MATRIX + k] = float(m[k // 3][k % 3])
    return ap


def assembler_action_table(config: Config, keys: dict[int, tuple[str, ...]]) -> tuple[list[int], list[list[float]]]:
    """(frame keys, one ROW_SIZE row each): what to do with each value of each input frame.

    ``keys`` maps each input frame key (bus/frame_keys.py) to the names of the values its decoder
    yields (``FrameDecoder.keys``).
    """
    index = {key: i for i, key in enumerate(IMU_INPUTS)}
    trigger = trigger_key(config)
    ids, rows = [], []
    for frame_id, names in keys.items():
        row = [0.0] * ROW_SIZE
        imu = [(pos, index[k]) for pos, k in enumerate(names) if k in index]
        row[ROW_IMU_N] = float(len(imu))
        for k, (pos, slot) in enumerate(imu):
            row[ROW_IMU + 2 * k], row[ROW_IMU + 2 * k + 1] = float(pos), float(slot)
        for wheel, op_at in (("front", ROW_FRONT_OP), ("rear", ROW_REAR_OP)):
            parts = {k.split(".")[1]: pos for pos, k in enumerate(names) if k.startswith(wheel + ".")}
            if "speed" in parts:
                row[op_at], row[op_at + 1] = float(OP_SPEED), float(parts["speed"])
            elif parts:
                row[op_at], row[op_at + 1], row[op_at + 2] = (float(OP_EDGE), float(parts["tooth_count"]),
                                                              float(parts["edge_time"]))
        row[ROW_TRIGGER] = 1.0 if frame_id == trigger else 0.0
        ids.append(frame_id)
        rows.append(row)
    return ids, rows


def assembler_initial_state() -> list[float]:
    """A fresh state a: no values (nan), no times (-inf)."""
    a = [0.0] * ASSEMBLER_STATE_SIZE
    for k in range(6):
        a[AS_VALUES + k] = math.nan
        a[AS_TIMES + k] = -math.inf
    a[AS_LAST_SAMPLE_T] = a[AS_WHEEL_T_FRONT] = a[AS_WHEEL_T_REAR] = -math.inf
    return a


# --- the holder ---------------------------------------------------------------------------------


class SampleAssembler:
    """Collects decoded values; ``add`` returns a Sample when the trigger message arrives.

    ``keys`` maps each input frame key (bus/frame_keys.py) to the names of the values its decoder
    yields (``FrameDecoder.keys``); what to do with each value is worked out once, here, into the
    action table (``action_ids``, ``action_rows``; ``rows`` by frame key; ``trigger_id``: the
    trigger's key). The state ``a``, the constants ``ap`` and ``vehicle_speed``'s vectors are what
    ``assembler_add`` runs on.
    """

    def __init__(self, config: Config, keys: dict[int, tuple[str, ...]]) -> None:
        self.config = config
        self.trigger_id = trigger_key(config)
        self.vehicle_speed = make_vehicle_speed(config)
        self.ap = assembler_parameters(config)
        self.a = assembler_initial_state()
        self.action_ids, self.action_rows = assembler_action_table(config, keys)
        self.rows = dict(zip(self.action_ids, self.action_rows, strict=True))
        self.out = [0.0] * SAMPLE_SIZE
        v = self.vehicle_speed
        self._vectors = (v.fw, v.fp, v.rw, v.rp, v.vs, v.vp)

    def reset(self) -> None:
        """Forget every value, the vehicle speed's filter and both wheels' frames."""
        assembler_reset(self.a, *self._vectors)

    def add(self, t: float, frame_id: int, values: Sequence[float]) -> Sample | None:
        """Take one decoded frame (``frame_id``: its frame key) received at host time t (s)."""
        fw, fp, rw, rp, vs, vp = self._vectors
        if not assembler_add(self.a, self.ap, self.rows[frame_id], fw, fp, rw, rp, vs, vp, t, values, self.out):
            return None
        return sample_of(self.out)

    def sample(self, t: float) -> Sample:
        """The sample at host time t (s) from the latest values (normally at the trigger frame)."""
        fw, fp, rw, rp, vs, vp = self._vectors
        assembler_sample(self.a, self.ap, fw, fp, rw, rp, vs, vp, t, self.out)
        return sample_of(self.out)


def sample_of(o: Sequence[float]) -> Sample:
    """The Sample of a flat sample (Q_* layout)."""
    speed = SpeedEstimate(o[Q_SPEED], o[Q_ACCEL_LONG], o[Q_FRONT], o[Q_REAR], SOURCE_NAMES[int(o[Q_SOURCE])],
                          o[Q_DISAGREE] != 0.0, o[Q_STANDSTILL] != 0.0)
    return Sample(o[Q_T], (o[Q_GX], o[Q_GY], o[Q_GZ]), (o[Q_AX], o[Q_AY], o[Q_AZ]), speed,
                  o[Q_IMU_STALE] != 0.0, o[Q_SPEED_STALE] != 0.0, o[Q_IMU_UPDATED] != 0.0)


def sample_vector(sample: Sample, out: list[float]) -> None:
    """A Sample written into a flat sample out (Q_* layout): ``sample_of``'s inverse."""
    sp = sample.speed
    out[Q_T] = sample.t
    out[Q_GX], out[Q_GY], out[Q_GZ] = sample.gyro
    out[Q_AX], out[Q_AY], out[Q_AZ] = sample.accel
    out[Q_SPEED], out[Q_ACCEL_LONG], out[Q_FRONT], out[Q_REAR] = sp.speed_mps, sp.accel_mps2, sp.front_mps, sp.rear_mps
    out[Q_SOURCE] = float(SOURCE_NAMES.index(sp.source))
    out[Q_DISAGREE] = 1.0 if sp.wheel_disagree else 0.0
    out[Q_STANDSTILL] = 1.0 if sp.standstill else 0.0
    out[Q_IMU_STALE] = 1.0 if sample.imu_stale else 0.0
    out[Q_SPEED_STALE] = 1.0 if sample.speed_stale else 0.0
    out[Q_IMU_UPDATED] = 1.0 if sample.imu_updated else 0.0
