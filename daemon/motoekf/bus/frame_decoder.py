"""CAN frame -> estimator input values in SI units, from the DBC via cantools.

No I/O: the live service and replay both call ``FrameDecoder.decode``. A frame that
cannot be used is counted by kind and skipped; it never raises to the caller.

Speed: cantools' ``Message.decode`` costs about 1.6 us a frame plus a dict, more
than the whole rest of a replay's per-frame budget. So, for each input message,
the signals the config uses are compiled from cantools' signal definitions (start
bit, length, byte order, signedness, scale, offset) into one ``struct`` format when
they are all byte-aligned little- or big-endian integers of 8, 16, 32 or 64 bits;
any other layout (odd bit positions, floats, multiplexing) is decoded by
cantools itself. Both paths give identical values (tests/bus/test_frame_decoder.py
checks the compiled one against cantools on random payloads of every message of
the shipped DBC files).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from ..config import Config
from .frame_keys import EXTENDED_FLAG, ref_key, trigger_key

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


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


def compile_struct(message: Any, names: list[str]) -> struct.Struct | None:
    """One struct unpacking the raw values of ``names`` (in that order), or None if not byte-aligned."""
    spans = []
    for name in names:
        sig = message.get_signal_by_name(name)
        code = _STRUCT_CODES.get((sig.length, bool(sig.is_signed)))
        if code is None or sig.is_float or sig.multiplexer_ids:
            return None
        if sig.byte_order == "little_endian":
            if sig.start % 8:
                return None
            first, order = sig.start // 8, "<"
        else:  # big endian: cantools' start is the most significant bit, numbered as in DBC files
            if sig.start % 8 != 7:
                return None
            first, order = sig.start // 8, ">"
        spans.append((first, sig.length // 8, order, code, name))
    if len({s[2] for s in spans}) > 1:
        return None  # mixed byte orders in one struct: leave it to cantools
    order = spans[0][2] if spans else "<"
    by_start = sorted(spans)
    fmt, pos = order, 0
    for first, size, _, code, _ in by_start:
        if first < pos:
            return None  # overlapping
        fmt += f"{first - pos}x" if first > pos else ""
        fmt += code
        pos = first + size
    if pos > message.length:
        return None
    # struct yields values sorted by position; the caller wants them in ``names`` order
    return _Reordered(fmt, [by_start.index(s) for s in spans]) if by_start != spans else struct.Struct(fmt)


class _Reordered(struct.Struct):
    """A struct whose unpacked values are permuted back into the requested signal order."""

    def __init__(self, fmt: str, order: list[int]) -> None:
        super().__init__(fmt)
        self._order = order

    def unpack_from(self, buffer: Any, offset: int = 0) -> tuple[Any, ...]:  # type: ignore[override]
        raw = super().unpack_from(buffer, offset)
        return tuple(raw[i] for i in self._order)


@dataclass(frozen=True)
class _Plan:
    message: Any
    is_extended: bool
    length: int
    keys: tuple[str, ...]  # input keys, in value order
    names: tuple[str, ...]
    # per value: (scale, offset, factor to SI, minimum, maximum); None scale = identity conversion
    scaling: tuple[tuple[float, float, float, float, float], ...]
    fast: struct.Struct | None


def _plan(message: Any, sigs: list[tuple[str, str, float]]) -> _Plan:
    """How to decode the (input key, signal name, factor to SI) ``sigs`` of one message."""
    scaling = []
    for _, name, factor in sigs:
        sig = message.get_signal_by_name(name)
        # the DBC's [min|max], widened by half a raw step: the largest raw value times the scale lands a rounding
        # error past a maximum written to the LSB (4095 * 0.0001 - 0.2048 > 0.2047), and a rounded [min|max]
        # of a hand-written DBC may cut into the last step; neither is a value out of range
        half_lsb = 0.5 * abs(float(sig.scale))
        lo = -math.inf if sig.minimum is None else float(sig.minimum) - half_lsb
        hi = math.inf if sig.maximum is None else float(sig.maximum) + half_lsb
        scaling.append((float(sig.scale), float(sig.offset), factor, lo, hi))
    names = [name for _, name, _ in sigs]
    return _Plan(message, bool(message.is_extended_frame), message.length, tuple(k for k, _, _ in sigs),
                 tuple(names), tuple(scaling), compile_struct(message, names))


class FrameDecoder:
    """Decodes the configured input messages into tuples of SI values.

    ``keys(frame_id)`` names the values: ``gyro_x`` ... ``accel_z`` (sensor axes,
    before mounting), ``front.tooth_count``, ``front.edge_time``, ``front.speed``
    and the same for ``rear``.
    """

    def __init__(self, config: Config) -> None:
        wanted: dict[int, list[tuple[str, str, float]]] = {}  # frame key -> (input key, signal, factor)
        for key, ref in config.imu.items():
            wanted.setdefault(ref_key(config, ref), []).append((key, ref.signal, ref.factor))
        for wheel, spec in config.wheels.items():
            if spec is None:
                continue
            for part in ("tooth_count", "edge_time", "speed"):
                ref = getattr(spec, part)
                if ref is not None:
                    wanted.setdefault(ref_key(config, ref), []).append((f"{wheel}.{part}", ref.signal, ref.factor))
        wanted.setdefault(trigger_key(config), [])
        self._plans: dict[int, _Plan] = {key: _plan(config.db.get_message_by_frame_id(key), sigs)
                                         for key, sigs in wanted.items()}
        self.counters = FrameCounters()
        self.last_error: str = ""

    @property
    def frame_ids(self) -> list[int]:
        """The input messages' frame keys (bus/frame_keys.py: the ID, | EXTENDED_FLAG when extended)."""
        return sorted(self._plans)

    def keys(self, frame_id: int) -> tuple[str, ...]:
        """The input keys of the values a frame key decodes to."""
        return self._plans[frame_id].keys

    def plan(self, frame_id: int) -> _Plan | None:
        """How frames of a frame key are decoded (message, length, signal names, scaling), or None."""
        return self._plans.get(frame_id)

    def decode(self, frame_id: int, data: bytes, is_extended: bool = False) -> tuple[float, ...] | None:
        """SI values of one frame in ``keys`` order, or None (counted) when it is not used.

        ``frame_id`` with ``is_extended``, or a frame key (frame_keys.frame_key) with ``is_extended`` False.
        """
        c = self.counters
        c.received += 1
        plan = self._plans.get(frame_id | EXTENDED_FLAG if is_extended else frame_id)
        if plan is None:
            c.ignored += 1
            return None
        if len(data) != plan.length:
            c.wrong_length += 1
            self.last_error = f"{plan.message.name}: {len(data)} bytes, expected {plan.length}"
            return None
        if plan.fast is not None:
            raw = plan.fast.unpack_from(data)
        else:
            try:
                decoded = plan.message.decode(data, decode_choices=False, scaling=False)
            except Exception as exc:  # noqa: BLE001 - cantools raises DecodeError and others on bad payloads
                c.undecodable += 1
                self.last_error = f"{plan.message.name}: {exc}"
                return None
            try:
                raw = [decoded[name] for name in plan.names]
            except KeyError as exc:  # a multiplexed signal that this frame does not carry
                c.undecodable += 1
                self.last_error = f"{plan.message.name}: signal {exc} not in this frame"
                return None
        out = []
        for value, (scale, offset, factor, lo, hi) in zip(raw, plan.scaling):  # noqa: B905 (same length)
            if scale != 1.0 or offset != 0.0:
                value = value * scale + offset  # cantools' raw_to_scaled
            if not math.isfinite(value):
                c.non_finite += 1
                self.last_error = f"{plan.message.name}: non-finite value"
                return None
            if value < lo or value > hi:
                c.out_of_range += 1
                self.last_error = f"{plan.message.name}: {value} outside [{lo}, {hi}]"
                return None
            out.append(value * factor if factor != 1.0 else value)
        c.decoded += 1
        return tuple(out)
