"""The ``motoekf`` command line: simulate, replay, run, check-config, demo, tune."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from . import __version__


def build_parser() -> argparse.ArgumentParser:
    from .replay import add_replay_arguments, replay_command
    from .ride_simulator import add_simulate_arguments, simulate_command

    parser = argparse.ArgumentParser(prog="motoekf", description="Motorcycle roll and pitch EKF on CAN.")
    parser.add_argument("--version", action="version", version=f"motoekf {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="simulate a ride: candump log + truth CSV")
    add_simulate_arguments(p)
    p.set_defaults(func=simulate_command)

    p = sub.add_parser("replay", help="run a recorded log through the estimator")
    add_replay_arguments(p)
    p.set_defaults(func=replay_command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
