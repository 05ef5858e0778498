"""The ``motoekf`` command line: simulate, replay, run, check-config, demo, tune."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from . import __version__


def build_parser() -> argparse.ArgumentParser:
    from .config import DEFAULT_CONFIG
    from .demo import add_demo_arguments, demo_command
    from .live_service import add_run_arguments, run_command
    from .replay import add_replay_arguments, replay_command
    from .ride_simulator import add_simulate_arguments, simulate_command
    from .tuning import add_tune_arguments, tune_command

    parser = argparse.ArgumentParser(prog="motoekf", description="Motorcycle roll and pitch EKF on CAN.")
    parser.add_argument("--version", action="version", version=f"motoekf {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add_check_config_arguments(p: argparse.ArgumentParser) -> None:
        p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))

    commands = (
        ("simulate", "simulate a ride: candump log + truth CSV", add_simulate_arguments, simulate_command),
        ("replay", "run a recorded log through the estimator", add_replay_arguments, replay_command),
        ("run", "the live service: CAN in, roll and pitch out", add_run_arguments, run_command),
        ("check-config", "validate a config file and its DBC (exit 78 if bad)", add_check_config_arguments,
         check_config_command),
        ("demo", "no hardware: simulated ride -> virtual bus -> live service -> accuracy", add_demo_arguments,
         demo_command),
        ("tune", "tune q, r, Kq, Kr on recorded runs (paper section 4, Fig. 6)", add_tune_arguments,
         tune_command),
    )
    for name, help_text, add_arguments, func in commands:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(func=func)
    return parser


def check_config_command(args: argparse.Namespace) -> int:
    from .config import load_config

    c = load_config(args.config)
    wheels = ", ".join(
        f"{name}: {'speed ' + w.speed.message + '.' + w.speed.signal if w.speed else f'{w.teeth} teeth'}"
        for name, w in c.wheels.items() if w is not None
    )
    print(f"{c.path}: OK")
    print(f"  bus {c.interface} {c.channel}; DBC {c.dbc_path}")
    print(f"  inputs 0x{', 0x'.join(f'{i:X}' for i in c.input_ids)}; trigger {c.trigger}; wheels {wheels}")
    print(f"  EKF q={c.ekf.q:g} r={c.ekf.r:g} Kq={c.ekf.kq:g} Kr={c.ekf.kr:g}; outputs {c.attitude_message}, "
          f"{c.diagnostics_message}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from .config import EX_CONFIG, ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:  # every command refuses a bad config the same way
        print(f"motoekf: {exc}", file=sys.stderr)
        return EX_CONFIG
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `motoekf ... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
