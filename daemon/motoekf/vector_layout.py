"""Flat float vectors declared once, by name: the state and constants of every per-sample object.

The step functions (estimation/*_step.py, the monitors, the wheels, the assembler, the pipeline) keep
their state and constants in flat float vectors, Python lists live and float64 arrays in the compiled
kernels, indexed by plain int module constants (numba folds them; Python reads a global). Those
constants are not written by hand: each vector is declared once as a ``VectorLayout`` (ordered named
fields, each with its unit, which gives its kind) and the constants are generated from it into the
module, right below the declaration, between two marker lines, as PX4 generates its EKF's state:

    AUX = VectorLayout("A_", "AUX_SIZE", "aux", '''
        has_prev        flag   a sample was taken since the (re)start
        prev_t          s      its time
        pwx,pwy,pwz     rad/s  its raw body rates
        changed[6]      s      when each of the 6 IMU values last changed (an array of 6 slots)
    ''')
    # generated from AUX by `python -m motoekf.vector_layout --write`: edit AUX, not these lines
    (A_HAS_PREV, A_PREV_T, A_PWX, A_PWY, A_PWZ) = range(5)
    A_CHANGED = 5  # [6]
    AUX_SIZE = 11
    # end of generated AUX
    AUX.verify(globals())

A line of the table is ``names unit description``: one name, several with the same unit joined by
commas, or ``name[n]`` for n slots from one index. The unit ``flag`` (1.0 / 0.0) reads as bool,
``count`` as int, any other as float; ``p[n]  cov`` is the upper triangle of the covariance of the
layout's first n fields, row by row (constants P00 P01 ... P11 ...); ``first=k`` starts the fields at index k
(a head shared with another layout of the same vector). ``verify`` (at import) refuses a module
whose generated lines are stale; ``python -m motoekf.vector_layout`` checks every module of the package
and ``--write`` regenerates them (the test suite fails on a stale one). ``layout.slot(name)`` is a
holder class's attribute for one field (``StateSlot``).

Imports nothing of motoekf but exit_codes (a base room).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .exit_codes import EX_DATAERR, EX_OK, EX_SOFTWARE, EX_USAGE

KIND_OF_UNIT: dict[str, type] = {"flag": bool, "count": int}  # any other unit: float
_LINE = re.compile(r"^(?P<names>[a-z][a-z0-9_]*(?:,[a-z][a-z0-9_]*)*)(?:\[(?P<n>[1-9][0-9]*)\])?\s+"
                   r"(?P<unit>\S+)\s+(?P<doc>\S.*)$")
_BEGIN = re.compile(r"^# generated from (?P<name>[A-Z][A-Z0-9_]*) by `python -m motoekf\.vector_layout --write`")
_END = "# end of generated {}"
LINE_LENGTH = 120
generating = False  # True while the generator runs the declarations (verify then passes)


@dataclass(frozen=True)
class Field:
    """One named slot (length 1) or array (length n) of a vector: its index, unit and meaning."""

    name: str
    index: int
    unit: str
    doc: str
    length: int = 1

    @property
    def kind(self) -> type:
        """The Python type the slot reads as (bool for flags, int for counts, else float)."""
        return KIND_OF_UNIT.get(self.unit, float)


class VectorLayout:
    """The ordered fields of one flat vector: the constants ``<prefix><NAME>`` and ``<size_name>`` derive from it.

    ``vector`` is the attribute of a holder object that keeps the vector (``slot``). ``first``: the index of
    the first field (the slots before it are another layout's, shared: a common head).
    """

    def __init__(self, prefix: str, size_name: str, vector: str, table: str, first: int = 0) -> None:
        self.prefix, self.size_name, self.vector, self.first = prefix, size_name, vector, first
        self.fields: list[Field] = []
        for number, line in enumerate(table.strip("\n").splitlines(), 1):
            if line.strip():
                self._add(line.strip(), number)
        self.size = first + sum(f.length for f in self.fields)
        self.by_name = {f.name: f for f in self.fields}

    def _add(self, line: str, number: int) -> None:
        m = _LINE.match(line)
        if m is None:
            raise ValueError(f"{self.size_name}: line {number} of the table is not 'names unit description': {line!r}")
        names, n, unit, doc = m["names"].split(","), int(m["n"] or 1), m["unit"], m["doc"]
        if unit == "cov":
            names, n = self._covariance(names, n, number), 1
        elif n > 1 and len(names) > 1:
            raise ValueError(f"{self.size_name}: line {number}: an array is one name: {line!r}")
        index = self.first + sum(f.length for f in self.fields)
        for name in names:
            if any(f.name == name for f in self.fields):
                raise ValueError(f"{self.size_name}: line {number}: {name} declared twice")
            self.fields.append(Field(name, index, unit, doc, n))
            index += n

    def _covariance(self, names: list[str], n: int, number: int) -> list[str]:
        """Names of the upper triangle of the covariance of the first n fields (rows, then columns)."""
        if len(names) != 1 or n > len(self.fields) or any(f.length != 1 for f in self.fields[:n]):
            raise ValueError(f"{self.size_name}: line {number}: cov needs one name and n scalar fields before it")
        return [f"{names[0]}{i}{j}" for i in range(n) for j in range(i, n)]

    def constant(self, name: str) -> str:
        """The module constant of field ``name``."""
        return self.prefix + name.upper()

    def constants(self) -> dict[str, int]:
        """Every constant this layout defines, with its value: the fields' indices, then the size."""
        out = {self.constant(f.name): f.index for f in self.fields}
        out[self.size_name] = self.size
        return out

    def slot(self, name: str, writable: bool = True) -> StateSlot:
        """A holder class's attribute for field ``name`` of the holder's ``vector``, read as the field's kind."""
        f = self.by_name[name]
        if f.length != 1:
            raise ValueError(f"{self.size_name}: {name} is an array of {f.length}, not one slot")
        return StateSlot(f.index, f.kind, self.vector, writable)

    def verify(self, namespace: dict[str, Any]) -> None:
        """Refuse (at import) a module whose generated constants differ from this layout."""
        if generating:
            return
        stale = [k for k, v in self.constants().items() if namespace.get(k) != v or type(namespace.get(k)) is not int]
        if stale:
            module = namespace.get("__name__", "?")
            raise ImportError(f"{module}: the generated constants {', '.join(stale[:4])} differ from their layout "
                              f"(the one of {self.size_name}): run python -m motoekf.vector_layout --write")

    def generated_lines(self, name: str) -> list[str]:
        """The module lines generated from this layout, bound to the module variable ``name``."""
        lines = [f"# generated from {name} by `python -m motoekf.vector_layout --write`: edit {name}, not these lines"]
        for group in self._runs():
            if len(group) == 1 or group[0].length != 1:
                f = group[0]
                lines.append(f"{self.constant(f.name)} = {f.index}" + (f"  # [{f.length}]" if f.length > 1 else ""))
            else:
                lo, hi = group[0].index, group[-1].index + 1
                value = f"range({lo}, {hi})" if lo else f"range({hi})"
                lines += _wrapped([self.constant(f.name) for f in group], value)
        lines.append(f"{self.size_name} = {self.size}")
        lines.append(_END.format(name))
        return lines

    def _runs(self) -> Iterator[list[Field]]:
        """The fields in runs of scalars (one ``range`` each); an array is a run of its own."""
        run: list[Field] = []
        for f in self.fields:
            if f.length != 1:
                if run:
                    yield run
                yield [f]
                run = []
            else:
                run.append(f)
        if run:
            yield run


def _wrapped(names: list[str], value: str) -> list[str]:
    """``(a, b, ...) = value`` in lines of at most LINE_LENGTH characters."""
    lines, line = [], "("
    for k, n in enumerate(names):
        piece = n + (", " if k < len(names) - 1 else f") = {value}")
        if len(line) + len(piece.rstrip()) > LINE_LENGTH:
            lines.append(line.rstrip())
            line = " "
        line += piece
    return [*lines, line]


class StateSlot:
    """Descriptor: ``obj.<vector>[index]`` read as ``kind`` and written as float (a holder's named attribute;
    ``writable`` False: read only, as constants set by the holder's constructor)."""

    __slots__ = ("index", "kind", "vector", "writable")

    def __init__(self, index: int, kind: type = float, vector: str = "s", writable: bool = True) -> None:
        self.index, self.kind, self.vector, self.writable = index, kind, vector, writable

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return self.kind(getattr(obj, self.vector)[self.index])

    def __set__(self, obj: Any, value: Any) -> None:
        if not self.writable:
            raise AttributeError(f"{type(obj).__name__}: this attribute is read only (a constant)")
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


# --- the generator ---------------------------------------------------------------------------------------------

PACKAGE = Path(__file__).resolve().parent


def module_of(path: Path) -> str:
    """The dotted module name of a file of the package (a file elsewhere: its stem, a top-level module)."""
    resolved = path.resolve()
    if not resolved.is_relative_to(PACKAGE):
        return resolved.stem
    parts = list(resolved.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def regenerated(path: Path) -> str:
    """The file's text with every generated block rewritten from the layout declared above it.

    Each block's layout is read by running the module's source up to the block (its imports and the
    declaration; nothing below it), so a stale or half-edited module still regenerates.
    """
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    out: list[str] = []
    k = 0
    while k < len(lines):
        m = _BEGIN.match(lines[k])
        if m is None:
            out.append(lines[k])
            k += 1
            continue
        name = m["name"]
        end = next((j for j in range(k, len(lines)) if lines[j].rstrip("\n") == _END.format(name)), None)
        if end is None:
            raise ValueError(f"{path}: no line {_END.format(name)!r} after the generated block of {name}")
        layout = _declared(path, "".join(lines[:k]), name)
        out += [line + "\n" for line in layout.generated_lines(name)]
        k = end + 1
    return "".join(out)


def _declared(path: Path, source: str, name: str) -> VectorLayout:
    """The layout ``name`` that ``source`` (a prefix of the module at path) declares."""
    global generating
    module = module_of(path)
    namespace: dict[str, Any] = {"__name__": module, "__package__": module.rpartition(".")[0],
                                 "__file__": str(path)}
    generating = True
    try:
        exec(compile(source, str(path), "exec"), namespace)  # our own package's source
    finally:
        generating = False
    layout = namespace.get(name)
    if not isinstance(layout, VectorLayout):
        raise ValueError(f"{path}: {name} above its generated block is not a VectorLayout")
    return layout


def layout_files() -> list[Path]:
    """Every file of the package with a generated block."""
    return sorted(p for p in PACKAGE.rglob("*.py")
                  if any(_BEGIN.match(line) for line in p.read_text(encoding="utf-8").splitlines()))


def stale_files(paths: list[Path]) -> list[Path]:
    """The files whose generated blocks differ from their layouts."""
    return [p for p in paths if regenerated(p) != p.read_text(encoding="utf-8")]


def main(argv: list[str] | None = None) -> int:
    """Check (or with --write regenerate) the generated constants of the package's layouts; sysexits codes."""
    parser = argparse.ArgumentParser(prog="python -m motoekf.vector_layout", description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="files to look at (default: every file of the package)")
    parser.add_argument("--write", action="store_true", help="rewrite the stale generated blocks")
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return EX_OK if e.code == 0 else EX_USAGE
    try:
        paths = args.files or layout_files()
        stale = stale_files(paths)
        for p in stale:
            if args.write:
                p.write_text(regenerated(p), encoding="utf-8")
            print(f"{'rewrote' if args.write else 'stale'}: {p}")
    except (OSError, ValueError, SyntaxError, ImportError) as e:
        print(f"motoekf.vector_layout: {e}", file=sys.stderr)
        return EX_SOFTWARE
    return EX_DATAERR if stale and not args.write else EX_OK


if __name__ == "__main__":  # the package's module, not this __main__ copy: the declarations use its classes
    from motoekf.vector_layout import main as package_main

    sys.exit(package_main())
