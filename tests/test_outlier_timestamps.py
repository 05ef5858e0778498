"""One frame stamped far from the others is an outlier (dropped, counted), not a clock step (issue 21).

A single wheel frame years off every 5 s of a 30 s ride restarted the estimator 6 times (valid rows
2650 -> 221); live, 165 restarts. A real step (NTP, RTC: every frame after it agrees) still restarts.
Both replay engines (frame by frame, the batch path; the compiled kernel when numba is there) and the
live service give the same.
"""

from __future__ import annotations

import re

import pytest

from motoekf.attitude_pipeline import VALID, AttitudePipeline
from motoekf.attitude_pipeline_step import CLOCK_CONFIRM_FRAMES
from motoekf.bus.can_log import read_log
from motoekf.cli import main
from motoekf.config import REPO_ROOT, load_config
from motoekf.sim.ride_simulator import simulate, write_candump, write_candump_for_config


def shifted(lines: list[str], every: int, offset_s: float) -> list[str]:
    """The log with every ``every``-th wheel frame's time moved by offset_s (s)."""
    out, n = [], 0
    for line in lines:
        m = re.match(r"\((\d+\.\d+)\) (\S+) (11[01]|1A0)#", line)
        if m:
            n += 1
            if n % every == 0:
                line = f"({float(m.group(1)) + offset_s:.6f})" + line[line.index(")") + 1:]
        out.append(line)
    return out


@pytest.fixture(scope="module", params=["motoekf.yaml", "mm710_abs.yaml"])
def ride_log(request, tmp_path_factory):
    config = load_config(REPO_ROOT / "config" / request.param)
    d = tmp_path_factory.mktemp("outlier")
    log = d / "ride.log"
    ride = simulate("circuit", 30.0, seed=4)
    if request.param == "motoekf.yaml":
        write_candump(ride, log)
    else:
        write_candump_for_config(ride, log, config)
    return config, log


def run(config, lines):
    pipeline = AttitudePipeline(config)
    path_results = []
    for line in lines:
        m = re.match(r"\((\d+\.\d+)\) \S+ ([0-9A-F]+)#([0-9A-F]*)", line)
        r = pipeline.process(float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3)))
        if r is not None:
            path_results.append(r)
    return pipeline, path_results


@pytest.mark.parametrize("offset_s", [-3e8, -2.0, 120.0, 3e8])
def test_a_lone_frame_far_off_is_dropped_not_a_restart(ride_log, offset_s):
    config, log = ride_log
    lines = log.read_text().splitlines()
    clean_pipeline, clean = run(config, lines)
    every = len([ln for ln in lines if re.search(r" (11[01]|1A0)#", ln)]) // 6  # six of them in the ride
    pipeline, results = run(config, shifted(lines, every, offset_s))
    assert pipeline.stats.clock_steps == 0 and pipeline.resets == clean_pipeline.resets
    assert pipeline.stats.outlier_times == 6
    valid = sum(bool(r.status & VALID) for r in results)
    assert valid >= 0.98 * sum(bool(r.status & VALID) for r in clean)


def test_a_real_clock_step_still_restarts(ride_log):
    config, log = ride_log
    lines = log.read_text().splitlines()
    half = len(lines) // 2
    stepped = lines[:half] + [re.sub(r"^\((\d+\.\d+)\)", lambda m: f"({float(m.group(1)) - 30.0:.6f})", ln)
                              for ln in lines[half:]]
    pipeline, results = run(config, stepped)
    assert pipeline.stats.clock_steps == 1 and pipeline.stats.outlier_times == CLOCK_CONFIRM_FRAMES - 1
    assert results[-1].status & VALID


def test_replay_engines_agree_on_outliers(ride_log, tmp_path):
    """Frame by frame (--frames-out forces it) and the batch path give the same CSV with outliers in the log."""
    config, log = ride_log
    lines = shifted(log.read_text().splitlines(), 500, -3e8)
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n")
    cfg = str(config.path)
    assert main(["replay", str(bad), "--config", cfg, "--out", str(tmp_path / "batch.csv"), "--engine", "python"]) == 0
    assert main(["replay", str(bad), "--config", cfg, "--out", str(tmp_path / "frames.csv"),
                 "--frames-out", str(tmp_path / "f.log")]) == 0
    assert (tmp_path / "batch.csv").read_text() == (tmp_path / "frames.csv").read_text()
    assert sum(1 for _ in read_log(bad)) == len(lines)


@pytest.mark.numba
def test_the_compiled_kernel_agrees_on_outliers(ride_log, tmp_path):
    from motoekf.offline.jit_compiler import numba_missing_reason

    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    config, log = ride_log
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(shifted(log.read_text().splitlines(), 500, 3e8)) + "\n")
    csv = {}
    for engine in ("python", "numba"):
        out = tmp_path / f"{engine}.csv"
        assert main(["replay", str(bad), "--config", str(config.path), "--out", str(out), "--engine", engine]) == 0
        csv[engine] = out.read_text()
    assert csv["python"] == csv["numba"]
