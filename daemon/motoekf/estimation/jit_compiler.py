"""numba, when it is installed (the ``motoekf[fast]`` extra), for the offline kernels only.

Nothing imports numba until an offline kernel is first asked for (``compile_kernel``); the
live service never asks. Kernels are compiled once per process with numba's on-disk cache
off (``cache=False``): the systemd unit's file system is read-only, and the first compile of
the bank kernel takes about a second (bench/bench_tune.py prints it), small against any tuning.
Without numba, ``compile_kernel`` returns None and callers run the same source as Python.

Why numba (measured on the 2-core development machine under load, bank kernel at M = 400, one
thread, per member-step, scalar AttitudeEKF loop in the same run = 1x):

| compiler              | installed            | import  | compile            | speed        | same source |
| numba 0.68 + llvmlite | 212 MB               | 0.15 s  | 2-4.5 s at run     | 75 ns, 38x   | yes         |
| mypyc (mypy 2.4)      | 68 MB at build, .so  | 1 ms    | 37 s, C compiler   | 215 ns, 13x  | yes, typed  |
| Cython 3.3, plain .py | 17 MB at build, .so  | 1 ms    | 66 s, C compiler   | 3.4 us, 0.8x | yes         |
| numpy (the old bank)  | 0 (a dependency)     | -       | -                  | 310 ns, 9x   | no: rewrite |
| plain Python          | 0                    | -       | -                  | 1-2x         | yes         |

Cython is fast only with C types (a second dialect of the step); mypyc and Cython need a C
compiler wherever the package is installed (or a wheel per platform); numba ships wheels.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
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


def compile_kernel(name: str, factory: Callable[..., Callable[..., Any]], parallel: bool = False
                   ) -> Callable[..., Any] | None:
    """``factory(njit, prange)`` compiled with numba (cached per process), or None without numba.

    The factory gets numba's ``njit`` (to compile the plain step functions it closes over) and
    ``prange`` (numba's parallel range, or ``range`` when ``parallel`` is False) and returns the
    plain-Python kernel, which is then compiled with ``njit(parallel=parallel)``.
    """
    if name in _compiled:
        return _compiled[name]
    if numba_missing_reason():
        return None
    import os

    import numba

    if parallel and "NUMBA_THREADING_LAYER" not in os.environ:
        # GNU OpenMP, numba's default where present, aborts a process that forks after using it
        # (``motoekf tune`` extracts runs in a process pool): take a fork-safe layer instead
        numba.config.THREADING_LAYER = "forksafe"

    def njit(func: Callable[..., Any]) -> Callable[..., Any]:
        return numba.njit(cache=False)(func)

    kernel = numba.njit(cache=False, parallel=parallel)(factory(njit, numba.prange if parallel else range))
    _compiled[name] = kernel
    return kernel


def jit_functions(njit: Callable[[Callable[..., Any]], Callable[..., Any]], funcs: Sequence[Callable[..., Any]]
                  ) -> dict[str, Callable[..., Any]]:
    """``njit``-compiled copies of plain functions that call one another by their global names.

    Each copy runs the function's own code object with its module's globals, in which the names of
    all ``funcs`` are bound to their compiled copies (numba cannot call a plain Python function from
    compiled code); the source and the module are not touched. Names must be unique within ``funcs``.
    """
    import types

    compiled: dict[str, Callable[..., Any]] = {}
    namespaces = []
    for f in funcs:
        namespace = dict(f.__globals__)
        copy = types.FunctionType(f.__code__, namespace, f.__name__, f.__defaults__, f.__closure__)
        compiled[f.__name__] = njit(copy)
        namespaces.append(namespace)
    for namespace in namespaces:  # before the first call, when numba resolves the globals
        namespace.update(compiled)
    return compiled


def set_kernel_threads(n: int) -> int:
    """Threads for the parallel kernels (at most numba's maximum); returns the number set (1 without numba)."""
    if numba_missing_reason():
        return 1
    import numba

    n = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n
