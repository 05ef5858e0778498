"""CAN frame -> estimator input values in SI units, with cantools and the config.

No I/O: the live service and replay both call ``FrameDecoder.decode``. A frame that
cannot be used is counted by kind and skipped; it never raises to the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from .config import Config


@dataclass
class FrameCounters:
    """Every frame lands in exactly one of: ignored, decoded, or one error kind."""

    received: int = 0
    ignored: int = 0  # not an input ID (or remote / error frame)
    decoded: int = 0
    wrong_length: int = 0
    undecodable: int = 0
    out_of_range: int = 0
    non_finite: int = 0

    @property
    def decode_errors(self) -> int:
        return self.wrong_length + self.undecodable + self.out_of_range + self.non_finite

    def as_dict(self) -> dict[str, int]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["decode_errors"] = self.decode_errors
        return d


@dataclass(frozen=True)
class _Plan:
    message: Any
    is_extended: bool
    length: int
    # (input key, signal name, factor to SI, minimum, maximum)
    signals: tuple[tuple[str, str, float, float, float], ...]


class FrameDecoder:
    """Decodes the configured input messages into ``{input key: SI value}``.

    Input keys: ``gyro_x`` ... ``accel_z`` (sensor axes, before mounting),
    ``front.tooth_count``, ``front.edge_time``, ``front.speed`` and the same for ``rear``.
    """

    def __init__(self, config: Config) -> None:
        wanted: dict[int, list[tuple[str, str, float]]] = {}
        for key, ref in config.imu.items():
            wanted.setdefault(ref.frame_id, []).append((key, ref.signal, ref.factor))
        for wheel, spec in config.wheels.items():
            if spec is None:
                continue
            for part in ("tooth_count", "edge_time", "speed"):
                ref = getattr(spec, part)
                if ref is not None:
                    wanted.setdefault(ref.frame_id, []).append((f"{wheel}.{part}", ref.signal, ref.factor))
        wanted.setdefault(config.trigger_id, [])
        self._plans: dict[int, _Plan] = {}
        for frame_id, sigs in wanted.items():
            message = config.db.get_message_by_frame_id(frame_id)
            plan_signals = []
            for key, name, factor in sigs:
                sig = message.get_signal_by_name(name)
                lo = -math.inf if sig.minimum is None else float(sig.minimum)
                hi = math.inf if sig.maximum is None else float(sig.maximum)
                plan_signals.append((key, name, factor, lo, hi))
            self._plans[frame_id] = _Plan(message, bool(message.is_extended_frame), message.length,
                                          tuple(plan_signals))
        self.counters = FrameCounters()
        self.last_error: str = ""

    @property
    def frame_ids(self) -> list[int]:
        return sorted(self._plans)

    def decode(self, frame_id: int, data: bytes, is_extended: bool = False) -> dict[str, float] | None:
        """Input values of one frame, or None (counted) when the frame is not used."""
        c = self.counters
        c.received += 1
        plan = self._plans.get(frame_id)
        if plan is None or plan.is_extended != is_extended:
            c.ignored += 1
            return None
        if len(data) != plan.length:
            c.wrong_length += 1
            self.last_error = f"{plan.message.name}: {len(data)} bytes, expected {plan.length}"
            return None
        try:
            decoded = plan.message.decode(data, decode_choices=False)
        except Exception as exc:  # cantools raises DecodeError and others on bad payloads
            c.undecodable += 1
            self.last_error = f"{plan.message.name}: {exc}"
            return None
        values: dict[str, float] = {}
        for key, name, factor, lo, hi in plan.signals:
            v = decoded[name]
            if not math.isfinite(v):
                c.non_finite += 1
                self.last_error = f"{plan.message.name}.{name}: non-finite value"
                return None
            if v < lo or v > hi:
                c.out_of_range += 1
                self.last_error = f"{plan.message.name}.{name}: {v} outside [{lo}, {hi}]"
                return None
            values[key] = v * factor if factor != 1.0 else v
        c.decoded += 1
        return values
