"""The ``nsblab`` command: one sub-command per capability, each registered by its own package.

Only the module of the sub-command being run is imported (OpenCV, SciPy and Zenoh take seconds
to import on a small machine, and every node is a process of its own); ``nsblab --help`` lists
them all from the table below without importing any.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from nsblab import __version__
from nsblab.errors import UserError
from nsblab.lifecycle import survive_lost_output

# Sub-command → (module defining ``register(subparsers)``, one-line help). A module's
# ``register`` adds its sub-commands with a ``func`` default that takes the parsed arguments
# and returns an exit code.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("nsblab.system.commands", "the escort mission on the built-in emulated lab"),
    "run": ("nsblab.system.commands", "the lab daemon: start and supervise the nodes"),
    "node": ("nsblab.system.commands", "run one node (vision, controller, driver, emulator)"),
    "config": ("nsblab.config.commands", "start a lab file from a built-in one; show one resolved"),
    "sim": ("nsblab.experiments.commands", "the escort mission offline, faster than real time"),
    "emulate": ("nsblab.sim_backend.emulate_command", "emulate a Khepera II team"),
    "khepera": ("nsblab.driver.commands", "send one command to one robot over its serial link"),
    "render": ("nsblab.sim_backend.render_command", "write the virtual cameras' views as PNG"),
    "calibrate": ("nsblab.vision.commands", "fit a camera's image→floor mapping"),
    "locate": ("nsblab.vision.commands", "the floor poses seen in still images, as JSON"),
    "markers": ("nsblab.vision.markers", "print-ready marker cards and the reference layout"),
    "capture": ("nsblab.vision.capture", "a still (or the mean of N frames) from one camera"),
    "check": ("nsblab.system.check", "check a lab before its mission: links, cameras, e-stop"),
    "router": ("nsblab.bus.commands", "run a Zenoh router joining the lab's machines"),
    "estop": ("nsblab.bus.commands", "stop every robot of the lab (latched until --reset)"),
    "mission": ("nsblab.bus.mission_command", "start, pause, resume, stop or read the mission"),
    "monitor": ("nsblab.monitor.commands", "the live terminal monitor"),
    "record": ("nsblab.recording.commands", "record every message of the lab to MCAP"),
    "replay": ("nsblab.recording.commands", "republish a recording on Zenoh"),
    "plot": ("nsblab.experiments.commands", "the paper's figures from a recording"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; the chosen command's module defines its arguments, the others are listed."""
    parser = argparse.ArgumentParser(
        prog="nsblab",
        description="NSB control with actuator-saturation management for a Khepera II team.",
    )
    parser.add_argument("--version", action="version", version=f"nsblab {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = COMMANDS[command][0] if command in COMMANDS else None
    if chosen is not None:
        importlib.import_module(chosen).register(subparsers)
    for name, (module, help_text) in COMMANDS.items():
        if module != chosen:
            subparsers.add_parser(name, help=help_text, add_help=False)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    return next((arg for arg in argv if not arg.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"nsblab {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def console_main() -> int:
    """The ``nsblab`` executable: ``main`` with output that may lose its reader (a pipe into
    ``tee`` ended by the same Ctrl-C) without losing the run."""
    survive_lost_output()
    return main()


if __name__ == "__main__":
    sys.exit(console_main())
