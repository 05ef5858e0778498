"""Estimator results and counters -> output CAN frames, as the DBC defines them.

Degrees and raw integers exist only here, at the bus edge. Values are clipped to
the DBC signal ranges (standard deviations saturate at the top of their range).
"""

from __future__ import annotations

import math
from typing import Any

from ..estimation.attitude_result import STATUS_BITS, AttitudeResult


def _clip(signal: Any, value: float) -> float:
    lo = signal.minimum if signal.minimum is not None else -math.inf
    hi = signal.maximum if signal.maximum is not None else math.inf
    return lo if value < lo else (hi if value > hi else value)


class AttitudeFrameEncoder:
    """Encodes an AttitudeResult into the attitude message (roll, pitch, stds, status bits, counter)."""

    def __init__(self, db: Any, message_name: str) -> None:
        self.message = db.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id
        self.is_extended = bool(self.message.is_extended_frame)
        names = {s.name for s in self.message.signals}
        required = {"Roll", "Pitch", "RollStd", "PitchStd"}
        if not required <= names:
            raise ValueError(f"{message_name} lacks signals {sorted(required - names)}")
        self._sig = {s.name: s for s in self.message.signals}
        self._status = [(n, b) for n, b in STATUS_BITS.items() if n in names]
        self._counter = next((s for s in self.message.signals if s.name.endswith("Counter")), None)
        self.counter = 0

    def encode(self, result: AttitudeResult) -> bytes:
        """Frame payload for one result; advances the rolling counter. Never sends a non-finite value."""
        sig = self._sig
        finite = all(map(math.isfinite, (result.roll, result.pitch, result.roll_std, result.pitch_std)))
        status = result.status
        if finite:
            values = {
                "Roll": _clip(sig["Roll"], math.degrees(result.roll)),
                "Pitch": _clip(sig["Pitch"], math.degrees(result.pitch)),
                "RollStd": _clip(sig["RollStd"], math.degrees(result.roll_std)),
                "PitchStd": _clip(sig["PitchStd"], math.degrees(result.pitch_std)),
            }
        else:  # cannot happen by design; if it did, say so rather than send garbage
            values = {"Roll": 0.0, "Pitch": 0.0, "RollStd": _clip(sig["RollStd"], math.inf),
                      "PitchStd": _clip(sig["PitchStd"], math.inf)}
            status &= ~STATUS_BITS["Valid"]
        for name, bit in self._status:
            values[name] = 1 if status & bit else 0
        return self._encode(values)

    def _encode(self, values: dict[str, float]) -> bytes:
        if self._counter is not None:
            values[self._counter.name] = self.counter
            self.counter = (self.counter + 1) % (1 << self._counter.length)
        return self.message.encode(values, strict=False)

    def encode_not_valid(self) -> bytes:
        """The plainest 'not valid' frame (zero angles, saturated stds, no status bit but Valid = 0),
        for when ``encode`` itself failed: the consumer still hears that there is no estimate."""
        sig = self._sig
        values: dict[str, float] = {"Roll": 0.0, "Pitch": 0.0, "RollStd": _clip(sig["RollStd"], math.inf),
                                    "PitchStd": _clip(sig["PitchStd"], math.inf)}
        for name, _ in self._status:
            values[name] = 0
        return self._encode(values)


class DiagnosticsFrameEncoder:
    """Encodes the service counters into the diagnostics message (saturating, FramesReceived wraps)."""

    def __init__(self, db: Any, message_name: str) -> None:
        self.message = db.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id
        self.is_extended = bool(self.message.is_extended_frame)

    def encode(self, counters: dict[str, int]) -> bytes:
        values = {}
        for s in self.message.signals:
            top = (1 << s.length) - 1
            value = int(counters.get(s.name, 0))
            values[s.name] = value & top if s.name == "FramesReceived" else min(value, top)
        return self.message.encode(values, strict=False)
