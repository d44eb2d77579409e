"""The ``nsblab`` command: one sub-command per capability, each registered by its own package."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from nsblab import __version__
from nsblab.errors import UserError

# Each module defines ``register(subparsers)``, adding its sub-commands with a ``func`` default
# that takes the parsed arguments and returns an exit code.
COMMAND_MODULES = [
    "nsblab.controller.commands",  # sim
    "nsblab.sim_backend.emulate_command",  # emulate
    "nsblab.driver.commands",  # khepera
    "nsblab.sim_backend.render_command",  # render
    "nsblab.vision.commands",  # calibrate, locate
    "nsblab.bus.commands",  # router, estop
    "nsblab.system.commands",  # node, run, demo
    "nsblab.monitor.commands",  # monitor
    "nsblab.recording.commands",  # record, replay, plot
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nsblab",
        description="NSB control with actuator-saturation management for a Khepera II team.",
    )
    parser.add_argument("--version", action="version", version=f"nsblab {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue  # during development a capability may not exist yet
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"nsblab {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
