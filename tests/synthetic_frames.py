"""Small deterministic frame streams for service tests (a steady turn on the motoekf DBC)."""

from __future__ import annotations

import math
import random

import can

from motoekf.estimation.attitude_ekf import STANDARD_GRAVITY, body_rates, output_model


def steady_turn_frames(db, seconds: float, t0: float = 1000.0, roll_deg: float = 30.0, speed: float = 20.0,
                       drop: frozenset[str] = frozenset(), drop_from: float = math.inf,
                       drop_until: float = math.inf) -> list[can.Message]:
    """100 Hz cycles of WHEEL_FRONT, WHEEL_REAR, IMU_GYRO, IMU_ACCEL for a steady coordinated turn.

    Messages whose name is in ``drop`` are left out for drop_from <= t - t0 < drop_until. The IMU
    values carry a little deterministic noise (0.05 deg/s, 0.02 m/s^2), as every real sensor's do:
    bit-identical readings are what a frozen sensor sends (input_integrity rejects them).
    """
    rng = random.Random(7)
    phi = math.radians(roll_deg)
    psi_dot = -STANDARD_GRAVITY * math.tan(phi) / speed
    w = body_rates(phi, 0.0, 0.0, 0.0, psi_dot)
    acc = output_model([phi, 0.0], [*w, STANDARD_GRAVITY, 0.0, speed])
    msgs = {m: db.get_message_by_name(m) for m in ("WHEEL_FRONT", "WHEEL_REAR", "IMU_GYRO", "IMU_ACCEL")}
    out = []
    n = int(round(seconds * 100))
    for k in range(n):
        t = k * 0.01
        values = {}
        for prefix, radius in (("Front", 0.30), ("Rear", 0.31)):
            pitch = 2 * math.pi * radius / 48
            teeth = int(speed * t / pitch)
            edge_us = int(round((teeth * pitch / speed) * 1e6)) + 5_000_000
            values[f"WHEEL_{prefix.upper()}"] = {f"{prefix}ToothCount": teeth % 65536,
                                                 f"{prefix}EdgeTime": edge_us % 2**32, f"{prefix}Counter": k % 16}
        gn, an = (rng.gauss(0.0, 0.05) for _ in range(3)), (rng.gauss(0.0, 0.02) for _ in range(3))
        values["IMU_GYRO"] = {"GyroX": math.degrees(w[0]) + next(gn), "GyroY": math.degrees(w[1]) + next(gn),
                              "GyroZ": math.degrees(w[2]) + next(gn), "GyroCounter": k % 16}
        values["IMU_ACCEL"] = {"AccelX": acc[0] + next(an), "AccelY": acc[1] + next(an), "AccelZ": acc[2] + next(an),
                               "AccelCounter": k % 16}
        for i, (name, message) in enumerate(msgs.items()):
            if name in drop and drop_from <= t < drop_until:
                continue
            out.append(can.Message(timestamp=t0 + t + 0.0002 * (i + 1), arbitration_id=message.frame_id,
                                   data=message.encode(values[name]), is_extended_id=False))
    return out
