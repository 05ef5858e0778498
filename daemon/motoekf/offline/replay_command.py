"""``motoekf replay`` and ``motoekf warm``: their arguments and the commands (one log's replay is replay.py's)."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from ..bus.can_log import CANDUMP_SUFFIXES, STDIN, LogError, LogFormatError
from ..config import DEFAULT_CONFIG, Config, ConfigError, load_config
from ..config.command_files import OutputError, OutputFile, check_outputs, input_problem
from ..exit_codes import EX_CONFIG, EX_DATAERR, EX_IOERR, EX_SOFTWARE, EX_UNAVAILABLE, EX_USAGE
from .batch_replay import (
    ENGINES,
    KERNEL_COMPILE_S,
    KERNEL_MIN_BYTES_CACHED,
    KERNEL_MIN_BYTES_COLD,
    EngineError,
    batch_readable,
    choose_engine,
    kernel_failure,
    replay_kernel_cache_location,
    replay_kernel_cached,
)
from .jit_compiler import numba_missing_reason
from .progress_bar import ProgressBar
from .replay import FRAME_SUFFIXES, ReplayError, format_accuracy_table, replay_log
from .smoothed_replay import format_smoothed_rows, replay_smoothed
from .smoother import SMOOTH_COLUMNS


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", metavar="LOG",
                        help="recorded log(s): candump -L or candump -ta text (.log, .txt; '-' = standard input), "
                             ".asc, .blf, .trc, .csv, .db, .mf4 (motoekf[mf4])")
    parser.add_argument("--out", "-o", help="CSV of estimates, '-' = standard output (default: LOG with .estimate.csv)")
    parser.add_argument("--out-dir", metavar="DIR", help="write each LOG's CSV as DIR/NAME.estimate.csv")
    parser.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                        help="replay N logs at once, in separate processes (default 1)")
    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--channel", metavar="IF",
                        help="the interface to replay in a multi-interface log (candump: can0; .asc/.blf: "
                             "python-can's channel number, from 0, where Vector's tools say CAN 1); "
                             "default: the only one in the log")
    parser.add_argument("--truth", help="truth CSV (t, roll_deg, pitch_deg) to compute accuracy against")
    parser.add_argument("--skip", type=float, default=0.0, metavar="SECONDS",
                        help="leave the first SECONDS out of the accuracy (default 0)")
    parser.add_argument("--frames-out", metavar="FILE",
                        help="write the log's frames with the attitude and diagnostics frames merged in "
                             f"(by extension: {', '.join(FRAME_SUFFIXES)})")
    parser.add_argument("--engine", choices=ENGINES, default="auto",
                        help="how log files are stepped: numba = the pipeline's step compiled (the fast extra), "
                             "python = the same step in Python; auto = numba where it pays: a log of "
                             f"{KERNEL_MIN_BYTES_CACHED / 1e6:g} MB or more (about 2 minutes at 100 Hz) with the "
                             f"kernel in its cache; the first of {KERNEL_MIN_BYTES_COLD / 1e6:g} MB or more compiles "
                             f"it, once for this version (about {KERNEL_COMPILE_S} s; motoekf warm does it ahead). "
                             "The same CSV either way")
    parser.add_argument("--smooth", action="store_true",
                        help="also the default filter smoothed over the whole log (RTS, offline/smoother.py): the "
                             "columns " + ", ".join(SMOOTH_COLUMNS) + " after the usual ones, stepped in Python")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first malformed log line (exit 65) instead of counting and skipping it")


def _out_path(log: str, args: argparse.Namespace) -> str:
    if args.out:
        return args.out
    if log == STDIN:
        return STDIN
    if args.out_dir:
        return str(Path(args.out_dir) / (Path(log).stem + ".estimate.csv"))
    return str(Path(log).with_suffix(".estimate.csv"))


def _replay_one(log: str, out_path: str, config: Config, args: argparse.Namespace,
                progress: bool = False) -> tuple[int, list[str], str]:
    """(exit status, lines for stdout, lines for stderr or '') of one log; never raises. ``progress``: a bar on
    stderr while a candump text file is read (on a terminal only).

    The CSV and the frames file are written whole or not at all (config.command_files.OutputFile):
    a replay that stops part-way keeps its rows in NAME.partial.csv and says so.
    """
    try:
        csv_file = None if out_path == STDIN else OutputFile(out_path)
        frames_file = OutputFile(args.frames_out) if args.frames_out else None
    except OutputError as exc:
        return exc.exit_code, [], f"motoekf: {exc}"
    run = replay_smoothed if getattr(args, "smooth", False) else replay_log
    bar = _log_bar(log) if progress else None
    try:
        if csv_file is None:
            summary = run(log, config, sys.stdout, "<stdout>", args.truth, args.skip, args.strict,
                          args.channel, args.frames_out, args.engine, frames_file.path if frames_file else None,
                          progress=bar)
        else:
            problem = input_problem(log)
            if problem:
                raise LogError(problem, 66)
            try:
                out = open(csv_file.path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115 - closed by _close_output
            except OSError as exc:
                raise ReplayError(f"{out_path}: cannot write: {exc.strerror or exc}", 73) from None
            try:
                summary = run(log, config, out, out_path, args.truth, args.skip, args.strict, args.channel,
                              args.frames_out, args.engine, frames_file.path if frames_file else None,
                              progress=bar)
            finally:
                _close_output(out, out_path, failed=sys.exc_info()[0] is not None)
    except BrokenPipeError:
        raise
    except (LogFormatError, LogError, ReplayError, OSError) as exc:
        code, message = _failure(exc, log)
        return code, [], message + _kept_rows(exc, out_path, csv_file, frames_file)
    finally:
        if bar is not None:  # the summary lines take its place
            bar.clear()
    try:
        for output in (csv_file, frames_file):
            if output is not None:
                output.commit()
    except OutputError as exc:
        return exc.exit_code, [], f"motoekf: {exc}"
    lines = [summary.line()]
    errs = []
    if summary.stats.malformed:
        errs.append(f"motoekf: {summary.log}: skipped {summary.stats.malformed} malformed line(s); first: "
                    + "; ".join(summary.stats.first_errors))
    errs += [f"motoekf: {summary.log}: note: {note}" for note in summary.stats.notes]
    if summary.warning():
        errs.append(summary.warning() + (" (--strict: exit 65)" if args.strict else ""))
    if summary.accuracy is not None:
        lines.append(format_accuracy_table(summary.accuracy))
    if summary.smoothed is not None:
        lines.append(format_smoothed_rows(summary.smoothed))
    failed = args.strict and (summary.stats.malformed or summary.warning())
    return (EX_DATAERR if failed else 0), lines, "\n".join(errs)


def _log_bar(log: str) -> ProgressBar | None:
    """A bar of a candump text file's bytes on stderr when that is a terminal; None for other logs or a pipe."""
    if log == STDIN or Path(log).suffix.lower() not in CANDUMP_SUFFIXES:
        return None
    try:
        size = os.path.getsize(log)
    except OSError:
        return None
    bar = ProgressBar(f"replay {Path(log).name}", size)
    return bar if bar.enabled else None


