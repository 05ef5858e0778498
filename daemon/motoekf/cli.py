"""The ``motoekf`` command line: simulate, replay, report, run, check-config, config-example, demo, tune, calibrate,
unit, warm."""

from __future__ import annotations

import argparse
import errno
import importlib
import io
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from . import __version__
from .exit_codes import EX_CONFIG, EX_IOERR, EX_SOFTWARE, EX_USAGE


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with usage errors as sysexits EX_USAGE (argparse's own is 2), one line each."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EX_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


# name, help, and where its arguments and its function are (module, add-arguments function, command function):
# a command's module is imported only when it runs (or for --help), so `motoekf replay` does not import the
# simulator, the tuner, the live service and the report (about 0.2 s)
COMMANDS = (
    ("simulate", "simulate a ride: candump log + truth CSV",
     ".sim.ride_simulator", "add_simulate_arguments", "simulate_command"),
    ("replay", "run a recorded log through the estimator",
     ".offline.replay_command", "add_replay_arguments", "replay_command"),
    ("report", "a self-contained HTML page of a ride: plots, status, counters, accuracy (motoekf[plot])",
     ".offline.report", "add_report_arguments", "report_command"),
    ("run", "the live service: CAN in, roll and pitch out",
     ".service.live_service", "add_run_arguments", "run_command"),
    ("check-config", "validate config files and their DBCs (exit 78 if any is bad)",
     ".config.check", "add_check_config_arguments", "check_config_command"),
    ("config-example", "print a packaged example config (a starting file that works as is)",
     ".config.examples", "add_config_example_arguments", "config_example_command"),
    ("demo", "no hardware: simulated ride -> virtual bus -> live service -> accuracy",
     ".sim.demo", "add_demo_arguments", "demo_command"),
    ("tune", "noise levels from recorded runs: the default filter's for accuracy, an honest sigma and the valid "
     "share, or the paper's q, r, Kq, Kr (section 4)",
     ".offline.tune_command", "add_tune_arguments", "tune_command"),
    ("calibrate", "IMU misalignment (roll, pitch, yaw) and position (vehicle.imu_position_m) from a ride: "
     "config snippets", ".offline.calibration", "add_calibrate_arguments", "calibrate_command"),
    ("unit", "print the systemd unit (motoekf@.service) for this installation, or its drop-in",
     ".service.systemd_unit", "add_unit_arguments", "unit_command"),
    ("warm", "compile replay's kernel into its on-disk cache ahead of the first replay (motoekf[fast])",
     ".offline.replay_command", "add_warm_arguments", "warm_command"),
)


def build_parser(command: str | None = None) -> ArgumentParser:
    """The parser of every command, or with only ``command``'s arguments (and module) loaded: the others are
    listed with their help but take no arguments."""
    parser = ArgumentParser(prog="motoekf", description="Motorcycle roll and pitch EKF on CAN.")
    parser.add_argument("--version", action="version", version=f"motoekf {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text, module_name, add_arguments, func in COMMANDS:
        p = sub.add_parser(name, help=help_text)
        if command in (None, name):
            module = importlib.import_module(module_name, __package__)
            getattr(module, add_arguments)(p)
            p.set_defaults(func=getattr(module, func))
    return parser


def command_named(argv: Sequence[str]) -> str | None:
    """The command ``argv`` runs (its first word that is not an option, when that is a command), else None."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in {c[0] for c in COMMANDS} else None


class ClosedStream(io.TextIOBase):
    """Standard input or output that was closed when motoekf started: using it is an OSError (EBADF)
    that names it, which the commands report as one line like any other unreadable or unwritable file."""

    def __init__(self, name: str) -> None:
        self.name = name

    def _closed(self, *_args: object) -> None:
        raise OSError(errno.EBADF, f"standard {self.name} is closed")

    read = readline = write = fileno = _closed

    @property
    def buffer(self) -> ClosedStream:
        return self

    def isatty(self) -> bool:
        return False

    def flush(self) -> None:
        pass


def guard_standard_streams() -> None:
    """Make closed stdio harmless, and any text printable in any locale.

    A closed fd 0/1/2 is held on /dev/null, so a file opened later never takes its number (and stray
    writes to fd 1 never land in an output file); sys.stdin/stdout become ClosedStream, a closed stderr
    /dev/null (there is nowhere to say anything). In an ASCII-only locale a degree sign or a non-ASCII
    path is written escaped (backslashreplace) instead of raising UnicodeEncodeError.
    """
    for fd, name in ((0, "input"), (1, "output"), (2, "error")):
        try:
            os.fstat(fd)
        except OSError:
            devnull = os.open(os.devnull, os.O_RDWR)
            if devnull != fd:
                os.dup2(devnull, fd)
                os.close(devnull)
            attr = {"input": "stdin", "output": "stdout", "error": "stderr"}[name]
            setattr(sys, attr, open(fd, "w", closefd=False) if fd == 2 else ClosedStream(name))  # noqa: SIM115
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper):
            stream.reconfigure(errors="backslashreplace")


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; every exit a sysexits code with one line on stderr, never a traceback."""
    from .config import ConfigError

    guard_standard_streams()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(command_named(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:  # every command refuses a bad config the same way
        print(f"motoekf: {exc}", file=sys.stderr)
        return EX_CONFIG
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `motoekf ... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
        return 141
    except OSError as exc:  # a file or stream the command did not name itself
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"motoekf: {where}{exc.strerror or exc}", file=sys.stderr)
        return EX_IOERR
    except MemoryError:
        print("motoekf: out of memory", file=sys.stderr)
        return EX_SOFTWARE
    except Exception as exc:  # a defect: one line that says where, not a traceback
        if os.environ.get("MOTOEKF_TRACEBACK"):
            raise
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        what = " ".join(str(exc).split())[:300]  # one line, whatever the exception says
        print(f"motoekf: internal error: {type(exc).__name__}: {what} ({Path(frame.filename).name}:{frame.lineno}); "
              "please report it (MOTOEKF_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return EX_SOFTWARE


if __name__ == "__main__":
    sys.exit(main())
