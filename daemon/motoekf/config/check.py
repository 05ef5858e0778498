"""``motoekf check-config``: validate a config file and its DBC, print what it resolves to."""

from __future__ import annotations

import argparse

from .loader import DEFAULT_CONFIG, load_config


def add_check_config_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``motoekf check-config``."""
    p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))


def check_config_command(args: argparse.Namespace) -> int:
    """Load the config (ConfigError propagates to the CLI, exit 78); print a summary; 0 if good."""
    c = load_config(args.config)
    wheels = ", ".join(
        f"{name}: {'speed ' + w.speed.message + '.' + w.speed.signal if w.speed else f'{w.teeth} teeth'}"
        for name, w in c.wheels.items() if w is not None
    )
    print(f"{c.path}: OK")
    print(f"  bus {c.interface} {c.channel}; DBC {c.dbc_path}")
    print(f"  inputs 0x{', 0x'.join(f'{i:X}' for i in c.input_ids)}; trigger {c.trigger}; wheels {wheels}")
    print(f"  EKF q={c.ekf.q:g} r={c.ekf.r:g} Kq={c.ekf.kq:g} Kr={c.ekf.kr:g}; outputs {c.attitude_message}, "
          ", ".join(c.diagnostics_messages))
    return 0
