"""``motoekf report LOG... [--truth CSV] --out DIR``: one self-contained HTML page of a ride (or several).

Each log is replayed with the smoother (``replay --smooth``, the estimate CSV kept beside the page as
DIR/NAME.estimate.csv); the page DIR/report.html holds, per log, a summary table (valid share, seconds valid while
wrong, and with a truth the causal and smoothed RMSE / max of roll and pitch: the numbers replay prints), the
counters, and PNG plots embedded as base64 data URIs (matplotlib, the ``plot`` extra; Agg backend): roll and pitch
against time (causal, smoothed, truth) and roll against distance, speed with the status as a band (valid /
degraded / input rejected / other), the bias estimates, the innovations and NIS, and a per-lap table where the
ride is a closed track (``laps``: the heading from the log's body rates by eq. (5), a lap each full 2 pi turn of
about the first lap's length). Nothing is fetched when the page is opened: it works from disk, offline.

Angles in degrees, rates in deg/s, speed in m/s, time in s from the log's first estimate.
"""

from __future__ import annotations

import argparse
import base64
import html
import importlib.util
import io
import sys
from pathlib import Path

import numpy as np

from ..config import DEFAULT_CONFIG, ConfigError, load_config
from ..estimation.attitude_result import (
    CHECK_FROZEN,
    CHECK_GATED_X,
    CHECK_GATED_Y,
    CHECK_GATED_Z,
    CHECK_INPUT_LOST,
    CHECK_OUT_OF_RANGE,
    CHECK_SPEED_JUMP,
    DEGRADED,
    INPUT_REJECTED,
    VALID,
)
from ..exit_codes import EX_CONFIG, EX_UNAVAILABLE
from .accuracy import load_csv_columns
from .laps import find_laps, lap_rows, lap_table_html

PLOT_MISSING = "motoekf report: the plots need matplotlib: pip install 'motoekf[plot]'"
STATUS_BANDS = (  # (label, colour, test on the status bits)
    ("valid", "#2ca02c", lambda s: (s & VALID) != 0),
    ("degraded", "#ff7f0e", lambda s: ((s & VALID) == 0) & ((s & DEGRADED) != 0)),
    ("input rejected", "#d62728", lambda s: ((s & VALID) == 0) & ((s & INPUT_REJECTED) != 0) & ((s & DEGRADED) == 0)),
    ("other (converging, standstill, stale)", "#bbbbbb",
     lambda s: (s & (VALID | DEGRADED | INPUT_REJECTED)) == 0),
)
CHECKS = (("axis x gated", CHECK_GATED_X), ("axis y gated", CHECK_GATED_Y), ("axis z gated", CHECK_GATED_Z),
          ("IMU frozen", CHECK_FROZEN), ("input out of range", CHECK_OUT_OF_RANGE), ("speed jump", CHECK_SPEED_JUMP),
          ("input frame lost (E2E)", CHECK_INPUT_LOST))


def png_data_uri(fig) -> str:
    """A matplotlib figure as a data:image/png;base64 URI (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _axes(rows: int, height: float = 2.6):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(11, height * rows), sharex=True, squeeze=False)
    return fig, axes[:, 0]


def attitude_plot(est: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None, t0: float) -> str:
    """Roll and pitch (deg) against time: causal, smoothed, truth."""
    fig, (ax_r, ax_p) = _axes(2)
    t = est["t"] - t0
    for ax, name in ((ax_r, "roll"), (ax_p, "pitch")):
        if truth is not None:
            ax.plot(truth["t"] - t0, truth[f"{name}_deg"], color="k", lw=1.0, label="truth")
        ax.plot(t, est[f"{name}_deg"], lw=0.8, label="causal (live output)")
        if f"{name}_smooth_deg" in est:
            ax.plot(t, est[f"{name}_smooth_deg"], lw=0.8, label="smoothed")
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    ax_p.set_xlabel("time [s]")
    return png_data_uri(fig)


def distance_plot(est: dict[str, np.ndarray]) -> str:
    """Roll (deg) against the distance ridden (m, the integral of the estimator's speed)."""
    fig, (ax,) = _axes(1)
    speed = np.nan_to_num(est["speed_mps"])
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(est["t"]))])
    ax.plot(dist, est["roll_deg"], lw=0.8, label="causal")
    if "roll_smooth_deg" in est:
        ax.plot(dist, est["roll_smooth_deg"], lw=0.8, label="smoothed")
    _label(ax, "distance [m]", "roll [deg]")
    return png_data_uri(fig)


