"""Replay's batch path (bulk parse + vectorised decode) against the streaming path, the reference."""

from __future__ import annotations

import dataclasses
import io

import pytest

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import LogError, LogFormatError, LogStats, read_log
from motoekf.cli import main
from motoekf.config import REPO_ROOT, load_config
from motoekf.offline.batch_replay import run_log_batch, run_log_kernel
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.offline.replay import write_results
from motoekf.sim.ride_simulator import SCENARIOS, simulate, write_candump, write_candump_for_config
from odd_candump_lines import ODD_LINES


def streaming_results(pipeline, log, stats, ids, strict=False, channel=None):
    """The reference: read_log frame by frame into AttitudePipeline.process."""
    for t, arb, data, ext in read_log(log, stats, ids, strict, channel):
        r = pipeline.process(t, arb, data, ext)
        if r is not None:
            yield r


# the batch path in Python, and with the pipeline's step compiled (numba, the fast extra)
PATHS = [pytest.param(run_log_batch, id="python"), pytest.param(run_log_kernel, id="kernel", marks=pytest.mark.numba)]


def replay_both(config, log, strict: bool = False, channel: str | None = None, batch_path=run_log_batch):
    """(CSV, stats, decoder counters, pipeline counters, pipeline stats, resets, error, final state vectors, every
    result's repr): streaming, batch (``batch_path``: run_log_batch or run_log_kernel)."""
    if batch_path is run_log_kernel and numba_missing_reason():
        pytest.skip(numba_missing_reason())
    out = []
    for run in (streaming_results, batch_path):
        pipeline = AttitudePipeline(config)
        stats = LogStats()
        csv = io.StringIO()
        error = None
        results = []
        try:
            write_results((results.append(r) or r for r in run(pipeline, log, stats, frozenset(config.input_ids),
                                                                  strict, channel)), csv)
        except (LogFormatError, LogError) as exc:
            error = (type(exc).__name__, str(exc), getattr(exc, "exit_code", None))
        out.append((csv.getvalue(), dataclasses.asdict(stats), dataclasses.asdict(pipeline.decoder.counters),
                    pipeline.counters(), pipeline.stats.as_dict(), pipeline.resets, error,
                    [[repr(float(x)) for x in v] for v in pipeline.state_vectors],  # NaN == NaN, bit for bit
                    [repr(r) for r in results]))  # every field of every result, bit for bit (the CSV rounds)
    return out


