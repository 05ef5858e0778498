"""``motoekf demo``: the whole product with no hardware.

Simulates a ride, plays its candump log onto an in-process python-can ``virtual``
bus at a chosen speed-up, runs the real live service (``AttitudeService``) on that
bus, shows the attitude frames it broadcasts as a compact live line, and at the
end prints the accuracy of the EKF and the frequency-separation baseline against
the simulator's truth and, where matplotlib is installed, writes a PNG plot and ends with the path of the
ride's HTML report (``motoekf report``: the log replayed with the smoother).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import threading
import time
from pathlib import Path

import can

from ..attitude_pipeline import AttitudeResult
from ..bus.can_log import read_log
from ..config import DEFAULT_CONFIG, load_config
from ..config.command_files import OutputError, check_outputs
from ..exit_codes import EX_CANTCREAT
from ..offline.replay import compare_with_truth, format_accuracy_table, results_to_columns
from ..service.live_service import AttitudeService

SKIP_S = 5.0  # the accuracy leaves out the first seconds (standstill, the filter converging)
# --speedup: a tenth of real time (a slow look) to 1000x (the virtual bus and the service keep up far past
# that, but the live line is then only noise); 1e-300 slept for ever
MIN_SPEEDUP, MAX_SPEEDUP = 0.1, 1000.0


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    from .ride_simulator import SCENARIOS, add_faults_argument

    parser.add_argument("--scenario", choices=SCENARIOS, default="circuit")
    parser.add_argument("--duration", type=float, default=60.0, metavar="SECONDS",
                        help=f"ride length (default 60, more than {SKIP_S:g})")
    parser.add_argument("--speedup", type=float, default=5.0, help="play the ride this many times faster (default 5)")
    parser.add_argument("--seed", type=int, default=1)
    add_faults_argument(parser)
    parser.add_argument("--out-dir", default="motoekf-demo", help="log, truth, estimates and plot go here")
    parser.add_argument("--config", default=None,
                        help=f"config YAML (default {DEFAULT_CONFIG.relative_to(DEFAULT_CONFIG.parents[1])}); "
                             "the ride is written in its bus layout, the bus is replaced by virtual")


def _truth_roll_at(truth: dict, t: float) -> tuple[float, float]:
    import numpy as np

    i = min(int(np.searchsorted(truth["t"], t)), truth["t"].size - 1)
    return float(truth["roll_deg"][i]), float(truth["pitch_deg"][i])


DEMO_MARK = ".motoekf-demo"  # in a folder the demo wrote: its files there are the demo's own


def demo_files(out: Path, scenario: str) -> list[Path]:
    """Every file the demo writes into out for a scenario."""
    return [out / f"{scenario}{suffix}" for suffix in (".log", ".truth.csv", ".live.csv", ".png", ".estimate.csv")] + [
        out / "report.html"]


def foreign_files(out: Path, scenario: str, inputs: list[str]) -> str | None:
    """Why the demo must not write into out (one line), or None: one of its files is an input (the config, a
    DBC), or already there in a folder the demo did not write (DEMO_MARK): a user's file, never overwritten."""
    files = demo_files(out, scenario)
    try:
        check_outputs([("the config or DBC", p) for p in inputs], [("--out-dir's", str(f)) for f in files])
    except OutputError as exc:
        return str(exc)
    if out.exists() and not (out / DEMO_MARK).exists() and not _older_demo(out, scenario):
        there = [f for f in files if f.exists() or f.is_symlink()]
        if there:
            return (f"{there[0]} is already there and {out} is not a folder the demo wrote: choose another "
                    "--out-dir (nothing was written)")
    return None


def _older_demo(out: Path, scenario: str) -> bool:
    """A folder a demo wrote before DEMO_MARK existed: its truth CSV starts with the simulator's header (so does
    a folder of ``motoekf simulate`` output: the simulator's files either way, nothing a user recorded)."""
    from .ride_simulator import TRUTH_COLUMNS

    truth = out / f"{scenario}.truth.csv"
    try:
        with open(truth, encoding="ascii", errors="replace") as f:
            return truth.is_file() and f.readline(4096).strip() == ",".join(TRUTH_COLUMNS)
    except OSError:
        return False