def status_plot(est: dict[str, np.ndarray], t0: float) -> str:
    """Speed (m/s) over the status band: each step coloured by its fate."""
    fig, (ax,) = _axes(1, 3.0)
    t = est["t"] - t0
    status = est["status"].astype(np.int64)
    ax.plot(t, est["speed_mps"], color="#1f77b4", lw=0.9, label="speed")
    top = float(np.nanmax(est["speed_mps"])) if np.isfinite(est["speed_mps"]).any() else 1.0
    for label, colour, test in STATUS_BANDS:
        ax.fill_between(t, -0.08 * max(top, 1.0), 0.0, where=test(status), color=colour, step="post", label=label)
    _label(ax, "time [s]", "speed [m/s]", ncol=3)
    return png_data_uri(fig)


def _label(ax, xlabel: str, ylabel: str, ncol: int = 1) -> None:
    """A plot's axis labels, grid and legend, the same on every plot of the page."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=ncol)


def bias_plot(est: dict[str, np.ndarray], t0: float) -> str:
    """The gyro bias estimates (deg/s), causal and smoothed."""
    fig, (ax,) = _axes(1)
    t = est["t"] - t0
    for axis in "xyz":
        line = ax.plot(t, est[f"bias_{axis}_dps"], lw=0.8, label=f"bias {axis}")[0]
        if f"bias_{axis}_smooth_dps" in est:
            ax.plot(t, est[f"bias_{axis}_smooth_dps"], lw=0.8, ls="--", color=line.get_color(),
                    label=f"bias {axis} smoothed")
    _label(ax, "time [s]", "gyro bias [deg/s]", ncol=2)
    return png_data_uri(fig)


def innovation_plot(est: dict[str, np.ndarray], t0: float) -> str:
    """The innovations (m/s^2, before gating) and their NIS."""
    fig, (ax_e, ax_n) = _axes(2)
    t = est["t"] - t0
    for axis in "xyz":
        ax_e.plot(t, est[f"innov_a{axis}_mps2"], lw=0.6, label=f"a_{axis}")
    ax_e.set_ylabel("innovation [m/s^2]")
    ax_e.legend(loc="upper right", fontsize=8)
    ax_n.semilogy(t, np.maximum(est["nis"], 1e-4), lw=0.6, color="#9467bd")
    ax_n.set_ylabel("NIS")
    ax_n.set_xlabel("time [s]")
    for ax in (ax_e, ax_n):
        ax.grid(alpha=0.3)
    return png_data_uri(fig)


def _table(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _accuracy_rows(summary) -> list[tuple[str, str]]:
    """The replay's accuracy numbers (causal and smoothed), formatted as replay prints them."""
    rows: list[tuple[str, str]] = []
    for label, acc in (("causal", summary.accuracy), ("smoothed", summary.smoothed)):
        if acc is None:
            continue
        r, p = acc["output_roll"], acc["output_pitch"]
        rows += [(f"roll RMSE, {label} [deg]", f"{r.rmse_deg:.3f}"),
                 (f"roll max, {label} [deg]", f"{r.max_abs_deg:.3f}"),
                 (f"pitch RMSE, {label} [deg]", f"{p.rmse_deg:.3f}"),
                 (f"pitch max, {label} [deg]", f"{p.max_abs_deg:.3f}"),
                 (f"within 3 sigma, {label} [% of valid]", f"{acc['within_3sigma_pct']:.1f}")]
    if summary.accuracy is not None:
        a = summary.accuracy
        rows += [("valid, after --skip [%]", f"{a['valid_pct']:.1f}"),
                 ("valid while |roll error| > 5 deg [s]", f"{a['valid_wrong_s']:.2f}"),
                 ("max |roll error| while valid [deg]", f"{a['max_valid_error_deg']:.2f}")]
    return rows


def summary_rows(summary, est: dict[str, np.ndarray]) -> list[tuple[str, str]]:
    """The summary table: duration, steps by fate, and the accuracy where a truth was given."""
    f = summary.fates
    n = max(summary.steps, 1)
    rows = [("duration [s]", f"{est['t'][-1] - est['t'][0]:.1f}"), ("estimator steps", str(summary.steps)),
            ("valid, all steps [%]", f"{100.0 * f.valid / n:.1f}"), ("degraded [%]", f"{100.0 * f.degraded / n:.1f}"),
            ("input rejected [%]", f"{100.0 * f.input_rejected / n:.1f}")]
    return rows + _accuracy_rows(summary)


