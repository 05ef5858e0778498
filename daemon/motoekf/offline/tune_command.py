"""``motoekf tune``: its arguments and the command (the tuning itself is tuning.py and bias_tuning.py)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..bus.can_log import LogError
from ..config import DEFAULT_CONFIG, ConfigError, load_config
from ..config.command_files import OutputError, check_outputs
from ..exit_codes import EX_CANTCREAT, EX_CONFIG, EX_DATAERR, EX_USAGE
from .bias_tuning import (
    format_bias_snippet,
    format_point,
    format_rule_table,
    format_summary,
    tune_bias_ekf,
    tune_run,
    write_bias_results_csv,
)
from .delay_estimation import DEFAULT_MAX_LAG_S, LagFit
from .jit_compiler import numba_missing_reason
from .tuning import (
    DEFAULT_TELEMETER_LEFT,
    DEFAULT_TELEMETER_RIGHT,
    DEFAULT_TELEMETER_SPACING_M,
    RunArgumentError,
    RunData,
    RunSpec,
    estimate_imu_delay,
    format_imu_delay,
    format_snippet,
    format_top_table,
    load_runs,
    log_grid,
    parse_run,
    tune,
    write_heatmaps,
    write_results_csv,
    write_stage_heatmaps,
)

MAX_GRID_POINTS = 101


def _grid_arg(name: str) -> Callable[[str], tuple[float, float, int]]:
    def parse(text: str) -> tuple[float, float, int]:
        parts = text.split(":")
        try:
            if len(parts) != 3:
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n > MAX_GRID_POINTS:
                raise ValueError
            log_grid(lo, hi, n)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected MIN:MAX:N with 0 < MIN, MAX and "
                                             f"1 <= N <= {MAX_GRID_POINTS}, got {text!r}") from None
        return lo, hi, n

    return parse


def _bounded_arg(name: str, convert: Callable[[str], Any], ok: Callable[[Any], bool], expected: str
                 ) -> Callable[[str], Any]:
    """An argparse type: ``convert(text)`` where ``ok`` of it, else '{name}: expected {expected}, got {text!r}'."""
    def parse(text: str) -> Any:
        try:
            value = convert(text)
            if not ok(value):
                raise ValueError
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected {expected}, got {text!r}") from None
        return value

    return parse


def _percent_arg(name: str) -> Callable[[str], float]:
    return _bounded_arg(name, float, lambda v: 0.0 <= v <= 100.0, "a number in [0, 100]")


_nis_band_arg = _bounded_arg("--nis-band", float, lambda v: v == 0.0 or 1.0 < v < math.inf, "0 or a number > 1")


def _count_arg(name: str) -> Callable[[str], int]:
    return _bounded_arg(name, int, lambda v: 0 <= v <= 20, "a whole number in [0, 20]")


TUNE_EPILOG = (
    "--model extended chooses by what a user reads, through the whole pipeline (monitors and Valid included): "
    "among the candidates with at least --min-within-3sigma % of the valid samples within 3 sigma of the "
    "reference and a valid share at least that of the configured values on the same runs less --valid-margin "
    "points (and, with --nis-band F, a mean NIS within [1/F, F] times its expectation), the lowest roll RMSE "
    "(--pitch: roll MSE + pitch MSE); if none meets them, the one that misses them by the fewest points; "
    "objectives within 0.5 % count as equal, and of those the one nearest the configured values is taken. It "
    "prints roll (and pitch) RMSE, mean NIS against its expectation, % within 3 sigma, valid share and the "
    "seconds valid while more than 5 deg wrong for the configured values, the lowest RMSE alone and the pick. "
    "A pick on an edge of its grid widens that grid (its own geometric step) and searches again, at most "
    "--max-widen times. --model paper tunes the paper's q, r, Kq, Kr on the MSE alone (section 4)."
)


def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``motoekf tune`` (and the rule of ``--model extended`` in its help's epilog)."""
    parser.epilog = TUNE_EPILOG
    parser.add_argument("runs", nargs="+", metavar="RUN",
                        help="LOG:TRUTH.csv (reference: the truth CSV's roll_deg, pitch_deg) or LOG "
                             "(reference: the optical telemeters, eq. 1)")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--q-grid", type=_grid_arg("--q-grid"), default=(1e-8, 1e-1, 15), metavar="MIN:MAX:N",
                        help="stage 1 log grid of q, (rad/s)^2 (default 1e-8:1e-1:15)")
    parser.add_argument("--r-grid", type=_grid_arg("--r-grid"), default=(1.0, 1e4, 15), metavar="MIN:MAX:N",
                        help="stage 1 log grid of r, (m/s^2)^2 (default 1:1e4:15)")
    parser.add_argument("--kq-grid", type=_grid_arg("--kq-grid"), default=(0.1, 10.0, 9), metavar="MIN:MAX:N",
                        help="stage 2 log grid of Kq (default 0.1:10:9)")
    parser.add_argument("--kr-grid", type=_grid_arg("--kr-grid"), default=(0.1, 10.0, 9), metavar="MIN:MAX:N",
                        help="stage 2 log grid of Kr (default 0.1:10:9)")
    parser.add_argument("--model", choices=("paper", "extended"), default=None,
                        help="paper: the paper's q, r, Kq, Kr (estimator.q ...); extended: the noise levels of "
                             "motoekf's default filter (estimator.extended.*) (default: the config's "
                             "estimator.model, the filter that drives the outputs)")
    parser.add_argument("--gyro-noise-grid", type=_grid_arg("--gyro-noise-grid"), default=(0.005, 0.5, 11),
                        metavar="MIN:MAX:N", help="extended, stage 1: roll/pitch random walk, deg/sqrt(s) "
                                                  "(default 0.005:0.5:11)")
    parser.add_argument("--accel-scale-grid", type=_grid_arg("--accel-scale-grid"), default=(0.25, 4.0, 9),
                        metavar="MIN:MAX:N", help="extended, stage 1: scale of estimator.extended.model_error_mps2 "
                                                  "(default 0.25:4:9)")
    parser.add_argument("--roll-bias-walk-grid", type=_grid_arg("--roll-bias-walk-grid"), default=(0.002, 0.2, 9),
                        metavar="MIN:MAX:N", help="extended, stage 2: roll-rate bias walk, deg/s/sqrt(s) "
                                                  "(default 0.002:0.2:9)")
    parser.add_argument("--bias-walk-grid", type=_grid_arg("--bias-walk-grid"), default=(0.0003, 0.03, 9),
                        metavar="MIN:MAX:N", help="extended, stage 2: pitch/yaw-rate bias walk, deg/s/sqrt(s) "
                                                  "(default 0.0003:0.03:9)")
    parser.add_argument("--min-within-3sigma", type=_percent_arg("--min-within-3sigma"), default=99.0,
                        metavar="PCT", help="extended: the pick's valid samples within 3 sigma of the reference, "
                                            "at least PCT %% (default %(default)g)")
    parser.add_argument("--valid-margin", type=_percent_arg("--valid-margin"), default=2.0, metavar="POINTS",
                        help="extended: the pick is valid at most POINTS percentage points less often than the "
                             "configured values on the same runs (default %(default)g)")
    parser.add_argument("--nis-band", type=_nis_band_arg, default=0.0, metavar="F",
                        help="extended: also require the mean NIS within [1/F, F] times its expectation (the axes "
                             "the update used; F > 1; default 0: not required)")
    parser.add_argument("--max-widen", type=_count_arg("--max-widen"), default=3, metavar="N",
                        help="extended: a pick on an edge of its grid widens that grid and searches again, at "
                             "most N times (default %(default)s; 0: never)")
    parser.add_argument("--skip", type=float, default=5.0, metavar="SECONDS",
                        help="leave the first SECONDS of each run out of the objective (default 5)")
    parser.add_argument("--pitch", action="store_true",
                        help="objective: roll MSE + pitch MSE (for runs whose truth CSV has pitch_deg)")
    parser.add_argument("--telemeter-left", default=DEFAULT_TELEMETER_LEFT, metavar="MSG.SIG",
                        help="d1 of eq. (1) for runs without truth (default %(default)s)")
    parser.add_argument("--telemeter-right", default=DEFAULT_TELEMETER_RIGHT, metavar="MSG.SIG",
                        help="d2 of eq. (1) (default %(default)s)")
    parser.add_argument("--telemeter-spacing", type=float, default=DEFAULT_TELEMETER_SPACING_M, metavar="METRES",
                        help="L of eq. (1), m (default %(default)s)")
    parser.add_argument("--jobs", "-j", type=int, default=None,
                        help="processes (default min(runs, CPU count))")
    parser.add_argument("--out-dir", "-o", default="motoekf-tune", metavar="DIR",
                        help="where to write tune.yaml, tune_results.csv and the PNGs (default %(default)s)")
    parser.add_argument("--top", type=int, default=10, help="rows of the top-candidates tables (default 10)")
    parser.add_argument("--no-plots", action="store_true", help="do not write the heat-map PNGs")
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def _imu_delay_or_none(runs: list[RunData], specs: Sequence[RunSpec], args: argparse.Namespace, jobs: int
                       ) -> LagFit | None:
    """The IMU delay fit of ``tune``, or None (said on stderr) when no valid estimate meets the reference."""
    try:
        return estimate_imu_delay(runs, [s.log for s in specs], args.config, args.skip, jobs)
    except ValueError as exc:
        print(f"motoekf tune: IMU delay not estimated ({exc}); the snippet leaves imu_delay_s out", file=sys.stderr)
        return None