@pytest.mark.parametrize("batch_path", PATHS)
@pytest.mark.parametrize("config_name", ["motoekf.yaml", "mm710_abs.yaml"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_batch_and_streaming_write_identical_csvs(tmp_path, scenario, config_name, batch_path):
    config = load_config(REPO_ROOT / "config" / config_name)
    ride = simulate(scenario, duration_s=20.0, seed=4)
    log = tmp_path / f"{scenario}.log"
    if config_name == "motoekf.yaml":
        write_candump(ride, log)
    else:
        write_candump_for_config(ride, log, config)
    streaming, batch = replay_both(config, log, batch_path=batch_path)
    assert streaming[0].count("\n") > 1900  # one row per 100 Hz cycle, header included
    assert batch == streaming


@pytest.mark.parametrize("batch_path", PATHS)
def test_malformed_and_odd_lines_are_counted_identically(tmp_path, batch_path):
    """Bad lines of every kind in a simulated log: the same rows, the same counts and reasons."""
    config = load_config(REPO_ROOT / "config" / "motoekf.yaml")
    log = tmp_path / "odd.log"
    write_candump(simulate("urban", duration_s=8.0, seed=2), log)
    lines = log.read_text().splitlines()
    for k, odd in enumerate(ODD_LINES):
        lines.insert(37 * k + 5, odd)
    lines.insert(400, "(1700000000.3) can0 101#0102")  # an input frame of the wrong length: decode error
    log.write_bytes(("\n".join(lines) + "\n").encode())
    streaming, batch = replay_both(config, log, batch_path=batch_path)
    assert batch == streaming
    assert streaming[1]["malformed"] >= 6 and streaming[2]["wrong_length"] >= 1
    strict_streaming, strict_batch = replay_both(config, log, strict=True, batch_path=batch_path)
    assert strict_streaming[6] and strict_batch == strict_streaming


def test_replay_command_takes_the_batch_path_for_candump(tmp_path, monkeypatch):
    """`motoekf replay` on a .log file goes through the batch path and writes the streaming path's CSV."""
    import motoekf.offline.replay as replay

    log = tmp_path / "c.log"
    write_candump(simulate("circuit", duration_s=6.0, seed=8), log)
    calls = []
    real = replay.run_log_batch
    monkeypatch.setattr(replay, "run_log_batch", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert main(["replay", str(log), "--out", str(tmp_path / "batch.csv")]) == 0
    assert calls == [1]
    config = load_config(REPO_ROOT / "config" / "motoekf.yaml")
    csv = io.StringIO()
    csv.write(replay.CSV_HEADER + "\n")
    for r in streaming_results(AttitudePipeline(config), log, None, frozenset(config.input_ids)):
        csv.write(replay.format_row(r))
    assert (tmp_path / "batch.csv").read_text() == csv.getvalue()


@pytest.mark.parametrize("batch_path", PATHS)
def test_interfaces_bad_timestamps_and_plain_candump(tmp_path, batch_path):
    """Several interfaces (refused without --channel, one kept with it), absurd timestamps (BadTimestamps),
    plain candump output and direction fields: the batch path behaves as the streaming one."""
    config = load_config(REPO_ROOT / "config" / "motoekf.yaml")
    log = tmp_path / "multi.log"
    write_candump(simulate("urban", duration_s=6.0, seed=3), log)
    lines = log.read_text().splitlines()
    extra = {50: lines[50].replace("can0", "can1"), 90: "(99999999999.000000) can0 100#0000000000000000",
             120: lines[120] + " R", 130: " (1700000000.300000)  can0  101   [8]  00 01 02 03 04 05 06 07",
             140: "(1700000000.400000) can0 101#R"}
    for pos in sorted(extra, reverse=True):
        lines.insert(pos, extra[pos])
    log.write_text("\n".join(lines) + "\n")
    for channel in (None, "can0", "can1", "can9"):
        streaming, batch = replay_both(config, log, channel=channel, batch_path=batch_path)
        assert batch == streaming, channel
    assert replay_both(config, log, batch_path=batch_path)[0][6][0] == "LogError"  # several interfaces, no choice
    single = tmp_path / "single.log"
    single.write_text("\n".join(x for x in lines if " can1 " not in x) + "\n")
    streaming, batch = replay_both(config, single, batch_path=batch_path)
    assert batch == streaming and streaming[6] is None and streaming[4]["bad_timestamps"] == 1
    none = tmp_path / "nots.log"
    none.write_text("  can0  100   [8]  00 01 02 03 04 05 06 07\n" + "\n".join(lines[:50]) + "\n")
    streaming, batch = replay_both(config, none, batch_path=batch_path)
    assert batch == streaming and streaming[6][0] == "LogError"


@pytest.mark.parametrize("with_truth", [True, False])
def test_tuning_samples_are_the_same_on_both_paths(tmp_path, monkeypatch, with_truth):
    """`motoekf tune` extracts its samples (and the telemeter reference) through the batch path: the same arrays."""
    import numpy as np

    import motoekf.offline.batch_replay as batch_replay
    from motoekf.offline.tuning import RunSpec, extract_run
    from motoekf.sim.ride_simulator import write_truth_csv

    ride = simulate("banked", duration_s=12.0, seed=5)
    log, truth = tmp_path / "b.log", tmp_path / "b.truth.csv"
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    spec = RunSpec(log, truth if with_truth else None)
    batch = extract_run(spec)
    monkeypatch.setattr(batch_replay, "batch_readable", lambda path: False)
    streaming = extract_run(spec)
    for name, value in vars(streaming).items():
        other = getattr(batch, name)
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, other, equal_nan=value.dtype.kind == "f"), name
        else:
            assert value == other, name
    assert batch.n > 1000 and (batch.reference == "truth") == with_truth


@pytest.mark.parametrize("batch_path", PATHS)
@pytest.mark.parametrize("config_name", ["motoekf.yaml", "mm710_abs.yaml"])
def test_faults_ride_at_full_length(tmp_path, config_name, batch_path):
    """The faults scenario at its full length (every fault: frozen IMU, spikes, lost frames, receive-time
    jitter, encoder resets, lost wheels): the same CSV and counters on both paths."""
    config = load_config(REPO_ROOT / "config" / config_name)
    ride = simulate("faults", seed=6)
    log = tmp_path / "faults.log"
    if config_name == "motoekf.yaml":
        write_candump(ride, log)
    else:
        write_candump_for_config(ride, log, config)
    streaming, batch = replay_both(config, log, batch_path=batch_path)
    assert batch == streaming and streaming[0].count("\n") > 20000


def test_engine_numba_without_numba_is_one_line_exit_69(tmp_path, monkeypatch, capsys):
    """``--engine numba`` where numba cannot be imported: refused with one line (exit 69); auto takes Python."""
    import motoekf.offline.batch_replay as batch_replay

    log = tmp_path / "c.log"
    write_candump(simulate("urban", duration_s=4.0, seed=2), log)
    monkeypatch.setattr(batch_replay, "numba_missing_reason", lambda: "numba is not installed (test)")
    monkeypatch.setattr(batch_replay, "KERNEL_MIN_BYTES_COLD", 0)  # large enough, if the kernel could run
    assert batch_replay.choose_engine(log, "auto") == ("python", "")
    assert main(["replay", str(log), "--out", str(tmp_path / "p.csv"), "--engine", "numba"]) == 69
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--engine numba: numba is not installed (test)" in err[0], err
    assert main(["replay", "-", "--out", str(tmp_path / "q.csv"), "--engine", "numba"]) == 64  # stdin: frame by frame


@pytest.mark.numba
def test_replay_engines_write_the_same_csv(tmp_path, monkeypatch):
    """`motoekf replay --engine numba|python|auto`: the same CSV. auto takes Python for a small log while the
    kernel is not in the cache, and the kernel once a run in another process has put it there."""
    import subprocess
    import sys

    import motoekf.offline.batch_replay as batch_replay
    import motoekf.offline.replay as replay

    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    log = tmp_path / "c.log"
    write_candump(simulate("circuit", duration_s=30.0, seed=8), log)
    assert log.stat().st_size < batch_replay.KERNEL_MIN_BYTES_CACHED  # small: auto compiles nothing for it
    taken = []
    for name in ("run_log_batch", "run_log_kernel"):
        real = getattr(replay, name)
        monkeypatch.setattr(replay, name, lambda *a, _r=real, _n=name, **k: taken.append(_n) or _r(*a, **k))
    csv = {}
    for engine in ("python", "numba", "auto"):
        out = tmp_path / f"{engine}.csv"
        assert main(["replay", str(log), "--out", str(out), "--engine", engine]) == 0
        csv[engine] = out.read_text()
    assert csv["python"] == csv["numba"] == csv["auto"] and csv["python"].count("\n") > 2900
    assert taken == ["run_log_batch", "run_log_kernel", "run_log_batch"]
    # a fresh process compiles the kernel into an empty cache directory; then auto takes it for a log of
    # KERNEL_MIN_BYTES_CACHED (lowered here to this log's size)
    cache = tmp_path / "cache"
    monkeypatch.setenv("MOTOEKF_CACHE_DIR", str(cache))
    monkeypatch.setattr(batch_replay, "KERNEL_MIN_BYTES_CACHED", log.stat().st_size)
    monkeypatch.setattr(batch_replay, "_built", [])  # as in a new process (here it runs already: auto took it)
    assert batch_replay.choose_engine(log) == ("python", "")
    out = tmp_path / "fresh.csv"
    subprocess.run([sys.executable, "-m", "motoekf", "replay", str(log), "--out", str(out), "--engine", "numba"],
                   check=True, capture_output=True)
    assert out.read_text() == csv["python"]
    assert any(cache.rglob("*.nbi"))
    assert batch_replay.choose_engine(log) == ("numba", "")


@pytest.mark.parametrize("batch_path", PATHS)
@pytest.mark.parametrize("config_name", ["motoekf.yaml", "mm710_abs.yaml"])
def test_host_clock_stepped_back_mid_ride(tmp_path, config_name, batch_path):
    """The host clock stepped back 5 s (twice) in a faults ride: the pipeline restarts (and with it the E2E
    checks' history) at the same frames on every path; the same CSV, counters and state."""
    import re

    config = load_config(REPO_ROOT / "config" / config_name)
    ride = simulate("faults", duration_s=60.0, seed=3)
    log, stepped = tmp_path / "f.log", tmp_path / "s.log"
    if config_name == "motoekf.yaml":
        write_candump(ride, log)
    else:
        write_candump_for_config(ride, log, config)
    lines = log.read_text().splitlines()
    out = []
    for i, line in enumerate(lines):
        m = re.match(r"\((\d+\.\d+)\)(.*)", line)
        back = 5.0 * (i >= len(lines) // 3) + 5.0 * (i >= 2 * len(lines) // 3)
        out.append(f"({float(m.group(1)) - back:.6f}){m.group(2)}")
    stepped.write_text("\n".join(out) + "\n")
    streaming, batch = replay_both(config, stepped, batch_path=batch_path)
    assert streaming[4]["clock_steps"] == 2 and streaming[0].count("\n") > 5000
    assert batch == streaming


@pytest.mark.numba
def test_a_kernel_that_fails_to_build_is_one_line(tmp_path, monkeypatch, capsys):
    """numba failing to compile the kernel: ``--engine numba`` exits 70 with one line (after the one saying it
    compiles), auto replays in Python and says so in one line; never a traceback."""
    import motoekf.offline.batch_replay as batch_replay

    if numba_missing_reason():
        pytest.skip(numba_missing_reason())

    def broken_factory(njit, prange):
        def replay_block(*args):  # pragma: no cover - compiled (and failing to)
            return undefined_name  # noqa: F821 - numba refuses an untyped global

        return replay_block

    monkeypatch.setattr(batch_replay, "_kernel_factory", broken_factory)
    monkeypatch.setattr(batch_replay, "replay_kernel",
                        lambda: batch_replay.compile_kernel("broken_replay_block", broken_factory))
    monkeypatch.setattr(batch_replay, "_built", [])
    monkeypatch.setattr(batch_replay, "KERNEL_MIN_BYTES_CACHED", 0)
    monkeypatch.setattr(batch_replay, "KERNEL_MIN_BYTES_COLD", 0)
    monkeypatch.setenv("MOTOEKF_CACHE_DIR", str(tmp_path / "cache"))
    log = tmp_path / "c.log"
    write_candump(simulate("urban", duration_s=4.0, seed=2), log)
    assert main(["replay", str(log), "--out", str(tmp_path / "n.csv"), "--engine", "numba"]) == 70
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("motoekf: compiling the replay kernel once"), err
    assert "failed to build" in err[1] and "TypingError" in err[1], err
    assert main(["replay", str(log), "--out", str(tmp_path / "a.csv")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("replayed in Python"), err
    assert (tmp_path / "a.csv").read_text().count("\n") > 300
