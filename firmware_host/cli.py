"""The `towerwatch` command: one entry point, one subcommand per job."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Each module provides register(subparsers) that adds its subcommand with func=run(args) -> int.
SUBCOMMAND_MODULES = (
    "firmware_host.commands.config",
    "firmware_host.commands.calibrate",
    "firmware_host.commands.bench",
    "firmware_host.commands.kitti",
    "firmware_host.commands.replay",
    "firmware_host.commands.eval",
    "firmware_host.commands.run",
    "firmware_host.commands.monitor",
    "firmware_host.commands.status",
    "firmware_host.commands.models",
    "sim.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="towerwatch",
        description="Camera unit guarding a high-voltage span: hazards, 3D distance, graded alarms.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