def _edge_notes(names: Sequence[str], values: Sequence[float], grids: Sequence[np.ndarray],
                delay: LagFit | None) -> None:
    """stderr notes for a best value on the edge of its grid (and the IMU delay on the edge of its own)."""
    for name, value, grid in zip(names, values, grids, strict=True):
        if len(grid) > 1 and value in (grid[0], grid[-1]):
            print(f"note: the best {name} = {value:.4g} lies on the edge of its grid "
                  f"[{grid[0]:.4g}, {grid[-1]:.4g}]; widen the grid to be sure it is the optimum", file=sys.stderr)
    if delay is not None and delay.on_edge:
        print(f"note: the IMU delay {delay.lag_s:.3f} s lies on the edge of its grid [0, {DEFAULT_MAX_LAG_S:g}] s; "
              "the best-fit lag may lie beyond it", file=sys.stderr)


def _write_plots_and_list(args: argparse.Namespace, out_dir: Path,
                          write_plots: Callable[[], tuple[list[Path], str]]) -> None:
    """The heat maps (unless --no-plots) and the ``wrote ...`` line of ``tune``."""
    written = [out_dir / "tune.yaml", out_dir / "tune_results.csv"]
    if args.no_plots:
        print("heat maps: skipped (--no-plots)")
    else:
        pngs, why = write_plots()
        if pngs:
            written += pngs
        else:
            print(f"heat maps: skipped, {why}")
    print("wrote " + ", ".join(str(p) for p in written))


