"""An attribute of a holder class that lives in one slot of its flat float vector.

The per-sample objects (input_integrity.py, gyro_bias.py, innovation_monitor.py,
correction_monitor.py, frequency_separation.py) keep their state in a flat list of floats ``s``
and their constants in ``prm``, so that the same plain functions run live as Python and
compiled by numba offline. ``StateSlot`` gives the holder back its named attributes: it reads
the slot converted to the attribute's type (float, int for counters, bool for 1.0/0.0 flags)
and writes it back as a float.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class StateSlot:
    """Descriptor: ``obj.<vector>[index]`` read as ``kind`` and written as float."""

    __slots__ = ("index", "kind", "vector")

    def __init__(self, index: int, kind: type = float, vector: str = "s") -> None:
        self.index, self.kind, self.vector = index, kind, vector

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return self.kind(getattr(obj, self.vector)[self.index])

    def __set__(self, obj: Any, value: Any) -> None:
        getattr(obj, self.vector)[self.index] = float(value)


class ConstantsSlot:
    """Descriptor for a holder's parameters (a dataclass): setting them rewrites ``obj.prm`` in place from
    ``build(params)``, so whoever holds the vector (the pipeline's bound tuples, a kernel) sees the new
    constants."""

    __slots__ = ("build",)

    def __init__(self, build: Callable[[Any], list[float]]) -> None:
        self.build = build

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        return self if obj is None else obj._params

    def __set__(self, obj: Any, params: Any) -> None:
        obj._params = params
        obj.prm[:] = self.build(params)
