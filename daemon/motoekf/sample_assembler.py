"""Decoded input values -> one estimator sample per trigger frame.

Keeps the latest value of each IMU input with its receive time, feeds wheel
frames to the wheel-speed objects, and on the trigger message emits a ``Sample``
in body axes (the configured IMU mounting applied) with staleness flags. No I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import IMU_INPUTS, Config
from .wheel_speed import EncoderWheel, SpeedEstimate, SpeedSignalWheel, VehicleSpeed


@dataclass(frozen=True)
class Sample:
    """One estimator sample at host time t (s); body axes, SI units."""

    t: float
    gyro: tuple[float, float, float]  # rad/s
    accel: tuple[float, float, float]  # m/s^2, specific force
    speed: SpeedEstimate
    imu_stale: bool
    speed_stale: bool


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
    """Collects decoded values; ``add`` returns a Sample when the trigger message arrives."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.trigger_id = config.trigger_id
        self.vehicle_speed = make_vehicle_speed(config)
        self._front = self.vehicle_speed_wheel("front")
        self._rear = self.vehicle_speed_wheel("rear")
        self._values = [math.nan] * 6
        self._times = [-math.inf] * 6
        self._index = {key: i for i, key in enumerate(IMU_INPUTS)}
        self._wheel_time = {"front": -math.inf, "rear": -math.inf}
        self._mounting = config.mounting
        self._stale_imu = config.stale_imu_s
        self._stale_wheel = config.stale_wheel_s

    def vehicle_speed_wheel(self, name: str) -> EncoderWheel | SpeedSignalWheel | None:
        return getattr(self.vehicle_speed, name)

    def reset(self) -> None:
        self._values = [math.nan] * 6
        self._times = [-math.inf] * 6
        self._wheel_time = {"front": -math.inf, "rear": -math.inf}
        self.vehicle_speed.reset()

    def add(self, t: float, frame_id: int, values: dict[str, float]) -> Sample | None:
        """Take one decoded frame received at host time t (s)."""
        wheel_parts: dict[str, dict[str, float]] = {}
        index = self._index
        for key, value in values.items():
            i = index.get(key)
            if i is not None:
                self._values[i] = value
                self._times[i] = t
            else:
                wheel, part = key.split(".")
                wheel_parts.setdefault(wheel, {})[part] = value
        for wheel, parts in wheel_parts.items():
            obj = self._front if wheel == "front" else self._rear
            if "speed" in parts:
                obj.add_speed(t, parts["speed"])  # type: ignore[union-attr]
            else:
                obj.add_frame(t, int(parts["tooth_count"]), int(parts["edge_time"]))  # type: ignore[union-attr]
            self._wheel_time[wheel] = t
        if frame_id != self.trigger_id:
            return None
        return self._sample(t)

    def _sample(self, t: float) -> Sample:
        limit = t - self._stale_imu
        imu_stale = min(self._times) < limit
        v = self._values
        (gx, sx), (gy, sy), (gz, sz) = self._mounting
        gyro = (sx * v[gx], sy * v[gy], sz * v[gz])
        accel = (sx * v[3 + gx], sy * v[3 + gy], sz * v[3 + gz])
        speed = self.vehicle_speed.update(t)
        source = speed.source
        speed_stale = (
            source == "none"
            or t - self._wheel_time.get(source, -math.inf) > self._stale_wheel
            or not math.isfinite(speed.speed_mps)
            or not math.isfinite(speed.accel_mps2)
        )
        return Sample(t, gyro, accel, speed, imu_stale, speed_stale)
