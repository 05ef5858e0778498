"""A corrupt on-disk kernel cache is discarded and the kernel rebuilt once (offline/jit_compiler.py).

Garbage in the ``.nbi``/``.nbc`` files of numba's cache for the replay kernel made every later
``replay --engine numba`` fail (exit 70, a header-only CSV), for good. Here a small kernel goes through
the same ``compile_kernel(..., cache_sources=...)`` as the replay kernel, each run in a fresh process
(as every replay is) with MOTOEKF_CACHE_DIR in a temporary folder.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from motoekf.offline.jit_compiler import numba_missing_reason

pytestmark = pytest.mark.numba

KERNEL_MODULE = textwrap.dedent('''
    """A kernel that calls a compiled helper, as the replay kernel calls the pipeline step."""
    import numpy as np

    from motoekf.offline.jit_compiler import compile_kernel


    def double(x):
        return 2.0 * x


    def factory(njit, prange):
        twice = njit(double)

        def tiny_sum(a):
            s = 0.0
            for i in range(a.shape[0]):
                s += twice(a[i])
            return s

        return tiny_sum


    if __name__ == "__main__":
        import sys

        kernel = compile_kernel("tiny_sum", factory, cache_sources=(double,))
        print(kernel(np.arange(4.0)))
        if sys.argv[1:] == ["--hits"]:  # how often the kernel itself came from the cache
            print(sum(kernel.stats.cache_hits.values()))
''')


@pytest.fixture
def run_kernel(tmp_path):
    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    (tmp_path / "tiny_kernel.py").write_text(KERNEL_MODULE)
    env = {**os.environ, "MOTOEKF_CACHE_DIR": str(tmp_path / "cache")}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(tmp_path / "tiny_kernel.py"), *args], capture_output=True,
                              text=True, env=env, timeout=300)

    return run


def cache_files(tmp_path):
    return sorted(p for p in (tmp_path / "cache").rglob("*") if p.suffix in (".nbi", ".nbc"))


def test_a_corrupt_cache_is_discarded_and_rebuilt_once(tmp_path, run_kernel):
    first = run_kernel()
    assert first.returncode == 0 and first.stdout.strip() == "12.0" and first.stderr == "", first.stderr
    files = cache_files(tmp_path)
    assert {p.suffix for p in files} == {".nbi", ".nbc"}
    for path in files:
        path.write_bytes(b"\x80\x04garbage, not a pickle" * 10)
    second = run_kernel()
    assert second.returncode == 0 and second.stdout.strip() == "12.0", second.stderr
    lines = second.stderr.splitlines()
    assert len(lines) == 1 and "cache" in lines[0] and "tiny_sum" in lines[0] and "discarded" in lines[0], lines
    third = run_kernel()  # rebuilt into the cache: loads from it again, quietly
    assert third.returncode == 0 and third.stdout.strip() == "12.0" and third.stderr == "", third.stderr
    assert {p.suffix for p in cache_files(tmp_path)} == {".nbi", ".nbc"}


def test_a_truncated_cache_file_is_discarded_too(tmp_path, run_kernel):
    assert run_kernel().returncode == 0
    for path in cache_files(tmp_path):
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    again = run_kernel()
    assert again.returncode == 0 and again.stdout.strip() == "12.0", again.stderr
    assert len(again.stderr.splitlines()) <= 1  # (a truncated index may read as a stale one: no line then)


def test_a_kernel_closing_over_a_compiled_function_loads_from_the_cache(tmp_path, run_kernel):
    """The kernel closes over a compiled helper, as the replay kernel over ``frame_step``: numba keys a closure's
    cache entry by its cells pickled, and a compiled function pickles with a uuid new in every process, so each
    process compiled the kernel again (about 1 s for replay's) and added an entry to the cache."""
    first = run_kernel("--hits")
    assert first.returncode == 0 and first.stdout.split() == ["12.0", "0"], (first.stdout, first.stderr)
    files = cache_files(tmp_path)
    second = run_kernel("--hits")
    assert second.returncode == 0 and second.stdout.split() == ["12.0", "1"], (second.stdout, second.stderr)
    assert cache_files(tmp_path) == files  # nothing new written
