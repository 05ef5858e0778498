"""Decoded input values -> one estimator sample per trigger frame.

Keeps the latest value of each IMU input with its receive time, feeds wheel
frames to the wheel-speed objects, and on the trigger message emits a ``Sample``
in body axes (the configured IMU mounting applied) with staleness flags. No I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from ..config import IMU_INPUTS, Config
from ..estimation.wheel_speed import EncoderWheel, SpeedEstimate, SpeedSignalWheel, VehicleSpeed


class Sample(NamedTuple):
    """One estimator sample at host time t (s); body axes, SI units."""

    t: float
    gyro: tuple[float, float, float]  # rad/s
    accel: tuple[float, float, float]  # m/s^2, specific force
    speed: SpeedEstimate
    imu_stale: bool
    speed_stale: bool
    imu_updated: bool = True  # every IMU value was received again since the previous sample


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


class SampleAssembler:
    """Collects decoded values; ``add`` returns a Sample when the trigger message arrives.

    ``keys`` maps each input frame ID to the names of the values its decoder yields
    (``FrameDecoder.keys``); what to do with each value is worked out once, here.
    """

    def __init__(self, config: Config, keys: dict[int, tuple[str, ...]]) -> None:
        self.config = config
        self.trigger_id = config.trigger_id
        self.vehicle_speed = make_vehicle_speed(config)
        self._values = [math.nan] * 6
        self._times = [-math.inf] * 6
        self._last_sample_t = -math.inf
        self._wheel_time = {"front": -math.inf, "rear": -math.inf}
        m = config.imu_matrix
        # a signed axis permutation (the usual case) needs no multiplications
        self._permutation = None
        if all(sum(1 for v in row if v != 0.0) == 1 and abs(sum(row)) == 1.0 for row in m):
            self._permutation = tuple((next(i for i, v in enumerate(row) if v != 0.0), sum(row)) for row in m)
        self._matrix = m
        self._stale_imu = config.stale_imu_s
        self._stale_wheel = config.stale_wheel_s
        index = {key: i for i, key in enumerate(IMU_INPUTS)}
        # frame ID -> (((value position, IMU slot), ...), ((wheel name, add_speed, position), ...),
        #              ((wheel name, add_frame, tooth count position, edge time position), ...))
        self._actions: dict[int, tuple[tuple, tuple, tuple]] = {}
        for frame_id, names in keys.items():
            imu = tuple((pos, index[k]) for pos, k in enumerate(names) if k in index)
            speed_ops, edge_ops = [], []
            for wheel in ("front", "rear"):
                obj = getattr(self.vehicle_speed, wheel)
                parts = {k.split(".")[1]: pos for pos, k in enumerate(names) if k.startswith(wheel + ".")}
                if "speed" in parts:
                    speed_ops.append((wheel, obj.add_speed, parts["speed"]))
                elif parts:
                    edge_ops.append((wheel, obj.add_frame, parts["tooth_count"], parts["edge_time"]))
            self._actions[frame_id] = (imu, tuple(speed_ops), tuple(edge_ops))

    def reset(self) -> None:
        self._values = [math.nan] * 6
        self._times = [-math.inf] * 6
        self._last_sample_t = -math.inf
        self._wheel_time = {"front": -math.inf, "rear": -math.inf}
        self.vehicle_speed.reset()
        for wheel in (self.vehicle_speed.front, self.vehicle_speed.rear):
            if wheel is not None:
                wheel.reset()

    def add(self, t: float, frame_id: int, values: tuple[float, ...]) -> Sample | None:
        """Take one decoded frame received at host time t (s)."""
        imu, speed_ops, edge_ops = self._actions[frame_id]
        if imu:
            vals, times = self._values, self._times
            for pos, slot in imu:
                vals[slot] = values[pos]
                times[slot] = t
        if speed_ops or edge_ops:
            wheel_time = self._wheel_time
            for wheel, add_speed, pos in speed_ops:
                add_speed(t, values[pos])
                wheel_time[wheel] = t
            for wheel, add_frame, count_pos, edge_pos in edge_ops:
                add_frame(t, values[count_pos], values[edge_pos])  # add_frame takes the integers itself
                wheel_time[wheel] = t
        if frame_id != self.trigger_id:
            return None
        return self.sample(t)

    def sample(self, t: float) -> Sample:
        """The sample at host time t (s) from the latest values (normally at the trigger frame)."""
        limit = t - self._stale_imu
        oldest = min(self._times)
        imu_stale = oldest < limit
        imu_updated = oldest > self._last_sample_t
        self._last_sample_t = t
        v = self._values
        if self._permutation is not None:
            (gx, sx), (gy, sy), (gz, sz) = self._permutation
            gyro = (sx * v[gx], sy * v[gy], sz * v[gz])
            accel = (sx * v[3 + gx], sy * v[3 + gy], sz * v[3 + gz])
        else:
            (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self._matrix
            a, b, c, d, e, f = v
            gyro = (m00 * a + m01 * b + m02 * c, m10 * a + m11 * b + m12 * c, m20 * a + m21 * b + m22 * c)
            accel = (m00 * d + m01 * e + m02 * f, m10 * d + m11 * e + m12 * f, m20 * d + m21 * e + m22 * f)
        speed = self.vehicle_speed.update(t)
        source = speed.source
        speed_stale = (
            source == "none"
            or t - self._wheel_time.get(source, -math.inf) > self._stale_wheel
            or not math.isfinite(speed.speed_mps)
            or not math.isfinite(speed.accel_mps2)
        )
        return Sample(t, gyro, accel, speed, imu_stale, speed_stale, imu_updated)