def _close_output(out: TextIO, name: str, failed: bool) -> None:
    """Close the CSV; a failure to flush is the output's (ReplayError), or moot when the run failed anyway."""
    try:
        out.close()
    except OSError as exc:
        if not failed:
            raise ReplayError(f"{name}: cannot write: {exc.strerror or exc}", EX_IOERR) from None


def _failure(exc: Exception, log: str) -> tuple[int, str]:
    """Exit status and the one stderr line of a replay that raised ``exc``."""
    if isinstance(exc, LogFormatError):
        return EX_DATAERR, f"motoekf: malformed line (--strict): {exc}"
    if isinstance(exc, (LogError, ReplayError)):
        return exc.exit_code, f"motoekf: {exc}"
    return EX_IOERR, f"motoekf: {log}: {getattr(exc, 'strerror', None) or exc}"


def _kept_rows(exc: Exception, out_path: str, csv_file: OutputFile | None, frames_file: OutputFile | None) -> str:
    """Abandon the outputs of a failed replay; the message's tail saying where the rows so far are."""
    rows = getattr(exc, "rows_written", 0)
    kept = csv_file.abandon(keep=rows > 0) if csv_file is not None else None
    frames_kept = frames_file.abandon(keep=rows > 0) if frames_file is not None else None
    if not rows:
        return ""
    where = f"in {kept}, {out_path} left as it was" if kept else "on standard output" if csv_file is None \
        else f"in {out_path}"
    tail = f" (stopped at t = {exc.stopped_at:.3f} s after {rows} rows: they are {where}"  # type: ignore[attr-defined]
    return tail + (f"; the frames so far in {frames_kept})" if frames_kept else ")")