# a run must show the filter something to tune on: this long riding (measured, believable speed above
# MIN_RIDING_SPEED_MPS) against a reference (a corner or two of a circuit; the paper's runs are minutes)
MIN_RIDING_S, MIN_RIDING_SPEED_MPS = 10.0, 3.0


def _run_unusable(run: RunData) -> str | None:
    """Why a run cannot inform the tuning (standing still, no wheel speed, no reference), or None."""
    if run.n < 2:
        return f"{run.name}: no estimator sample"
    dt = float(np.median(np.diff(run.t))) if run.n > 1 else 0.0
    riding = run.measured & (run.speed > MIN_RIDING_SPEED_MPS) & np.isfinite(run.ref_roll)
    riding_s = float(np.count_nonzero(riding)) * dt
    if riding_s < MIN_RIDING_S:
        if not np.any(run.measured):
            return f"{run.name}: no believable wheel speed in any sample"
        if not np.any(np.isfinite(run.ref_roll)):
            return f"{run.name}: no reference roll in any sample"
        return (f"{run.name}: only {riding_s:.1f} s riding above {MIN_RIDING_SPEED_MPS:g} m/s with a reference "
                f"(at least {MIN_RIDING_S:g} s needed)")
    return None


# every file tune writes into --out-dir
TUNE_OUTPUTS = ("tune.yaml", "tune_results.csv", "tune_q_r.png", "tune_kq_kr.png", "tune_noise.png",
                "tune_bias_walk.png")


