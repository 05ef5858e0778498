"""Estimator results and counters -> output CAN frames, as the DBC defines them.

Degrees and raw integers exist only here, at the bus edge. Values are clipped to
the DBC signal ranges (standard deviations saturate at the top of their range).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..config import ATTITUDE_QUANTITIES, ATTITUDE_VALUES, STATUS_SIGNALS, angle_factor, default_attitude_signals
from ..estimation.attitude_result import STATUS_BITS, AttitudeResult


def _clip(signal: Any, value: float) -> float:
    lo = signal.minimum if signal.minimum is not None else -math.inf
    hi = signal.maximum if signal.maximum is not None else math.inf
    return lo if value < lo else (hi if value > hi else value)


class AttitudeFrameEncoder:
    """Encodes an AttitudeResult into the attitude message: roll, pitch, stds, status bits, counter.

    ``signals`` maps our quantities (config.ATTITUDE_QUANTITIES) to the message's signal names
    (config.attitude_signals); None means our own names (config.default_attitude_signals). A
    quantity without a signal is not sent; a signal without a quantity gets its DBC initial value
    (or 0). Angles go out in each signal's unit (deg, °, rad, mrad).
    """

    def __init__(self, db: Any, message_name: str, signals: Mapping[str, str] | None = None) -> None:
        self.message = db.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id
        self.is_extended = bool(self.message.is_extended_frame)
        sig = {s.name: s for s in self.message.signals}
        if signals is None:
            required = {"Roll", "Pitch", "RollStd", "PitchStd"}
            if not required <= set(sig):
                raise ValueError(f"{message_name} lacks signals {sorted(required - set(sig))}")
            signals = default_attitude_signals(self.message)
        unknown = sorted(set(signals.values()) - set(sig)) + sorted(set(signals) - set(ATTITUDE_QUANTITIES))
        if unknown:
            raise ValueError(f"{message_name}: no such signal or quantity: {', '.join(unknown)}")
        self.signals = dict(signals)
        # (result field, signal, factor from degrees)
        self._angles = [(q, sig[s], angle_factor(sig[s].unit) or 1.0) for q, s in signals.items()
                        if q in ATTITUDE_VALUES]
        self._status = [(s, STATUS_BITS[STATUS_SIGNALS[q]]) for q, s in signals.items() if q in STATUS_SIGNALS]
        self._counter = sig[signals["counter"]] if "counter" in signals else None
        self._rest = {s.name: _clip(s, s.initial if isinstance(s.initial, int | float) else 0.0)
                      for s in self.message.signals if s.name not in self.signals.values()}
        self.counter = 0

    def encode(self, result: AttitudeResult) -> bytes:
        """Frame payload for one result; advances the rolling counter. Never sends a non-finite value."""
        values = dict(self._rest)
        finite = all(map(math.isfinite, (result.roll, result.pitch, result.roll_std, result.pitch_std)))
        status = result.status
        for quantity, signal, factor in self._angles:
            if finite:
                values[signal.name] = _clip(signal, math.degrees(getattr(result, quantity)) * factor)
            else:  # cannot happen by design; if it did, say so rather than send garbage
                values[signal.name] = _clip(signal, math.inf) if quantity.endswith("_std") else 0.0
        if not finite:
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
        values = dict(self._rest)
        for quantity, signal, _ in self._angles:
            values[signal.name] = _clip(signal, math.inf) if quantity.endswith("_std") else 0.0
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