def _replay_job(log: str, out_path: str, args: argparse.Namespace) -> tuple[int, list[str], str]:
    """One log in a worker process (loads its own config)."""
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return EX_CONFIG, [], f"motoekf: {exc}"
    return _replay_one(log, out_path, config, args)


def _replay_inputs(logs: list[str], config: Config, args: argparse.Namespace) -> list[tuple[str, str]]:
    """Every file a replay reads, as (what, path): the logs, the truth, the config and its bus definitions."""
    inputs = [("LOG", log) for log in logs] + [("--config", str(config.path))]
    inputs += [("the config's bus definition", str(p)) for p in config.dbc_paths]
    return inputs + ([("--truth", args.truth)] if args.truth else [])


def _kernel_before_workers(logs: list[str], engine: str) -> None:
    """Before the worker processes of ``--jobs``: the compiled kernel built here (compiled once, or loaded) when
    the largest log takes it, so that the workers, forked from here, do not each compile it. Its failures are
    the workers' to report, log by log."""
    readable = [log for log in logs if batch_readable(log)]
    if engine == "python" or not readable:
        return
    with contextlib.suppress(EngineError):  # each worker reports it, log by log
        choose_engine(max(readable, key=_file_size), engine)


def _file_size(path: str) -> int:
    try:
        return Path(path).stat().st_size
    except OSError:
        return -1


def _usage_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line as such (exit 64), or None."""
    logs: list[str] = args.logs
    several = len(logs) > 1
    if several and (args.out or args.truth or args.frames_out):
        return "--out, --truth and --frames-out take one LOG; with several, use --out-dir"
    if several and STDIN in logs:
        return "'-' (standard input) cannot be one of several logs"
    if args.out and args.out_dir:
        return "give --out or --out-dir, not both"
    if not all(logs):
        return "a LOG is an empty name: give a log file, or '-' for standard input"
    if args.jobs < 1:
        return f"--jobs must be >= 1, got {args.jobs}"
    if args.frames_out == STDIN:
        return "--frames-out needs a file name (its extension chooses the format)"
    return None


def _outputs_problem(args: argparse.Namespace, config: Config, outs: list[str]) -> tuple[int, str] | None:
    """(exit code, reason) when the outputs cannot be written or would overwrite an input; the --out-dir made."""
    dupes = sorted({o for o in outs if outs.count(o) > 1})
    if dupes:
        return EX_USAGE, f"several logs would write {dupes[0]}: rename them or replay them apart"
    try:
        check_outputs(_replay_inputs(args.logs, config, args),
                      [("--out" if args.out else "the CSV", o) for o in outs]
                      + ([("--frames-out", args.frames_out)] if args.frames_out else []))
    except OutputError as exc:
        return exc.exit_code, str(exc)
    if args.out_dir:
        try:
            Path(args.out_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return 73, f"{args.out_dir}: {exc.strerror or exc}"  # EX_CANTCREAT
    return None


def _replay_several(logs: list[str], outs: list[str], config: Config, args: argparse.Namespace,
                    show: Callable[..., None], bar: ProgressBar) -> None:
    """Several logs, one after the other or in --jobs worker processes, each one's lines shown in the order given."""
    if args.jobs == 1:
        for i, (log, out) in enumerate(zip(logs, outs, strict=True)):
            show(*_replay_one(log, out, config, args))
            bar.update(i + 1)
        return
    _kernel_before_workers(logs, args.engine)
    with cf.ProcessPoolExecutor(min(args.jobs, len(logs))) as pool:
        futures = [pool.submit(_replay_job, log, out, args) for log, out in zip(logs, outs, strict=True)]
        for i, fut in enumerate(futures):  # in the order given, so the report reads like one by one
            try:
                show(*fut.result())
            except Exception as exc:  # noqa: BLE001 - a worker that died: say which log, go on
                show(EX_SOFTWARE, [], f"motoekf: {logs[i]}: replay failed: {exc}")
            bar.update(i + 1)


