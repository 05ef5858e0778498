"""Every log a logger writes replays to the same results as the candump original; bad logs are one line.

The logs are written by python-can's own writers from a simulated ride (``motoekf simulate``).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
import tracemalloc
from datetime import datetime
from pathlib import Path

import can
import numpy as np
import pytest

from motoekf.bus.can_log import LogError, LogStats, read_log
from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline.accuracy import load_csv_columns
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

HAS_ASAMMDF = importlib.util.find_spec("asammdf") is not None
needs_asammdf = pytest.mark.skipif(not HAS_ASAMMDF, reason="asammdf is not installed (pip install motoekf[mf4])")


@pytest.fixture(scope="module")
def ride(tmp_path_factory):
    """A 12 s simulated ride: candump original, truth, and the original's replay."""
    root = tmp_path_factory.mktemp("formats")
    log, truth, est = root / "ride.log", root / "ride.truth.csv", root / "ride.csv"
    r = simulate("circuit", duration_s=12.0, seed=5)
    write_candump(r, log)
    write_truth_csv(r, truth)
    assert main(["replay", str(log), "--out", str(est)]) == 0
    return root, log, truth, est


def convert(src, dst, **kwargs):
    with can.LogReader(str(src)) as reader, can.Logger(str(dst), **kwargs) as writer:
        for msg in reader:
            writer.on_message_received(msg)
        queue = getattr(writer, "buffer", None)  # SqliteWriter: drops what is queued at stop()
        while queue is not None and not queue.empty():
            time.sleep(0.01)


def plain_candump(src, dst, absolute_dates=False):
    """candump -ta (or -tA) output of the same frames: ' (TS)  can0  100   [8]  11 22 ...'."""
    with open(src) as f, open(dst, "w") as out:
        for line in f:
            ts, ch, frame = line.split()
            ident, data = frame.split("#")
            stamp = ts if not absolute_dates else f"({datetime.fromtimestamp(float(ts[1:-1])):%Y-%m-%d %H:%M:%S.%f})"
            out.write(f" {stamp}  {ch}  {ident}   [{len(data) // 2}]  "
                      f"{' '.join(data[i:i + 2] for i in range(0, len(data), 2))}\n")


def assert_same_estimates(csv_a, csv_b, t_atol=1e-6):
    a, b = load_csv_columns(csv_a, ("t",)), load_csv_columns(csv_b, ("t",))
    assert a["t"].size == b["t"].size > 1000
    np.testing.assert_allclose(a["t"], b["t"], atol=t_atol, rtol=0)  # absolute times, not from 0
    for col in ("roll_deg", "pitch_deg", "speed_mps", "baseline_roll_deg"):
        np.testing.assert_allclose(a[col], b[col], atol=1e-3, err_msg=col)
    np.testing.assert_array_equal(a["status"], b["status"])


# (suffix, how to write it, time tolerance): ASC keeps the start to the ms (python-can's writer
# truncates the header's date), BLF to the ns, TRC to the us
FORMATS = {
    "python-can .log (R/T)": (".log", convert, 1e-6),
    "candump -ta": (".txt", plain_candump, 1e-6),
    "candump -tA": (".txt", lambda s, d: plain_candump(s, d, absolute_dates=True), 1e-6),
    "asc": (".asc", convert, 1e-3),
    "blf": (".blf", convert, 1e-6),
    "trc": (".trc", convert, 1e-6),
    "csv": (".csv", convert, 1e-6),
    "db": (".db", convert, 1e-6),
    "mf4": (".mf4", convert, 1e-6),
}


@pytest.mark.parametrize("kind", sorted(FORMATS))
def test_each_log_kind_replays_like_the_candump_original(ride, kind, tmp_path, capsys):
    if kind == "mf4" and not HAS_ASAMMDF:
        pytest.skip("asammdf is not installed (pip install motoekf[mf4])")
    root, log, truth, est = ride
    suffix, write, t_atol = FORMATS[kind]
    other = tmp_path / f"ride{suffix}"
    write(log, other)
    out = tmp_path / "o.csv"
    assert main(["replay", str(other), "--out", str(out), "--truth", str(truth)]) == 0, capsys.readouterr().err
    table = capsys.readouterr().out
    assert_same_estimates(out, est, t_atol)
    assert main(["replay", str(log), "--out", str(tmp_path / "ref.csv"), "--truth", str(truth)]) == 0
    # the same truth samples matched: absolute times (a relative .asc matched none)
    assert table.splitlines()[-1] == capsys.readouterr().out.splitlines()[-1]


