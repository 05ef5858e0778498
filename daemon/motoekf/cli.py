"""The ``motoekf`` command line: simulate, replay, run, check-config, config-example, demo, tune."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from . import __version__


def build_parser() -> argparse.ArgumentParser:
    from .config.check import add_check_config_arguments, check_config_command
    from .config.examples import add_config_example_arguments, config_example_command
    from .offline.calibration import add_calibrate_arguments, calibrate_command
    from .offline.replay import add_replay_arguments, replay_command
    from .offline.tuning import add_tune_arguments, tune_command
    from .service.live_service import add_run_arguments, run_command
    from .sim.demo import add_demo_arguments, demo_command
    from .sim.ride_simulator import add_simulate_arguments, simulate_command

    parser = argparse.ArgumentParser(prog="motoekf", description="Motorcycle roll and pitch EKF on CAN.")
    parser.add_argument("--version", action="version", version=f"motoekf {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    commands = (
        ("simulate", "simulate a ride: candump log + truth CSV", add_simulate_arguments, simulate_command),
        ("replay", "run a recorded log through the estimator", add_replay_arguments, replay_command),
        ("run", "the live service: CAN in, roll and pitch out", add_run_arguments, run_command),
        ("check-config", "validate config files and their DBCs (exit 78 if any is bad)",
         add_check_config_arguments, check_config_command),
        ("config-example", "print a packaged example config (a starting file that works as is)",
         add_config_example_arguments, config_example_command),
        ("demo", "no hardware: simulated ride -> virtual bus -> live service -> accuracy", add_demo_arguments,
         demo_command),
        ("tune", "noise levels from recorded runs: the paper's q, r, Kq, Kr (section 4), or the default filter's",
         add_tune_arguments, tune_command),
        ("calibrate", "IMU misalignment (roll, pitch, yaw) from a ride: a config snippet", add_calibrate_arguments,
         calibrate_command),
    )
    for name, help_text, add_arguments, func in commands:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(func=func)
    return parser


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
