"""``motoekf config-example [NAME]``: print a packaged example config, a starting file that works as is.

The examples name their bus definitions by bare file name (``dbc: motoekf.dbc``), which
resolves beside the config first and then to the DBCs packaged with motoekf, so a copy in
/etc/motoekf/ loads unchanged.
"""

from __future__ import annotations

import argparse
import sys

from ..exit_codes import EX_USAGE
from .source_files import PACKAGED_CONFIG_DIR, packaged_names


def example_names() -> list[str]:
    """Names of the packaged example configs (file names without .yaml)."""
    return [n.removesuffix(".yaml") for n in packaged_names(PACKAGED_CONFIG_DIR, (".yaml",))]


def add_config_example_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``motoekf config-example``."""
    p.add_argument("name", nargs="?", default="motoekf", metavar="NAME",
                   help=f"example to print: {', '.join(example_names())} (default: motoekf)")


def config_example_command(args: argparse.Namespace) -> int:
    """Print the example's text (comments included) to stdout; 64 for an unknown name."""
    name = args.name.removesuffix(".yaml")
    if name not in example_names():
        print(f"motoekf: config-example: unknown example {name[:60]!r} (known: {', '.join(example_names())})",
              file=sys.stderr)
        return EX_USAGE
    sys.stdout.write((PACKAGED_CONFIG_DIR / f"{name}.yaml").read_text(encoding="utf-8"))
    return 0
