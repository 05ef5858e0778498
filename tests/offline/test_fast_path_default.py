"""The compiled replay kernel by default (offline/batch_replay.py ``auto_takes_kernel``, ``motoekf warm``).

With numba installed and an empty cache, the first ``motoekf replay`` of a log of KERNEL_MIN_BYTES_COLD
compiles the kernel, says so in one line, and writes the same CSV as the Python engine; later replays
load it quietly. ``motoekf warm`` compiles or loads it, one line; without numba it says so, exit 69.
Each command runs in its own process with MOTOEKF_CACHE_DIR in a temporary folder, as a user's would.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from motoekf.cli import main
from motoekf.offline import batch_replay
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.sim.ride_simulator import simulate, write_candump

COMPILING = "motoekf: compiling the replay kernel once for this version"


def motoekf(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "motoekf", *args], capture_output=True, text=True, env=env,
                          timeout=600)


@pytest.fixture
def cache_env(tmp_path):
    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    return {**os.environ, "MOTOEKF_CACHE_DIR": str(tmp_path / "cache")}


def kernel_files(tmp_path) -> list:
    return sorted(p for p in (tmp_path / "cache").rglob("*") if p.suffix in (".nbi", ".nbc"))


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    """A ride just above KERNEL_MIN_BYTES_COLD, and its CSV from the Python engine."""
    directory = tmp_path_factory.mktemp("long")
    log = directory / "ride.log"
    write_candump(simulate("circuit", duration_s=270.0, seed=4), log)
    assert batch_replay.KERNEL_MIN_BYTES_COLD <= log.stat().st_size < 1.2 * batch_replay.KERNEL_MIN_BYTES_COLD
    assert main(["replay", str(log), "--out", str(directory / "python.csv"), "--engine", "python"]) == 0
    return log, (directory / "python.csv").read_text()


@pytest.mark.numba
@pytest.mark.slow
def test_the_first_long_replay_compiles_the_kernel_once_and_later_ones_load_it(tmp_path, cache_env, long_log):
    log, python_csv = long_log
    out = tmp_path / "auto.csv"
    first = motoekf("replay", str(log), "--out", str(out), env=cache_env)
    assert first.returncode == 0, first.stderr
    lines = first.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(COMPILING) and str(tmp_path / "cache") in lines[0], lines
    assert out.read_text() == python_csv
    files = kernel_files(tmp_path)
    assert any(p.name.startswith("batch_replay.") and p.suffix == ".nbi" for p in files), files
    warm = motoekf("warm", env=cache_env)  # in the cache now: loaded, one line
    assert warm.returncode == 0 and warm.stderr == "", warm.stderr
    assert len(warm.stdout.splitlines()) == 1 and warm.stdout.startswith("motoekf warm: loaded the replay kernel from")
    again = motoekf("replay", str(log), "--out", str(out), env=cache_env)
    assert again.returncode == 0 and again.stderr == "", again.stderr
    assert out.read_text() == python_csv
    assert kernel_files(tmp_path) == files  # loaded, nothing compiled or written again


@pytest.mark.numba
@pytest.mark.slow
def test_warm_compiles_the_kernel_into_an_empty_cache(tmp_path, cache_env, long_log):
    warm = motoekf("warm", env=cache_env)
    assert warm.returncode == 0 and warm.stderr == "", warm.stderr
    assert len(warm.stdout.splitlines()) == 1 and warm.stdout.startswith("motoekf warm: compiled the replay kernel in")
    assert str(tmp_path / "cache") in warm.stdout
    log, python_csv = long_log
    out = tmp_path / "auto.csv"
    replay = motoekf("replay", str(log), "--out", str(out), env=cache_env)
    assert replay.returncode == 0 and replay.stderr == "", replay.stderr  # nothing left to compile
    assert out.read_text() == python_csv


def test_auto_takes_the_kernel_from_its_size_thresholds(monkeypatch):
    """Below KERNEL_MIN_BYTES_CACHED the kernel does not pay even loaded from the cache: auto takes Python,
    whatever the cache holds; below KERNEL_MIN_BYTES_COLD it compiles nothing, nor below
    KERNEL_MIN_BYTES_UNCACHED where it could not be kept."""
    monkeypatch.setattr(batch_replay, "kernel_ready", lambda: True)
    assert not batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_CACHED - 1)
    assert batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_CACHED)
    monkeypatch.setattr(batch_replay, "kernel_ready", lambda: False)
    monkeypatch.setattr(batch_replay, "replay_kernel_cache_location", lambda: Path("/cache"))
    assert not batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_COLD - 1)
    assert batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_COLD)
    # nowhere to keep it: every process would compile it, so only a log whose own replay pays for that
    monkeypatch.setattr(batch_replay, "replay_kernel_cache_location", lambda: None)
    assert not batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_UNCACHED - 1)
    assert batch_replay.auto_takes_kernel(batch_replay.KERNEL_MIN_BYTES_UNCACHED)


def without_numba(tmp_path) -> dict[str, str]:
    """An environment in which ``import numba`` fails, as where the fast extra is not installed."""
    hidden = tmp_path / "no_numba"
    (hidden / "numba").mkdir(parents=True)
    (hidden / "numba" / "__init__.py").write_text('raise ImportError("No module named \'numba\' (hidden by a test)")\n')
    path = os.pathsep.join(p for p in (str(hidden), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "MOTOEKF_CACHE_DIR": str(tmp_path / "cache")}


def test_warm_without_numba_is_one_line_exit_69(tmp_path, long_log):
    env = without_numba(tmp_path)
    warm = motoekf("warm", env=env)
    assert warm.returncode == 69 and warm.stdout == "", (warm.stdout, warm.stderr)
    lines = warm.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("motoekf warm: numba is not installed"), lines
    assert "motoekf[fast]" in lines[0]
    log, python_csv = long_log  # and replay takes Python, quietly
    out = tmp_path / "auto.csv"
    replay = motoekf("replay", str(log), "--out", str(out), env=env)
    assert replay.returncode == 0 and replay.stderr == "", replay.stderr
    assert out.read_text() == python_csv
    assert not (tmp_path / "cache").exists()


def test_jobs_build_the_kernel_once_before_forking_the_workers(tmp_path, monkeypatch):
    """``replay --jobs N`` asks for the kernel in the parent, for its largest log, so that the workers forked
    from it do not each compile it; not with ``--engine python``."""
    import motoekf.offline.replay_command as replay

    asked = []
    monkeypatch.setattr(replay, "choose_engine", lambda log, engine: asked.append((log, engine)) or ("python", ""))
    logs = []
    for seconds in (2.0, 6.0, 4.0):
        logs.append(str(tmp_path / f"r{seconds:g}.log"))
        write_candump(simulate("urban", duration_s=seconds, seed=1), logs[-1])
    replay._kernel_before_workers([*logs, str(tmp_path / "missing.log")], "auto")
    assert asked == [(logs[1], "auto")]
    replay._kernel_before_workers(logs, "python")
    assert asked == [(logs[1], "auto")]