def counter_rows(summary, est: dict[str, np.ndarray]) -> list[tuple[str, str]]:
    """Frames by fate, resets, and the steps each input check and gate flagged (the CSV's checks bits)."""
    st = summary.stats
    checks = est["checks"].astype(np.int64)
    rows = [("frames", str(st.frames)), ("other IDs", str(st.filtered)), ("decode errors", str(summary.decode_errors)),
            ("malformed lines", str(st.malformed)), ("bad timestamps", str(summary.bad_timestamps)),
            ("rejected samples", str(summary.rejected)), ("re-initialisations", str(summary.resets))]
    rows += [(f"steps: {label}", str(int(np.count_nonzero(checks & bit)))) for label, bit in CHECKS]
    if summary.e2e_errors is not None:
        rows += [("E2E errors (CRC, counter, status)", ", ".join(str(v) for v in summary.e2e_errors))]
    return rows


PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>motoekf report</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1100px}} table{{border-collapse:collapse;margin:.5em 0}}
th,td{{border:1px solid #ccc;padding:2px 8px;text-align:left}} td{{text-align:right}} img{{max-width:100%}}
.tables{{display:flex;gap:2em;flex-wrap:wrap}}</style></head>
<body><h1>motoekf report</h1>
{sections}
</body></html>
"""


def log_section(name: str, summary, est: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None,
                laps_html: str = "") -> str:
    """One log's part of the page: its tables (laps_html: the per-lap table) and plots."""
    t0 = float(est["t"][0])
    plots = [("roll and pitch", attitude_plot(est, truth, t0)), ("roll against distance", distance_plot(est)),
             ("speed and status", status_plot(est, t0)), ("gyro bias", bias_plot(est, t0)),
             ("innovations and NIS", innovation_plot(est, t0))]
    images = "".join(f'<h3>{html.escape(title)}</h3><img alt="{html.escape(title)}" src="{uri}">'
                     for title, uri in plots)
    return (f"<h2>{html.escape(name)}</h2><div class='tables'><div><h3>summary</h3>"
            f"{_table(summary_rows(summary, est))}</div><div><h3>counters</h3>{_table(counter_rows(summary, est))}"
            f"</div></div><h3>laps</h3>{laps_html}{images}")


def report_log(log: str, config, out_dir: Path, truth: str | None, skip_s: float) -> str:
    """Replay one log with the smoother into out_dir/NAME.estimate.csv; its section of the page."""
    from .smoothed_replay import replay_smoothed

    csv_path = out_dir / (Path(log).stem + ".estimate.csv")
    with open(csv_path, "w", encoding="utf-8", newline="\n") as out:
        summary = replay_smoothed(log, config, out, str(csv_path), truth, skip_s)
    est = load_csv_columns(csv_path, ("t", "roll_deg", "pitch_deg", "status", "speed_mps"))
    ref = load_csv_columns(truth, ("t", "roll_deg", "pitch_deg")) if truth else None
    laps, track = find_laps(est, summary.gyro_track)
    valid = (est["status"].astype(np.int64) & VALID) != 0
    laps_html = lap_table_html(lap_rows(est, laps, valid, track, ref), ref is not None)
    return log_section(Path(log).name, summary, est, ref, laps_html)


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", metavar="LOG", help="recorded log file(s), as for replay")
    parser.add_argument("--truth", help="truth CSV (t, roll_deg, pitch_deg) of the one LOG")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder for report.html and the estimate CSVs")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--skip", type=float, default=0.0, metavar="SECONDS",
                        help="leave the first SECONDS out of the accuracy (default 0)")


def report_command(args: argparse.Namespace) -> int:
    from ..bus.can_log import LogError
    from .replay import ReplayError

    if importlib.util.find_spec("matplotlib") is None:
        print(PLOT_MISSING, file=sys.stderr)
        return EX_UNAVAILABLE
    if args.truth and len(args.logs) > 1:
        print("motoekf report: --truth takes one LOG", file=sys.stderr)
        return 64
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"motoekf report: {exc}", file=sys.stderr)
        return EX_CONFIG
    try:
        page = write_report(args.logs, config, Path(args.out), args.truth, args.skip)
    except (ReplayError, LogError, OSError, ValueError) as exc:
        print(f"motoekf report: {exc}", file=sys.stderr)
        code = getattr(exc, "exit_code", None)
        return code if isinstance(code, int) else (74 if isinstance(exc, OSError) else 65)
    print(page)
    return 0


def write_report(logs: list[str], config, out_dir: Path, truth: str | None = None, skip_s: float = 0.0) -> Path:
    """out_dir/report.html of the logs (matplotlib needed: the caller checks); its path. Raises what replay
    raises (ReplayError, LogError, OSError, ValueError)."""
    import matplotlib

    matplotlib.use("Agg")
    out_dir.mkdir(parents=True, exist_ok=True)
    sections = [report_log(str(log), config, out_dir, truth, skip_s) for log in logs]
    page = out_dir / "report.html"
    page.write_text(PAGE.format(sections="\n".join(sections)), encoding="utf-8")
    return page
