"""``motoekf check-config``: validate config files and their bus definitions, print what each resolves to."""

from __future__ import annotations

import argparse
import math
import sys

from ..exit_codes import EX_CONFIG
from .loader import DEFAULT_CONFIG, Config, ConfigError, config_errors, load_config


def add_check_config_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``motoekf check-config``."""
    p.add_argument("config", nargs="*", default=[str(DEFAULT_CONFIG)], metavar="FILE",
                   help="config YAML file(s) (default: the packaged motoekf.yaml)")


def check_config_command(args: argparse.Namespace) -> int:
    """Load each config; a summary on stdout for a good one, one line on stderr for a bad one; 78 if any is bad."""
    bad = 0
    for path in args.config:
        try:
            c = load_config(path)
        except ConfigError as exc:
            for error in config_errors(path, exc):  # every independent error, one line each
                print(f"motoekf: {error}", file=sys.stderr)
            bad += 1
            continue
        print_summary(c)
    return EX_CONFIG if bad else 0


def print_summary(c: Config) -> None:
    """What a good config resolves to: the bus, the inputs, the outputs and the filter that drives them first."""
    wheels = ", ".join(
        f"{name}: {f'speed {w.speed.message}.{w.speed.signal} ({w.speed_kind})' if w.speed else f'{w.teeth} teeth'}"
        for name, w in c.wheels.items() if w is not None
    )
    print(f"{c.path}: OK" + (f" ({len(c.warnings)} warning(s))" if c.warnings else ""))
    for warning in c.warnings:
        print(f"motoekf: warning: {warning}", file=sys.stderr)
    for note in c.notes:
        print(f"  note: {note}")
    print(f"  bus {c.interface} {c.channel}; DBC {', '.join(map(str, c.dbc_paths))}")
    five = f" (5-axis IMU: no {c.missing_gyro}, the pitch rate assumed)" if c.missing_gyro else ""
    print(f"  inputs 0x{', 0x'.join(f'{i:X}' for i in c.input_ids)}{five}; trigger {c.trigger}; wheels {wheels}")
    print(f"  outputs {c.attitude_message}, " + ", ".join(c.diagnostics_messages))
    b, d = c.bias_ekf, math.degrees
    extended = (f"extended: gyro noise {d(b.gyro_noise):g} deg/sqrt(s), bias walks {d(b.roll_bias_walk):g} / "
                f"{d(b.bias_walk):g} / {d(b.yaw_bias_walk):g} deg/s/sqrt(s), model error "
                f"{'/'.join(f'{v:g}' for v in b.accel_noise)} m/s^2, IMU delay {1000 * b.output_lead_s:.1f} ms, "
                f"IMU at {'/'.join(f'{v:g}' for v in b.imu_position_m)} +- {b.imu_position_std_m:g} m")
    paper = f"paper: q={c.ekf.q:g} r={c.ekf.r:g} Kq={c.ekf.kq:g} Kr={c.ekf.kr:g}"
    first, second = (extended, paper) if c.model == "extended" else (paper, extended)
    print(f"  drives the outputs: {first}")
    print(f"  beside it: {second}")