def _tune_inputs(specs: Sequence[RunSpec], config) -> list[tuple[str, str]]:
    """(what, path) of every file tune reads: the runs' logs and truths, the config and its bus definitions."""
    inputs = [("RUN", str(s.log)) for s in specs] + [("RUN's truth", str(s.truth)) for s in specs if s.truth]
    return inputs + [("--config", str(config.path))] + [("the config's bus definition", str(p))
                                                         for p in config.dbc_paths]


class TuneRefused(Exception):
    """``motoekf tune`` stops before the work: one line on stderr and an exit status."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _check_out_dir(out_dir: Path) -> None:
    """Before the work: a folder that cannot be written is one line now, not a traceback at the end."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".motoekf-tune-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise TuneRefused(f"--out-dir {out_dir}: cannot write there ({exc.strerror or exc})", EX_CANTCREAT) from None


def _tune_setup(args: argparse.Namespace) -> tuple[list[RunSpec], Any, int]:
    """The runs, the config and the number of jobs of ``motoekf tune``, every argument checked (TuneRefused)."""
    try:
        specs = [parse_run(text) for text in args.runs]
    except RunArgumentError as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    if not args.telemeter_spacing > 0:
        raise TuneRefused(f"--telemeter-spacing must be > 0, got {args.telemeter_spacing}", EX_USAGE)
    if args.skip < 0:
        raise TuneRefused(f"--skip must be >= 0, got {args.skip}", EX_USAGE)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        raise TuneRefused(str(exc), EX_CONFIG) from None
    jobs = args.jobs if args.jobs is not None else min(len(specs), os.cpu_count() or 1)
    if jobs < 1:
        raise TuneRefused(f"--jobs must be >= 1, got {jobs}", EX_USAGE)
    out_dir = Path(args.out_dir)
    _check_out_dir(out_dir)
    try:
        check_outputs(_tune_inputs(specs, config), [("--out-dir", str(out_dir / name)) for name in TUNE_OUTPUTS])
    except OutputError as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    return specs, config, jobs


def _read_tune_runs(args: argparse.Namespace, specs: Sequence[RunSpec], jobs: int) -> list[RunData]:
    """Every run through the pipeline, and a note for each that cannot inform the tuning (TuneRefused: none can,
    or a run cannot be read)."""
    try:
        runs = load_runs(specs, args.config, jobs, args.telemeter_left, args.telemeter_right,
                         args.telemeter_spacing)
    except (RunArgumentError, LogError) as exc:
        raise TuneRefused(str(exc), exc.exit_code) from None
    except (OSError, ValueError) as exc:
        raise TuneRefused(str(exc), EX_DATAERR) from None
    unusable = [why for why in map(_run_unusable, runs) if why]
    if len(unusable) == len(runs):  # a snippet tuned on nothing would read as confidently as a real one
        raise TuneRefused(f"nothing to tune on: {'; '.join(unusable)}", EX_DATAERR)
    for why in unusable:
        print(f"motoekf tune: note: {why}; the other runs decide", file=sys.stderr)
    return runs