def replay_command(args: argparse.Namespace) -> int:
    logs: list[str] = args.logs
    usage = _usage_problem(args)
    if usage:
        print(f"motoekf replay: {usage}", file=sys.stderr)
        return EX_USAGE
    config = load_config(args.config)
    outs = [_out_path(log, args) for log in logs]
    problem = _outputs_problem(args, config, outs)
    if problem:
        print(f"motoekf replay: {problem[1]}", file=sys.stderr)
        return problem[0]
    to_stdout = STDIN in outs  # the CSV goes to standard output: the summary goes to stderr
    report: TextIO = sys.stderr if to_stdout else sys.stdout
    status = 0
    bar: ProgressBar | None = None  # several logs: their bar, blanked before each log's lines

    def show(code: int, lines: list[str], err: str) -> None:
        nonlocal status
        if bar is not None:
            bar.clear()
        if lines:
            print("\n".join(lines), file=report, flush=True)
        if err:
            print(err, file=sys.stderr, flush=True)
        if code and not status:
            status = code

    if len(logs) == 1:
        show(*_replay_one(logs[0], outs[0], config, args, progress=True))
        return status
    bar = ProgressBar(f"replay {len(logs)} logs", len(logs))
    _replay_several(logs, outs, config, args, show, bar)
    bar.close()
    return status


def add_warm_arguments(parser: argparse.ArgumentParser) -> None:
    """``motoekf warm`` takes no arguments."""


def warm_command(args: argparse.Namespace) -> int:
    """``motoekf warm``: the replay kernel compiled into numba's on-disk cache, or loaded from it; one line.

    Exit 69 without numba (the ``fast`` extra), 70 when it fails to build, 73 when it could not be kept
    (no cache directory that can be written: MOTOEKF_CACHE_DIR, jit_compiler.kernel_cache_dir)."""
    if numba_missing_reason():
        print(f"motoekf warm: {numba_missing_reason()}", file=sys.stderr)
        return EX_UNAVAILABLE
    cached = replay_kernel_cached()
    start = time.perf_counter()
    failure = kernel_failure()
    took = time.perf_counter() - start
    if failure:
        print(f"motoekf warm: {failure}", file=sys.stderr)
        return EX_SOFTWARE
    where = replay_kernel_cache_location()
    if where is None or not replay_kernel_cached():
        print(f"motoekf warm: the replay kernel runs ({took:.0f} s) but could not be kept in "
              f"{where or 'a cache directory'}: set MOTOEKF_CACHE_DIR to one that can be written", file=sys.stderr)
        return 73  # EX_CANTCREAT
    did = f"loaded the replay kernel from {where} in {took:.1f} s" if cached else \
        f"compiled the replay kernel in {took:.0f} s into {where}"
    print(f"motoekf warm: {did}; replay takes it for logs of {KERNEL_MIN_BYTES_CACHED / 1e6:g} MB or more")
    return 0