def test_mf4_without_asammdf_is_one_line_exit_69(ride, tmp_path, capsys, monkeypatch):
    root, log, _, _ = ride
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "asammdf" else real(name, *a))
    (tmp_path / "x.mf4").write_bytes(b"MDF     4.10")
    assert main(["replay", str(tmp_path / "x.mf4"), "--out", str(tmp_path / "o.csv")]) == 69
    assert capsys.readouterr().err.strip().splitlines() == [
        f"motoekf: {tmp_path / 'x.mf4'}: reading MF4 needs asammdf: install motoekf[mf4]"]
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv"), "--frames-out", str(tmp_path / "f.mf4")]) == 69
    assert "install motoekf[mf4]" in capsys.readouterr().err


def test_multi_interface_log_needs_a_channel(ride, tmp_path, capsys):
    root, log, _, est = ride
    multi = tmp_path / "multi.log"
    with open(log) as f, open(multi, "w") as out:
        for i, line in enumerate(f):
            out.write(line)
            if i % 3 == 0:  # another bus, with frames on our IDs too
                ts = line.split()[0]
                out.write(f"{ts} can1 101#0000000000000000\n{ts} vcan9 7FF#00\n")
    assert main(["replay", str(multi), "--out", str(tmp_path / "m.csv")]) == 64
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"motoekf: {multi}: frames from several interfaces (can0, can1, vcan9): choose one with --channel"]
    assert main(["replay", str(multi), "--out", str(tmp_path / "m.csv"), "--channel", "can0"]) == 0
    assert (tmp_path / "m.csv").read_bytes() == est.read_bytes()
    assert main(["replay", str(multi), "--out", str(tmp_path / "m.csv"), "--channel", "can3"]) == 64
    assert "no frame on interface 'can3'; the log has can0, can1, vcan9" in capsys.readouterr().err
    # a single-interface log needs no --channel, and takes its own name
    stats = LogStats()
    assert sum(1 for _ in read_log(log, stats, channel="can0")) == stats.frames > 0
    assert stats.channels == {"can0": stats.frames}


def test_stdin_and_stdout(ride, tmp_path):
    root, log, _, est = ride
    with open(log, "rb") as stdin:
        r = subprocess.run([sys.executable, "-m", "motoekf", "replay", "-", "--out", "-"], stdin=stdin,
                           capture_output=True, check=True)
    assert r.stdout == est.read_bytes()
    assert b"<stdin>:" in r.stderr and b"estimator steps -> <stdout>" in r.stderr
    assert not (tmp_path / "-").exists()


def test_no_estimator_step_is_exit_65_saying_why(tmp_path, capsys):
    log = tmp_path / "other.log"
    log.write_text("".join(f"({1.0 + i * 0.01:.6f}) can0 {0x200 + i % 3:03X}#0011\n" for i in range(300)))
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv")]) == 65
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"motoekf: {log}: no estimator step: expected frames on 0x100, 0x101, 0x110, 0x111 "
                   "(trigger 0x101) on can0; the log has 0x200 (100), 0x201 (100), 0x202 (100)"]
    log.write_text("  can0  101   [8]  00 11 22 33 44 55 66 77\n")  # plain candump without -t
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv")]) == 65
    assert "record with candump -L (or candump -ta)" in capsys.readouterr().err