def tune_command(args: argparse.Namespace) -> int:
    """Run ``motoekf tune``; returns the exit status (0 ok, 64/66/65 bad RUN, 78 bad config)."""
    err = sys.stderr
    try:
        specs, config, jobs = _tune_setup(args)
        if args.model is None:
            args.model = config.model  # the filter whose frames the user reads
        extended_grids = None
        if args.model == "extended":  # before the work: a grid outside the filter's range is refused now
            extended_grids = _extended_grids(args, config)
            if extended_grids is None:
                return EX_USAGE
        t_start = time.perf_counter()
        runs = _read_tune_runs(args, specs, jobs)
    except TuneRefused as exc:
        print(f"motoekf tune: {exc}", file=err)
        return exc.exit_code
    out_dir = Path(args.out_dir)
    n_samples = sum(run.n for run in runs)
    print(f"{len(runs)} run(s), {n_samples} samples "
          f"({', '.join(f'{r.name}: {r.n} vs {r.reference}' for r in runs)}), "
          f"read in {time.perf_counter() - t_start:.1f} s; {jobs} process(es)", file=err)
    if numba_missing_reason():
        print(f"note: the filter bank runs as plain Python, one member after the other (much slower): "
              f"{numba_missing_reason()}", file=err)
    if extended_grids is not None:
        return _tune_extended(args, specs, runs, config, jobs, t_start, extended_grids)
    grids = [log_grid(*g) for g in (args.q_grid, args.r_grid, args.kq_grid, args.kr_grid)]
    try:
        result = tune(runs, *grids, params=config.ekf, gravity=config.gravity, skip_s=args.skip,
                      use_pitch=args.pitch, jobs=jobs, quiet=args.quiet)
    except ValueError as exc:
        print(f"motoekf tune: {exc}", file=err)
        return EX_DATAERR
    delay = _imu_delay_or_none(runs, specs, args, jobs)
    snippet = format_snippet(result, args.skip, delay)
    (out_dir / "tune.yaml").write_text(snippet)
    write_results_csv(result, out_dir / "tune_results.csv")
    print(f"best: q = {result.q:.4g} (rad/s)^2, r = {result.r:.4g} (m/s^2)^2, Kq = {result.kq:.4g}, "
          f"Kr = {result.kr:.4g}; objective {result.objective:.6g} deg^2 (RMSE {math.sqrt(result.objective):.4f} deg)"
          f" in {time.perf_counter() - t_start:.1f} s")
    if delay is not None:
        print(format_imu_delay(delay, len(runs)))
    print("\nstage 1, Kq = Kr = 1:")
    print(format_top_table(result.stage1, args.top))
    print(f"\nstage 2, q = {result.q:.4g}, r = {result.r:.4g}:")
    print(format_top_table(result.stage2, args.top))
    print(f"\n{snippet}", end="")
    _edge_notes(("q", "r", "Kq", "Kr"), (result.q, result.r, result.kq, result.kr), grids, delay)
    _write_plots_and_list(args, out_dir, lambda: write_heatmaps(result, out_dir))
    return 0


def _extended_grids(args: argparse.Namespace, config: Any) -> list[np.ndarray] | None:
    """``--model extended``'s four grids, or None (said on stderr) when an end is outside the filter's range."""
    grids = [log_grid(*g) for g in (args.gyro_noise_grid, args.accel_scale_grid, args.roll_bias_walk_grid,
                                    args.bias_walk_grid)]
    base, rad = config.bias_ekf, math.radians
    for flag, grid, make in (
        ("--gyro-noise-grid", grids[0], lambda v: dataclasses.replace(base, gyro_noise=rad(v))),
        ("--accel-scale-grid", grids[1], lambda v: dataclasses.replace(base, accel_noise=tuple(v * a for a in
                                                                                               base.accel_noise))),
        ("--roll-bias-walk-grid", grids[2], lambda v: dataclasses.replace(base, roll_bias_walk=rad(v))),
        ("--bias-walk-grid", grids[3], lambda v: dataclasses.replace(base, bias_walk=rad(v))),
    ):
        for value in (grid[0], grid[-1]):
            try:
                make(float(value))
            except ValueError as exc:
                print(f"motoekf tune: {flag}: {value:g} is outside the filter's range ({exc})", file=sys.stderr)
                return None
    return grids


