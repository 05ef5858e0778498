"""numba, when it is installed (the ``motoekf[fast]`` extra), for the offline kernels only.

Nothing imports numba until an offline kernel is first asked for (``compile_kernel``); the
live service never asks (its systemd unit forbids writable executable memory, so it could not
JIT anyway). The bank kernels compile once per process (about a second, bench/bench_tune.py
prints it, small against any tuning). Replay's kernel is larger (the whole pipeline step): it
is kept in numba's on-disk cache (``cache_sources``), in ``kernel_cache_dir()``: the directory
``MOTOEKF_CACHE_DIR`` names, else ``$XDG_CACHE_HOME/motoekf`` or ``~/.cache/motoekf``; a
sub-directory per numba version and per content of the kernel's packages' files (numba itself
checks only the file of each function it caches, not the files of the functions it calls nor
those of the constants it froze in). A directory that cannot be written, or no home directory,
means no cache, never an error; nor is a cache that cannot be read (garbage in its ``.nbi`` or
``.nbc`` files made every later load fail): its files are discarded, the kernel compiled again
once, and one line on stderr says so. Without numba,
``compile_kernel`` returns None and callers run the same source as Python.

Why numba (measured on the 2-core development machine under load, bank kernel at M = 400, one
thread, per member-step, scalar AttitudeEKF loop in the same run = 1x):

| compiler              | installed            | import  | compile            | speed        | same source |
| numba 0.68 + llvmlite | 212 MB               | 0.15 s  | 2-4.5 s at run     | 75 ns, 38x * | yes         |
| mypyc (mypy 2.4)      | 68 MB at build, .so  | 1 ms    | 37 s, C compiler   | 215 ns, 13x  | yes, typed  |
| Cython 3.3, plain .py | 17 MB at build, .so  | 1 ms    | 66 s, C compiler   | 3.4 us, 0.8x | yes         |
| numpy (the old bank)  | 0 (a dependency)     | -       | -                  | 310 ns, 9x   | no: rewrite |
| plain Python          | 0                    | -       | -                  | 1-2x         | yes         |

(* the kernel as it was compared; since, inlined, in blocks of members and with fused multiply-adds: 59 ns,
51x.) Cython is fast only with C types (a second dialect of the step); mypyc and Cython need a C
compiler wherever the package is installed (or a wheel per platform); numba ships wheels.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

_compiled: dict[str, Callable[..., Any]] = {}
_missing: list[str] = []


def numba_missing_reason() -> str:
    """'' when numba can be imported, else why not (for skips and notes)."""
    if not _missing:
        try:
            import numba  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            _missing.append(f"numba is not installed ({exc}); install the 'fast' extra: pip install 'motoekf[fast]'")
        else:
            _missing.append("")
    return _missing[0]


def kernel_cache_dir() -> Path | None:
    """Where compiled kernels are kept on disk (MOTOEKF_CACHE_DIR, else the user's cache directory); None
    when there is no such place (no home directory)."""
    explicit = os.environ.get("MOTOEKF_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        home = os.path.expanduser("~")
        if home.startswith("~"):  # no HOME and no passwd entry: not the current directory
            return None
        base = os.path.join(home, ".cache")
    return Path(base) / "motoekf"


def _package_files(sources: Sequence[Callable[..., Any]]) -> list[Path]:
    """Every .py file of the top-level packages the functions come from: numba freezes the globals a kernel
    reads (constants of modules that define no kernel function, such as the status bits) into its code."""
    roots = set()
    for f in sources:
        d = Path(f.__code__.co_filename).resolve().parent
        while (d.parent / "__init__.py").exists():
            d = d.parent
        roots.add(d)
    return sorted(p for root in roots for p in root.rglob("*.py"))


def _cache_subdir(sources: Sequence[Callable[..., Any]], version: str, create: bool = True) -> Path | None:
    """The cache directory for kernels built from these functions (keyed by numba's version and the content
    of their packages' files): None where it cannot be written (or, without ``create``, does not exist)."""
    base = kernel_cache_dir()
    if base is None:
        return None
    digest = hashlib.sha256(version.encode())
    for path in _package_files(sources):
        try:
            digest.update(str(path).encode() + b"\0" + path.read_bytes())
        except OSError:
            return None  # a source that cannot be read: nothing to key the cache by
    directory = base / f"numba-{version}-{digest.hexdigest()[:16]}"
    if not create:
        return directory if directory.is_dir() else None
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError:
        return None
    return directory


def kernel_in_cache(name: str, factory: Callable[..., Any], cache_sources: Sequence[Callable[..., Any]]) -> bool:
    """True when numba is there and the kernel ``compile_kernel(name, factory, cache_sources=...)`` compiles is
    already in the on-disk cache (it then loads in about a second instead of compiling)."""
    if numba_missing_reason():
        return False
    import numba

    directory = _cache_subdir((*cache_sources, factory), numba.__version__, create=False)
    return directory is not None and any(directory.rglob(f"*{name}*.nbi"))


def kernel_cache_location(factory: Callable[..., Any], cache_sources: Sequence[Callable[..., Any]]) -> Path | None:
    """The directory ``compile_kernel(..., cache_sources=...)`` keeps this kernel in (created), or None: no numba,
    or no place that can be written (it then compiles in every process)."""
    if numba_missing_reason():
        return None
    import numba

    return _cache_subdir((*cache_sources, factory), numba.__version__)


def compile_kernel(name: str, factory: Callable[..., Callable[..., Any]], parallel: bool = False,
                   cache_sources: Sequence[Callable[..., Any]] = (),
                   fastmath: bool | frozenset[str] = False) -> Callable[..., Any] | None:
    """``factory(njit, prange)`` compiled with numba (cached per process), or None without numba.

    The factory gets numba's ``njit`` (``njit(func, **options)``: to compile the plain step functions
    it closes over, options such as ``inline="always"`` passed on to numba) and ``prange`` (numba's
    parallel range, or ``range`` when ``parallel`` is False) and returns the plain-Python kernel,
    which is then compiled with ``njit(parallel=parallel, fastmath=fastmath)`` (numba's fastmath
    flags, for the kernel and the functions inlined into it). ``cache_sources``: every function the
    kernel runs (and the factory); given, the compiled code is also kept on disk (module docstring),
    keyed by the content of their files.
    """
    if name in _compiled:
        return _compiled[name]
    if numba_missing_reason():
        return None
    import numba

    if parallel and "NUMBA_THREADING_LAYER" not in os.environ:
        # GNU OpenMP, numba's default where present, aborts a process that forks after using it
        # (``motoekf tune`` extracts runs in a process pool): take a fork-safe layer instead
        numba.config.THREADING_LAYER = "forksafe"

    directory = _cache_subdir((*cache_sources, factory), numba.__version__) if cache_sources else None
    if directory is not None:
        numba.config.CACHE_DIR = str(directory)  # read when a cached function is first compiled
    unreadable = _discard_once(name, directory)

    def njit(func: Callable[..., Any], **options: Any) -> Callable[..., Any]:
        return _read_or_rebuild(numba.njit(cache=directory is not None, **options)(func), unreadable)

    flags = fastmath if isinstance(fastmath, bool) else set(fastmath)  # numba takes a bool or a set
    plain = factory(njit, numba.prange if parallel else range)
    kernel = numba.njit(cache=directory is not None, parallel=parallel, fastmath=flags)(plain)
    _compiled[name] = _read_or_rebuild(_stable_closure_key(kernel), unreadable)
    return _compiled[name]


def _discard_once(name: str, directory: Path | None) -> Callable[[BaseException], None]:
    """What to do when a function of kernel ``name`` cannot be read from the cache in ``directory``: at the
    first, delete the files there (every function of the kernel then compiles again, once) and say so."""
    done: list[bool] = []

    def discard(exc: BaseException) -> None:
        if done or directory is None:
            return
        done.append(True)
        for path in list(directory.rglob("*")):
            try:
                if path.is_file():
                    path.unlink()
            except OSError:
                pass  # another process's, or gone already: it is compiled again either way
        print(f"motoekf: the compiled {name} kernel's cache in {directory} could not be read "
              f"({type(exc).__name__}): discarded, compiling it again", file=sys.stderr, flush=True)

    return discard


def _stable_closure_key(dispatcher: Any) -> Any:
    """A numba dispatcher whose on-disk cache finds a kernel that closes over compiled functions again in the next
    process. numba keys a closure's cache entry by its cells pickled, and a pickled dispatcher carries a uuid new
    in every process: the replay kernel, closing over ``frame_step``, missed every time (each replay recompiled
    it, about 1 s, and added 0.3 MB to the cache). A compiled function in a cell counts by its name here (the
    cache directory is keyed by its source already, ``_cache_subdir``); other cells as numba pickles them."""
    cache = getattr(dispatcher, "_cache", None)
    closure = dispatcher.py_func.__closure__
    if not closure or not hasattr(cache, "_index_key"):  # (numba's internals moved: it behaves as numba does)
        return dispatcher
    from numba.core.serialize import dumps

    cells = [c.cell_contents for c in closure]
    names = [f"{f.py_func.__module__}.{f.py_func.__qualname__}" if hasattr(f, "py_func") else None for f in cells]
    cell_bytes = dumps(tuple(n if n is not None else c for n, c in zip(names, cells, strict=True)))
    code_hash = hashlib.sha256(dispatcher.py_func.__code__.co_code).hexdigest()
    cell_hash = hashlib.sha256(cell_bytes).hexdigest()
    cache._index_key = lambda sig, codegen: (sig, codegen.magic_tuple(), (code_hash, cell_hash))
    return dispatcher


def _read_or_rebuild(dispatcher: Any, unreadable: Callable[[BaseException], None]) -> Any:
    """A numba dispatcher whose on-disk cache, when it fails to load, counts as a miss (after ``unreadable``):
    numba then compiles and saves it afresh. (Its cache object's ``load_overload``; numba raises from there
    on a corrupt index or data file.)"""
    cache = getattr(dispatcher, "_cache", None)
    load = getattr(cache, "load_overload", None)
    if load is None:  # (numba's internals moved: it behaves as numba does; uncached ones have a NullCache)
        return dispatcher

    def load_overload(sig: Any, target_context: Any) -> Any:
        try:
            return load(sig, target_context)
        except Exception as exc:  # noqa: BLE001 - whatever a garbled file raises (pickle, EOF, value, type)
            unreadable(exc)
            return None

    cache.load_overload = load_overload
    return dispatcher


def jit_functions(njit: Callable[[Callable[..., Any]], Callable[..., Any]], funcs: Sequence[Callable[..., Any]]
                  ) -> dict[str, Callable[..., Any]]:
    """``njit``-compiled copies of plain functions that call one another through their modules' globals.

    Each copy runs the function's own code object with a copy of its module's globals, in which every
    name bound to one of ``funcs`` (under its own name or an alias, ``from m import f as g``) is bound
    to that function's compiled copy instead (numba cannot call a plain Python function from compiled
    code); the source and the modules are not touched. Returns the copies by ``module.name`` and, for
    names that only one of ``funcs`` has, by plain name too.
    """
    import types

    copies: dict[int, Callable[..., Any]] = {}
    namespaces = []
    for f in dict.fromkeys(funcs):
        namespace = dict(f.__globals__)
        copy = types.FunctionType(f.__code__, namespace, f.__name__, f.__defaults__, f.__closure__)
        copies[id(f)] = njit(copy)
        namespaces.append(namespace)
    for namespace in namespaces:  # before the first call, when numba resolves the globals
        for name, value in list(namespace.items()):
            if id(value) in copies and callable(value):
                namespace[name] = copies[id(value)]
    compiled: dict[str, Callable[..., Any]] = {}
    names = [f.__name__ for f in dict.fromkeys(funcs)]
    for f in dict.fromkeys(funcs):
        compiled[f"{f.__module__}.{f.__name__}"] = copies[id(f)]
        if names.count(f.__name__) == 1:
            compiled[f.__name__] = copies[id(f)]
    return compiled


def set_kernel_threads(n: int) -> int:
    """Threads for the parallel kernels (at most numba's maximum); returns the number set (1 without numba)."""
    if numba_missing_reason():
        return 1
    import numba

    n = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n