def _demo_usage(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line (exit 64), or None."""
    from .ride_simulator import check_ride_arguments

    problem = check_ride_arguments(args)
    if problem is None and not args.duration > SKIP_S:
        problem = f"--duration must be more than {SKIP_S:g} s (the accuracy leaves out the first {SKIP_S:g} s)"
    if problem is None and not (MIN_SPEEDUP <= args.speedup <= MAX_SPEEDUP):
        problem = f"--speedup must be {MIN_SPEEDUP:g} to {MAX_SPEEDUP:g} (times real time), not {args.speedup:g}"
    return problem


def _demo_folder(out: Path, args: argparse.Namespace, config) -> str | None:
    """The output folder made and marked as the demo's, or why not (a user's file in it, an unwritable place)."""
    problem = foreign_files(out, args.scenario, [str(args.config or DEFAULT_CONFIG), *map(str, config.dbc_paths)])
    if problem:
        return problem
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / DEMO_MARK).write_text("written by motoekf demo: its files here may be rewritten by the next one\n")
    except OSError as exc:
        return f"{out}: {exc.strerror or exc}"
    return None


class _LiveLine:
    """The running line of the demo: the newest attitude frame the service sent, against the truth, every 0.1 s
    (on a terminal, in place; in a log, one line a second)."""

    def __init__(self, config, truth: dict, watcher: can.BusABC) -> None:
        self.attitude = config.db.get_message_by_name(config.attitude_message)
        self.names = config.attitude_signals  # angles in the signals' own units (deg in our DBC)
        self.truth, self.watcher = truth, watcher
        self.tty = sys.stdout.isatty()
        self.last_shown = self.last_printed = 0.0

    def show(self, sent_t: float, t_first: float) -> None:
        now = time.monotonic()
        if now - self.last_shown < 0.1:
            return
        self.last_shown = now
        frame = None
        attitude = self.attitude
        while (m := self.watcher.recv(0)) is not None:
            if m.arbitration_id == attitude.frame_id and m.is_extended_id == attitude.is_extended_frame:
                frame = m
        if frame is None:
            return
        d = attitude.decode(frame.data, decode_choices=False)
        roll, pitch, valid = (d.get(self.names.get(q, ""), math.nan) for q in ("roll", "pitch", "valid"))
        tr, tp = _truth_roll_at(self.truth, sent_t)
        line = (f"  t {sent_t - t_first:6.1f} s | roll {roll:+6.1f} deg (truth {tr:+6.1f}) | "
                f"pitch {pitch:+5.1f} (truth {tp:+5.1f}) | {'valid' if valid == 1 else 'NOT valid'}  ")
        if self.tty:
            print("\r" + line, end="", flush=True)
        elif now - self.last_printed >= 1.0:
            self.last_printed = now
            print(line, flush=True)


def _play_live(log: Path, config, truth: dict, n_frames: int, speedup: float
               ) -> tuple[list[AttitudeResult], AttitudeService]:
    """The log played at ``speedup`` times real time on a virtual bus into a live service; its results."""
    channel = f"motoekf-demo-{time.time_ns()}"
    live_config = dataclasses.replace(config, interface="virtual", channel=channel, bus_options={})
    results: list[AttitudeResult] = []
    service = AttitudeService(live_config, on_result=results.append)
    thread = threading.Thread(target=service.run, kwargs={"install_signals": False}, daemon=True)
    print(f"2/4 live service on virtual bus '{channel}'; playing {n_frames} frames at {speedup:g}x ...", flush=True)
    thread.start()
    deadline = time.monotonic() + 10
    while service.bus is None and time.monotonic() < deadline:
        time.sleep(0.01)
    player = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    # no receive filter here: with a filter, recv(0) gives up at the first non-matching frame
    watcher = can.Bus(interface="virtual", channel=channel)
    live = _LiveLine(config, truth, watcher)
    start_wall = time.monotonic()
    t_first: float | None = None
    sent_t = 0.0
    try:
        for t, arb, data, ext in read_log(log):
            if t_first is None:
                t_first = t
            delay = start_wall + (t - t_first) / speedup - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            player.send(can.Message(timestamp=t, arbitration_id=arb, data=data, is_extended_id=ext))
            sent_t = t
            live.show(sent_t, t_first)
        drain_end = time.monotonic() + 2.0  # let the service drain what is queued
        while time.monotonic() < drain_end and (not results or results[-1].t < sent_t):
            time.sleep(0.01)
    finally:
        service.request_stop()
        thread.join(5)
        player.shutdown()
        watcher.shutdown()
    if live.tty:
        print()
    return results, service


def demo_command(args: argparse.Namespace) -> int:
    from ..offline.accuracy import load_csv_columns
    from .ride_simulator import (
        EX_USAGE,
        describe_faults,
        simulate,
        write_candump,
        write_candump_for_config,
        write_truth_csv,
    )

    problem = _demo_usage(args)
    if problem:
        print(f"motoekf: {problem}", file=sys.stderr)
        return EX_USAGE
    config = load_config(args.config or DEFAULT_CONFIG)
    out = Path(args.out_dir)
    problem = _demo_folder(out, args, config)
    if problem:
        print(f"motoekf: {problem}", file=sys.stderr)
        return EX_CANTCREAT
    log, truth_path = out / f"{args.scenario}.log", out / f"{args.scenario}.truth.csv"
    print(f"1/4 simulating a {args.duration:.0f} s '{args.scenario}' ride (seed {args.seed}) ...", flush=True)
    ride = simulate(args.scenario, duration_s=args.duration, seed=args.seed, faults=args.faults)
    for line in describe_faults(ride):
        print(line)
    if args.config is None:
        n_frames = write_candump(ride, log, config.dbc_path)
    else:  # the config's own bus layout (its DBC, inputs, IMU mounting)
        n_frames = write_candump_for_config(ride, log, config)
    write_truth_csv(ride, truth_path)
    truth = load_csv_columns(truth_path, ("t", "roll_deg", "pitch_deg"))
    results, service = _play_live(log, config, truth, n_frames, args.speedup)
    return _demo_results(args, config, out, log, truth_path, truth, results, service)


def _demo_results(args: argparse.Namespace, config, out: Path, log: Path, truth_path: Path, truth: dict,
                  results: list[AttitudeResult], service: AttitudeService) -> int:
    """Steps 3 and 4: the live estimates' CSV, the service's counters, the accuracy, the plot and the report."""
    from ..bus.can_log import LogError
    from ..offline.replay import ReplayError, write_results
    from ..offline.report import write_report

    est_csv = out / f"{args.scenario}.live.csv"
    with open(est_csv, "w") as f:
        write_results(results, f)
    totals = service.counter_totals()
    print(f"3/4 service: {service.counters.attitude_sent} attitude frames sent, {totals['FramesReceived']} frames "
          f"received, {totals['DecodeErrors']} decode errors -> {est_csv}")
    try:
        acc = compare_with_truth(results_to_columns(results), truth_path, skip_s=SKIP_S, model=config.model)
    except ValueError as exc:  # the service produced no estimate after the first seconds
        print(f"motoekf: demo: no accuracy: {exc}", file=sys.stderr)
        return 70
    print(f"4/4 accuracy against the simulator's truth (first {SKIP_S:g} s left out):")
    print(format_accuracy_table(acc))
    png = out / f"{args.scenario}.png"
    if not write_plot(results, truth, png):
        print("plot skipped: matplotlib is not installed (pip install 'motoekf[plot]')")
        return 0
    print(f"plot: {png}")
    # the same log replayed with the smoother: the page a race engineer reads (motoekf report)
    try:
        print(f"report: {write_report([str(log)], config, out, str(truth_path), SKIP_S)}")
    except (ReplayError, LogError) as exc:
        print(f"motoekf: demo: no report: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


def write_plot(results: list[AttitudeResult], truth: dict, path: Path) -> bool:
    """Estimate vs truth (roll, pitch) as a PNG; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    cols = results_to_columns(results)
    t0 = truth["t"][0]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    ax1.plot(truth["t"] - t0, truth["roll_deg"], "k", lw=1.2, label="truth")
    ax1.plot(cols["t"] - t0, cols["roll_deg"], "C0", lw=0.9, label="EKF (output)")
    ax1.plot(cols["t"] - t0, cols["paper_roll_deg"], "C2", lw=0.8, alpha=0.8, label="EKF (the paper's)")
    ax1.plot(cols["t"] - t0, cols["baseline_roll_deg"], "C1", lw=0.8, alpha=0.8, label="frequency separation")
    ax1.set_ylabel("roll [deg]")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(truth["t"] - t0, truth["pitch_deg"], "k", lw=1.2, label="truth")
    ax2.plot(cols["t"] - t0, cols["pitch_deg"], "C0", lw=0.9, label="EKF (output)")
    ax2.plot(cols["t"] - t0, cols["paper_pitch_deg"], "C2", lw=0.8, alpha=0.8, label="EKF (the paper's)")
    ax2.set_ylabel("pitch [deg]")
    ax2.set_xlabel("time [s]")
    ax2.grid(alpha=0.3)
    fig.suptitle("motoekf demo: live service on a virtual CAN bus vs simulator truth")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
