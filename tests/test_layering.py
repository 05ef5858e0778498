"""The package's rooms keep their order: no module imports a higher room (motoekf/__init__.py)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import motoekf

PACKAGE = Path(motoekf.__file__).resolve().parent

# rank of each room; a module may import its own room and lower ranks only (service and offline are peers)
RANKS = {"base": -1, "estimation": 0, "config": 1, "bus": 2, "pipeline": 3, "service": 4, "offline": 4, "sim": 5,
         "cli": 6}
# modules at the package root that are rooms of their own
ROOT_MODULES = {"exit_codes": "base", "vector_layout": "base", "attitude_pipeline": "pipeline",
                "attitude_pipeline_step": "pipeline", "cli": "cli", "__main__": "cli"}


def room_of(module: str) -> str | None:
    """Room of a dotted module name inside motoekf; None for the package root itself."""
    parts = module.split(".")
    assert parts[0] == "motoekf", module
    if len(parts) == 1:
        return None
    if parts[1] in ROOT_MODULES:
        return ROOT_MODULES[parts[1]]
    if parts[1] in RANKS:
        return parts[1]
    raise AssertionError(f"{module} is in no room: add it to RANKS / ROOT_MODULES (and the order in __init__.py)")


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every motoekf import in the file, relative ones resolved."""
    return imports_in(path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py")


def imports_in(source: str, name: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module name) of every motoekf import in the source of module ``name``."""
    package = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "motoekf"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base_parts)
            else:
                base = node.module.split(".")[0] if node.module else ""
                if base != "motoekf":
                    continue
                base = ""
            target = f"{base}.{node.module}" if base and node.module else (base or node.module)
            if target == "motoekf":  # from the root: a lazy export lives in its room, anything else is a module
                found += [(node.lineno, root_name(a.name)) for a in node.names]
            elif node.module is None:  # from .. import x: x may be a module
                found += [(node.lineno, f"{target}.{a.name}") for a in node.names]
            else:
                found.append((node.lineno, target))
    return found


def root_name(name: str) -> str:
    """Module behind ``from motoekf import name``."""
    if name == "__version__":
        return "motoekf"
    return "motoekf" + motoekf._EXPORTS[name] if name in motoekf._EXPORTS else f"motoekf.{name}"


MODULES = sorted(PACKAGE.rglob("*.py"))


def test_every_room_is_a_package_with_init():
    for room in RANKS:
        if room not in ROOT_MODULES.values():
            assert (PACKAGE / room / "__init__.py").is_file(), room


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_imports_a_higher_room(path):
    here = room_of(module_name(path))
    for line, target in imported_modules(path):
        there = room_of(target)
        if here is None or there is None or there == here:
            continue
        assert RANKS[there] < RANKS[here], f"{path.relative_to(PACKAGE)}:{line}: {here} imports {target} ({there})"


def test_the_checker_sees_relative_and_absolute_imports():
    """The parser itself: relative imports (any level, also ``from .. import x``) and absolute ones."""
    source = ("from ..service.live_service import X\nfrom .. import config\nimport motoekf.sim.demo\n"
              "from motoekf.offline import replay\nfrom .sample_assembler import Y\n")
    assert imports_in(source, "motoekf.bus.frame_decoder", False) == [
        (1, "motoekf.service.live_service"), (2, "motoekf.config"), (3, "motoekf.sim.demo"),
        (4, "motoekf.offline"), (5, "motoekf.bus.sample_assembler")]
    assert imports_in("from .estimation import wheel_speed\nfrom motoekf import AttitudePipeline, __version__\n"
                      "from . import cli\n", "motoekf", True) == [
        (1, "motoekf.estimation"), (2, "motoekf.attitude_pipeline"), (2, "motoekf"), (3, "motoekf.cli")]
    assert [room_of(m) for _, m in imports_in(source, "motoekf.bus.frame_decoder", False)] == [
        "service", "config", "sim", "offline", "bus"]


@pytest.mark.parametrize("name", motoekf.__all__)
def test_public_names_import_from_the_package_root(name):
    namespace: dict = {}
    exec(f"from motoekf import {name}", namespace)
    assert namespace[name] is getattr(motoekf, name)


def test_import_motoekf_stays_light():
    code = ("import sys, motoekf; heavy = [m for m in ('numpy', 'can', 'cantools', 'yaml') if m in sys.modules]; "
            "sub = [m for m in sys.modules if m.startswith('motoekf.')]; print(heavy, sub)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[] []"


def runtime_imports(path: Path) -> set[str]:
    """The motoekf modules a module imports at run time (at its top or inside a function; not those under
    ``if TYPE_CHECKING:``), each resolved to a module of the package."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            node.body = [ast.Pass()]
    source = ast.unparse(tree)
    known = {module_name(p) for p in MODULES}
    found = set()
    for _, target in imports_in(source, module_name(path), path.name == "__init__.py"):
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != "motoekf":
            found.add(target)
    return found


def test_no_import_loops():
    """No module imports, at run time and however late, one that imports it back (directly or round a loop):
    each room's modules form a tree, so any of them can be read, tested and moved on its own."""
    graph = {module_name(p): runtime_imports(p) - {module_name(p)} for p in MODULES}
    loops = []

    def visit(node: str, trail: list[str], done: set[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt in trail:
                loops.append(" -> ".join([*trail[trail.index(nxt):], nxt]))
            elif nxt not in done:
                visit(nxt, [*trail, nxt], done)
        done.add(node)

    done: set[str] = set()
    for start in sorted(graph):
        if start not in done:
            visit(start, [start], done)
    assert loops == []