def test_a_long_line_is_skipped_in_bounded_memory(ride, tmp_path):
    """A garbage line shorter than the no-newline limit (1 MiB) is counted and skipped without being held;
    a longer run without a line break ends the read (not a text log: /dev/zero read for ever)."""
    from motoekf.bus.can_log import MAX_RUN_WITHOUT_NEWLINE, LogError

    root, log, _, _ = ride
    long_log = tmp_path / "long.log"
    lines = log.read_bytes().splitlines(keepends=True)
    n1, n2 = 900 << 10, 600 << 10
    assert max(n1, n2) < MAX_RUN_WITHOUT_NEWLINE
    with open(long_log, "wb") as f:
        f.writelines(lines[:500])
        f.write(b"x" * n1 + b"\n")  # 900 KiB of garbage on one line
        f.writelines(lines[500:])
        f.write(b"y" * n2)  # and 600 KiB with no newline at the end
    stats = LogStats()
    tracemalloc.start()
    frames = sum(1 for _ in read_log(long_log, stats))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert frames == len(lines)
    assert stats.malformed == 2
    assert stats.first_errors[0] == f"{long_log}:501: line of {n1} characters: not a CAN frame"
    assert stats.first_errors[1] == f"{long_log}:{len(lines) + 2}: line of {n2} characters: not a CAN frame"
    # measured 1.35 MB (a 256 KiB chunk, its text and its lines); holding the line would take 2 MB+
    assert peak < 3 << 20, peak
    endless = tmp_path / "endless.log"
    endless.write_bytes(b"".join(lines[:100]) + b"z" * (8 << 20))
    with pytest.raises(LogError, match="without a line break"):
        sum(1 for _ in read_log(endless, LogStats()))


def corrupt(path, every=997):
    data = bytearray(path.read_bytes())
    for i in range(64, len(data), every):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("suffix", [".blf", ".db", ".mf4"])
def test_corrupt_binary_logs_are_one_line_naming_the_file(ride, suffix, tmp_path, capsys):
    if suffix == ".mf4" and not HAS_ASAMMDF:
        pytest.skip("asammdf is not installed (pip install motoekf[mf4])")
    root, log, _, _ = ride
    bad = tmp_path / f"bad{suffix}"
    convert(log, bad)
    corrupt(bad)
    assert main(["replay", str(bad), "--out", str(tmp_path / "o.csv")]) == 65
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"motoekf: {bad}") and "Traceback" not in err[0], err
    assert "corrupt" in err[0] or "not a readable" in err[0]