def _tune_extended(args: argparse.Namespace, specs: Sequence[RunSpec], runs: list[RunData], config: Any, jobs: int,
                   t_start: float, grids: list[np.ndarray]) -> int:
    """``motoekf tune --model extended`` after the runs are read (offline/bias_tuning.py: the rule, the search
    and the edges); the candidates run with the IMU delay fitted first, as the snippet writes it."""

    err = sys.stderr
    delay = _imu_delay_or_none(runs, specs, args, jobs)
    lead = round(delay.lag_s, 3) if delay is not None else None  # as the snippet writes it
    base = config.bias_ekf if lead is None else dataclasses.replace(config.bias_ekf, output_lead_s=lead)
    try:
        tune_runs = [tune_run(run, spec.log, config) for run, spec in zip(runs, specs, strict=True)]
        result = tune_bias_ekf(tune_runs, config, grids, base, skip_s=args.skip, use_pitch=args.pitch,
                               min_within_3sigma_pct=args.min_within_3sigma, valid_margin_pct=args.valid_margin,
                               nis_band=args.nis_band, max_widen=args.max_widen, jobs=jobs, quiet=args.quiet)
    except (OSError, ValueError, LogError) as exc:
        print(f"motoekf tune: {exc}", file=err)
        return EX_DATAERR
    out_dir = Path(args.out_dir)  # made and tried writable by tune_command
    snippet = format_bias_snippet(result, args.skip, lead)
    (out_dir / "tune.yaml").write_text(snippet)
    write_bias_results_csv(result, out_dir / "tune_results.csv")
    _print_extended(args, result, delay, len(runs), all(r.reference == "truth" for r in runs), t_start)
    print(f"\n{snippet}", end="")
    _edge_notes((), (), (), delay)  # the grids' edges: in the summary (widened)
    s1, s2 = result.stage1, result.stage2
    unit = " [deg/s/sqrt(s)]"
    _write_plots_and_list(args, out_dir, lambda: write_stage_heatmaps([
        (s1.result, "tune_noise.png", "stage 1 (default filter)", s1.picked, (" [deg/sqrt(s)]", "")),
        (s2.result, "tune_bias_walk.png", "stage 2 (default filter)", s2.picked, (unit, unit)),
    ], out_dir))
    return 0


def _print_extended(args: argparse.Namespace, result: Any, delay: LagFit | None, n_runs: int, truth: bool,
                    t_start: float) -> None:
    """What ``tune --model extended`` prints before the snippet: the pick, the delay, the three lines of the
    rule's trade, the stage tables."""

    print(f"best: {format_point(result.point)}; objective {result.objective:.6g} deg^2 (roll RMSE "
          f"{result.pick.roll_rmse_deg:.4f} deg; configured {result.configured.roll_rmse_deg:.4f} deg); "
          f"{result.candidates} parameter sets through the whole pipeline in {time.perf_counter() - t_start:.1f} s")
    if delay is not None:
        print(format_imu_delay(delay, n_runs))
    print("\n" + format_summary(result, args.valid_margin, truth))
    s1, s2 = result.stage1, result.stage2
    print("\nstage 1 (gyro_noise deg/sqrt(s), accel_scale), in the rule's order:")
    print(format_rule_table(s1, result.targets, args.top))
    g, k = s2.points[0][0][:2]
    print(f"\nstage 2 (bias walks, deg/s/sqrt(s)) at gyro_noise {g:.4g}, accel_scale {k:.4g}:")
    print(format_rule_table(s2, result.targets, args.top))