def test_corrupt_asc_line_is_counted_with_its_line_and_the_rest_replayed(ride, tmp_path, capsys):
    root, log, _, est = ride
    asc = tmp_path / "ride.asc"
    convert(log, asc)
    lines = asc.read_text().splitlines()
    assert " 110 " in lines[300]
    lines[300] = lines[300].replace(lines[300].split()[-1], "ZZ")  # a bad data byte on a wheel frame
    asc.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.csv"
    assert main(["replay", str(asc), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"skipped 1 malformed line(s); first: {asc}:301: ValueError" in err
    a, b = load_csv_columns(out, ("t",)), load_csv_columns(est, ("t",))
    assert a["t"].size == b["t"].size  # everything around it replayed
    assert main(["replay", str(asc), "--out", str(out), "--strict"]) == 65
    assert f"{asc}:301" in capsys.readouterr().err


def test_garbage_trc_is_refused_with_its_bad_lines_counted(tmp_path, capsys):
    rng = np.random.default_rng(1)
    bad = tmp_path / "noise.trc"
    bad.write_text("\n".join("".join(chr(c) for c in rng.integers(33, 127, 40)) for _ in range(1001)) + "\n")
    assert main(["replay", str(bad), "--out", str(tmp_path / "o.csv")]) == 65
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bad}: no estimator step" in err[0] and "malformed line(s), first" in err[0], err


def test_frames_out_merges_our_frames_in_time_order(ride, tmp_path):
    root, log, _, est = ride
    config = load_config(DEFAULT_CONFIG)
    att = config.db.get_message_by_name(config.attitude_message)
    diag = config.db.get_message_by_name(config.diagnostics_messages[0])
    other_diag = {config.db.get_message_by_name(n).frame_id for n in config.diagnostics_messages[1:]}
    n_in = len(Path(log).read_text().splitlines())
    rows = load_csv_columns(est, ("t", "roll_deg", "pitch_deg"))
    formats = [".log", ".blf", ".asc"] + ([".mf4"] if HAS_ASAMMDF else [])
    for suffix in formats:
        frames = tmp_path / f"frames{suffix}"
        assert main(["replay", str(log), "--out", str(tmp_path / "o.csv"), "--frames-out", str(frames)]) == 0
        assert (tmp_path / "o.csv").read_bytes() == est.read_bytes()  # writing frames changes no result
        with can.LogReader(str(frames)) as reader:
            msgs = list(reader)
        t = np.array([m.timestamp for m in msgs])
        assert np.all(np.diff(t) >= -1e-9), suffix
        ours = [m for m in msgs if m.arbitration_id == att.frame_id]
        diags = [m for m in msgs if m.arbitration_id == diag.frame_id]
        others = [m for m in msgs if m.arbitration_id in other_diag]
        assert len(others) == len(diags) * len(other_diag)  # every diagnostics message, each period
        assert len(msgs) == n_in + len(ours) + len(diags) + len(others)
        assert len(ours) == rows["t"].size
        assert len(diags) == int(12.0 / config.diagnostics_period_s)  # one per period after the first frame
        roll = np.array([att.decode(m.data)["Roll"] for m in ours])
        np.testing.assert_allclose(roll, rows["roll_deg"], atol=0.006)  # DBC scale 0.01 deg
        counts = [diag.decode(m.data)["FramesReceived"] for m in diags]
        assert counts == sorted(counts) and counts[0] > 0
    assert main(["replay", str(log), "--out", str(tmp_path / "o.csv"), "--frames-out", str(tmp_path / "f.xyz")]) == 64


def test_many_logs_at_once_give_the_one_by_one_results(tmp_path, capsys):
    logs = []
    for i, scenario in enumerate(("urban", "slalom", "circuit")):
        log = tmp_path / f"day{i}.log"
        write_candump(simulate(scenario, duration_s=6.0, seed=20 + i), log)
        logs.append(log)
    for log in logs:
        assert main(["replay", str(log), "--out", str(log.with_suffix(".one.csv"))]) == 0
    out_dir = tmp_path / "out"
    assert main(["replay", *map(str, logs), "--out-dir", str(out_dir), "--jobs", "2"]) == 0
    captured = capsys.readouterr()
    assert "\r" not in captured.err  # no progress line off a terminal
    for log in logs:
        assert (out_dir / f"{log.stem}.estimate.csv").read_bytes() == log.with_suffix(".one.csv").read_bytes()
    bad = tmp_path / "missing.log"
    assert main(["replay", str(logs[0]), str(bad), "--out-dir", str(out_dir)]) == 66
    assert f"motoekf: {bad}: no such log file" in capsys.readouterr().err
    assert main(["replay", *map(str, logs), "--out", str(tmp_path / "x.csv")]) == 64


def test_read_log_raises_log_error_for_unknown_formats(tmp_path):
    p = tmp_path / "x.pcap"
    p.write_bytes(b"")
    with pytest.raises(LogError, match="unknown log format '.pcap'") as info:
        list(read_log(p))
    assert info.value.exit_code == 65


@pytest.mark.parametrize("engine", ["python", pytest.param("numba", marks=pytest.mark.numba)])
@pytest.mark.parametrize("kind", sorted(FORMATS))
def test_each_log_kind_takes_the_batch_path_with_the_streaming_results(ride, kind, engine, tmp_path):
    """Every log file goes through replay's batch path (python-can's formats gathered into blocks): the same
    CSV, log stats and counters as frame by frame, on both engines."""
    import dataclasses
    import io

    from motoekf.attitude_pipeline import AttitudePipeline
    from motoekf.offline.batch_replay import batch_readable, run_log_batch, run_log_kernel
    from motoekf.offline.jit_compiler import numba_missing_reason
    from motoekf.offline.replay import write_results

    if kind == "mf4" and not HAS_ASAMMDF:
        pytest.skip("asammdf is not installed (pip install motoekf[mf4])")
    if engine == "numba" and numba_missing_reason():
        pytest.skip(numba_missing_reason())
    root, log, truth, est = ride
    suffix, write, _ = FORMATS[kind]
    other = tmp_path / f"ride{suffix}"
    write(log, other)
    assert batch_readable(other)
    config = load_config(DEFAULT_CONFIG)
    ids = frozenset(config.input_ids)
    got = []
    for run in ("streaming", engine):
        pipeline, stats, csv = AttitudePipeline(config), LogStats(), io.StringIO()
        if run == "streaming":
            results = (r for f in read_log(other, stats, ids) if (r := pipeline.process(*f)) is not None)
        else:
            results = (run_log_batch if run == "python" else run_log_kernel)(pipeline, other, stats, ids)
        write_results(results, csv)
        got.append((csv.getvalue(), dataclasses.asdict(stats), pipeline.counters()))
    assert got[0][0].count("\n") > 1000
    assert got[1] == got[0]
